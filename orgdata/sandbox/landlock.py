"""Landlock (Linux ≥ 5.13) through its three system calls, with ctypes: no dependency, no bpy.

A process calls :func:`restrict` once with the folders (and files) it may read and those it may
write; from then on the kernel refuses every other open, for the process and every child it
starts, for the rest of its life. Rules only ever narrow: a second call can take rights away,
never give any back. The ABI version decides which rights exist (``REFER`` from 2,
``TRUNCATE`` from 3, ``IOCTL_DEV`` from 5, all threads at once — ``TSYNC`` — from 8); rights the
running kernel does not know are left out of the ruleset, so they stay allowed there.

Only filesystem access is handled: network, signals and abstract sockets are not restricted
(the render pool's pipes and a cluster backend's TCP keep working).
"""
from __future__ import annotations

import ctypes
import errno
import os
import platform
from dataclasses import dataclass
from pathlib import Path

__all__ = ["abi_version", "restrict", "LandlockUnavailable", "Ruleset", "READ", "WRITE",
           "ACCESS_FS"]

#: Syscall numbers: the generic table (x86_64, aarch64, riscv64, ...) gives Landlock 444–446.
_SYSCALLS = {"x86_64": (444, 445, 446), "aarch64": (444, 445, 446), "arm64": (444, 445, 446),
             "riscv64": (444, 445, 446), "ppc64le": (444, 445, 446), "s390x": (444, 445, 446)}

_CREATE_RULESET_VERSION = 1 << 0
_RULE_PATH_BENEATH = 1
_PR_SET_NO_NEW_PRIVS = 38
#: ``landlock_restrict_self`` flag: enforce on every thread of the process (ABI 8).
_RESTRICT_SELF_TSYNC = 1 << 3

#: ``LANDLOCK_ACCESS_FS_*`` bits and the ABI that introduced each.
ACCESS_FS = {
    "EXECUTE": (1 << 0, 1), "WRITE_FILE": (1 << 1, 1), "READ_FILE": (1 << 2, 1),
    "READ_DIR": (1 << 3, 1), "REMOVE_DIR": (1 << 4, 1), "REMOVE_FILE": (1 << 5, 1),
    "MAKE_CHAR": (1 << 6, 1), "MAKE_DIR": (1 << 7, 1), "MAKE_REG": (1 << 8, 1),
    "MAKE_SOCK": (1 << 9, 1), "MAKE_FIFO": (1 << 10, 1), "MAKE_BLOCK": (1 << 11, 1),
    "MAKE_SYM": (1 << 12, 1), "REFER": (1 << 13, 2), "TRUNCATE": (1 << 14, 3),
    "IOCTL_DEV": (1 << 15, 5),
}
#: Rights that apply to a regular file (a rule on a file may hold only these).
_FILE_RIGHTS = ("EXECUTE", "WRITE_FILE", "READ_FILE", "TRUNCATE", "IOCTL_DEV")
#: What "read" and "write" mean for a folder.
READ = ("EXECUTE", "READ_FILE", "READ_DIR")
WRITE = READ + ("WRITE_FILE", "REMOVE_DIR", "REMOVE_FILE", "MAKE_DIR", "MAKE_REG", "MAKE_SOCK",
                "MAKE_FIFO", "MAKE_SYM", "REFER", "TRUNCATE")


class LandlockUnavailable(OSError):
    """This kernel (or architecture, or seccomp policy) offers no Landlock."""


class _PathBeneath(ctypes.Structure):
    _pack_ = 1
    _fields_ = [("allowed_access", ctypes.c_uint64), ("parent_fd", ctypes.c_int32)]


class _RulesetAttr(ctypes.Structure):
    _fields_ = [("handled_access_fs", ctypes.c_uint64)]


def _libc():
    libc = ctypes.CDLL(None, use_errno=True)
    libc.syscall.restype = ctypes.c_long
    return libc


def _numbers() -> tuple[int, int, int]:
    nums = _SYSCALLS.get(platform.machine().lower())
    if nums is None or not hasattr(os, "O_PATH"):
        raise LandlockUnavailable(errno.ENOSYS, f"Landlock is not known on {platform.system()} "
                                                f"{platform.machine()}")
    return nums


def abi_version() -> int:
    """The running kernel's Landlock ABI version; 0 where there is none (not Linux, an old
    kernel, Landlock disabled at boot, a seccomp filter that refuses the call). The environment
    variable ``ORGDATA_SANDBOX_FAKE_ABI`` overrides it (tests: ``0`` simulates a kernel without)."""
    fake = os.environ.get("ORGDATA_SANDBOX_FAKE_ABI", "")
    if fake.strip():
        return max(0, int(fake))
    try:
        create, _, _ = _numbers()
    except LandlockUnavailable:
        return 0
    libc = _libc()
    v = libc.syscall(ctypes.c_long(create), None, ctypes.c_size_t(0),
                     ctypes.c_uint32(_CREATE_RULESET_VERSION))
    return int(v) if v > 0 else 0


def _mask(names, abi: int) -> int:
    m = 0
    for n in names:
        bit, since = ACCESS_FS[n]
        if abi >= since:
            m |= bit
    return m


@dataclass(frozen=True)
class Ruleset:
    """What a confined process may reach: ``read`` (paths readable, with everything beneath) and
    ``write`` (paths readable and writable, creating and removing too), ``devices`` (read,
    write and ioctl on device files beneath, e.g. ``/dev``: a GPU driver's). Paths that do not
    exist are skipped."""

    read: tuple[str, ...] = ()
    write: tuple[str, ...] = ()
    devices: tuple[str, ...] = ()


def restrict(rules: Ruleset, abi: int | None = None) -> int:
    """Confine this process (and its future children) to ``rules``; returns the ABI used.

    Sets ``no_new_privs`` first (required without CAP_SYS_ADMIN; a set-uid program started
    afterwards gets no privileges). With ABI ≥ 8 the ruleset applies to every thread at once;
    with older kernels only to the calling thread and the threads it starts afterwards, so call
    it before any library starts worker threads. Raises :class:`LandlockUnavailable` where
    there is no Landlock and OSError when a call fails."""
    abi = abi_version() if abi is None else abi
    if abi < 1:
        raise LandlockUnavailable(errno.ENOSYS, "this kernel offers no Landlock")
    create, add_rule, restrict_self = _numbers()
    libc = _libc()
    handled = _mask(ACCESS_FS, abi)
    attr = _RulesetAttr(handled)
    fd = libc.syscall(ctypes.c_long(create), ctypes.byref(attr), ctypes.c_size_t(ctypes.sizeof(attr)),
                      ctypes.c_uint32(0))
    if fd < 0:
        e = ctypes.get_errno()
        raise LandlockUnavailable(e, f"landlock_create_ruleset: {os.strerror(e)}")
    try:
        granted = [(p, READ) for p in rules.read] + [(p, WRITE) for p in rules.write]
        granted += [(p, READ + ("WRITE_FILE", "TRUNCATE", "IOCTL_DEV")) for p in rules.devices]
        for path, names in granted:
            _add(libc, add_rule, fd, path, names, abi)
        if libc.prctl(_PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) != 0:
            e = ctypes.get_errno()
            raise OSError(e, f"prctl(PR_SET_NO_NEW_PRIVS): {os.strerror(e)}")
        flags = _RESTRICT_SELF_TSYNC if abi >= 8 else 0
        r = libc.syscall(ctypes.c_long(restrict_self), ctypes.c_int(fd), ctypes.c_uint32(flags))
        if r != 0 and flags:
            r = libc.syscall(ctypes.c_long(restrict_self), ctypes.c_int(fd), ctypes.c_uint32(0))
        if r != 0:
            e = ctypes.get_errno()
            raise OSError(e, f"landlock_restrict_self: {os.strerror(e)}")
    finally:
        os.close(fd)
    return abi


def _add(libc, add_rule: int, ruleset_fd: int, path: str, names, abi: int) -> None:
    """One path-beneath rule; a path that does not exist is skipped."""
    try:
        pfd = os.open(path, os.O_PATH | os.O_CLOEXEC)
    except OSError:
        return
    try:
        if not Path(path).is_dir():
            names = [n for n in names if n in _FILE_RIGHTS]
        rule = _PathBeneath(_mask(names, abi), pfd)
        r = libc.syscall(ctypes.c_long(add_rule), ctypes.c_int(ruleset_fd),
                         ctypes.c_int(_RULE_PATH_BENEATH), ctypes.byref(rule), ctypes.c_uint32(0))
        if r != 0:
            e = ctypes.get_errno()
            raise OSError(e, f"landlock_add_rule({path}): {os.strerror(e)}")
    finally:
        os.close(pfd)
