"""Run the view on werkzeug's threaded WSGI server until a stop signal (orgdata.signals).

The server runs in a thread; the main thread waits for SIGINT/SIGTERM/SIGHUP, then shuts the
server down (requests in flight finish, the socket is closed) and returns the signal's exit
status (128 + its number, the project's rule).
"""
from __future__ import annotations

import ipaddress
import socket
import sys
import threading
from typing import Callable
import logging

from .. import signals
from ..errors import NamesParameters

__all__ = ["is_loopback", "LOOPBACK_NAMES", "make_server", "serve_until_stopped", "PortUnavailable"]

#: the Host names a server on loopback answers to (any port)
LOOPBACK_NAMES = frozenset({"127.0.0.1", "localhost", "::1"})


class PortUnavailable(NamesParameters, OSError):
    """The address cannot be bound (in use, not ours, privileged): a setup problem."""


def is_loopback(host: str) -> bool:
    """``127.0.0.0/8``, ``::1`` and names that resolve only to them (``localhost``)."""
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    try:
        addrs = {info[4][0] for info in socket.getaddrinfo(host, None)}
    except OSError:
        return False
    return bool(addrs) and all(ipaddress.ip_address(a.split("%")[0]).is_loopback for a in addrs)


def make_server(app, host: str, port: int):
    """A threaded werkzeug server bound to ``host:port`` (0: a free port); :class:`PortUnavailable`
    naming the address when it cannot bind."""
    from werkzeug.serving import make_server as _make  # lazy: flask, the view extra

    logging.getLogger("werkzeug").setLevel(logging.WARNING)  # no line per request
    try:
        return _make(host, port, app, threaded=True)
    except (OSError, SystemExit) as e:  # werkzeug exits on an address in use
        raise PortUnavailable(f"cannot listen on {host}:{port} ({e}); $port 0 picks a free port") from None


def serve_until_stopped(server, on_ready: Callable[[str], None] | None = None) -> int:
    """Serve until a stop signal; the exit status (128 + signal number)."""
    host = server.host if ":" not in server.host else f"[{server.host}]"
    url = f"http://{host}:{server.server_port}/"
    got: list[int] = []
    stop = threading.Event()
    worker = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2}, daemon=True,
                              name="orgdata-view")

    def on_signal(signum: int) -> None:
        got.append(signum)
        stop.set()

    with signals.catch(on_signal):
        worker.start()
        if on_ready is not None:
            on_ready(url)
        while not stop.wait(0.2):
            if not worker.is_alive():
                break
        server.shutdown()
        worker.join(timeout=10)
        server.server_close()
    if not got:
        print("orgdata view: the server stopped by itself", file=sys.stderr)
        return 1
    return signals.exit_code(got[0])
