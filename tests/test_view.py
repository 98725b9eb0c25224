"""`orgdata view`: the served pages in a real headless Chromium (Debian's `chromium`, installed by
.ci/run), the safety cases over plain HTTP, bad data, exit codes and stop signals. Every server
is a real `orgdata view` process on 127.0.0.1."""
from __future__ import annotations

import contextlib
import http.client
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import quote, urlparse

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from orgdata.dataset import format as fmt

from test_s3 import _upload  # noqa: E402  (the moto S3 server fixture `s3` is conftest.py's)

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ORGDATA = [sys.executable, "-m", "orgdata"]


@contextlib.contextmanager
def served(*args, cache_dir: Path, extra_env=None):
    """An `orgdata view ARGS --port 0` process; yields (base URL, process); stopped with SIGTERM."""
    p = subprocess.Popen([*ORGDATA, "view", *map(str, args), "--port", "0", "--cache-dir", str(cache_dir)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, **(extra_env or {})})
    try:
        line = p.stdout.readline().strip()
        if not line.startswith("http://"):
            p.kill()
            raise AssertionError(f"no URL printed: {line!r} {p.stderr.read()}")
        yield line, p
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def get(base: str, raw_path: str, host: str | None = None) -> tuple[int, bytes, str]:
    """GET ``raw_path`` exactly as written (no client-side normalisation of `..` or `%`);
    ``host``: the Host header to send instead of the URL's."""
    u = urlparse(base)
    c = http.client.HTTPConnection(u.hostname, u.port, timeout=60)
    try:
        c.putrequest("GET", raw_path, skip_accept_encoding=True, skip_host=host is not None)
        if host is not None:
            c.putheader("Host", host)
        c.endheaders()
        r = c.getresponse()
        return r.status, r.read(), r.getheader("Content-Type") or ""
    finally:
        c.close()


def dump_dom(url: str, tmp_path: Path) -> str:
    """The DOM of ``url`` after its load event, from a fresh headless Chromium profile."""
    assert Path(CHROMIUM).exists(), ("Debian's chromium is needed (apt-get install -y chromium "
                                     "chromium-driver; .ci/run installs it)")
    profile = tmp_path / f"chromium-{time.monotonic_ns()}"
    out = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                          "--no-first-run", "--disable-background-networking", "--disable-component-update",
                          "--disable-sync", "--disable-dev-shm-usage", f"--user-data-dir={profile}",
                          "--virtual-time-budget=10000", "--dump-dom", url],
                         capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def cards(dom: str) -> list[str]:
    return re.findall(r'class="card view[^"]*"[^>]*data-ref="([^"]+)"', dom)


def picture_states(dom: str) -> dict[str, str]:
    """data-kind → the state view.js gave its image in the browser (ok / error)."""
    out = {}
    for kind, body in re.findall(r'<figure class="picture[^"]*" data-kind="([^"]+)">(.*?)</figure>', dom, re.S):
        m = re.search(r'data-state="([a-z]+)"', body)
        out[kind] = m.group(1) if m else "pending"
    return out


def _keys(ds: Path) -> list[tuple[str, int]]:
    t = pq.read_table(ds / "shards", columns=["object_id", "view"])
    return list(zip(t.column("object_id").to_pylist(), t.column("view").to_pylist()))


# the browser --------------------------------------------------------------------------------

def test_grid_shows_every_view_and_a_filter_narrows_it(embree_dataset, tmp_path):
    from orgdata.dataset.splits import object_splits

    keys = _keys(embree_dataset)
    with served(embree_dataset, cache_dir=tmp_path / "cache") as (base, _):
        dom = dump_dom(base, tmp_path)
        assert sorted(cards(dom)) == sorted(f"{o}:{v}" for o, v in keys)
        assert re.search(r'<span id="total">8</span> of 8 views', dom)
        # every thumbnail the browser loaded decoded
        assert dom.count('data-state="ok"') == len(keys)
        box = [f"{o}:{v}" for o, v in keys if "box" in o.lower()]
        assert 0 < len(box) < len(keys)
        assert sorted(cards(dump_dom(base + "?q=BOX", tmp_path))) == sorted(box)
        # a facet: its counts say what choosing a value gives, and choosing it gives that
        split = object_splits(sorted({o for o, _ in keys}))
        want = sorted(f"{o}:{v}" for o, v in keys if split[o] == "train")
        assert re.search(rf'<option value="train" data-count="{len(want)}"', dom)
        assert f'data-count="{len(keys)}">all ({len(keys)})</option>' in dom
        assert sorted(cards(dump_dom(base + "?split=train", tmp_path))) == want
        # a range over the index's numbers, against the shard's own column
        t = pq.read_table(embree_dataset / "shards", columns=["object_id", "view", "pitch_deg"])
        p = t.column("pitch_deg").to_numpy()
        cut = float(np.median(p))
        want = sorted(f"{o}:{v}" for o, v, x in zip(*(t.column(c).to_pylist() for c in t.column_names)) if x <= cut)
        got = sorted(cards(dump_dom(base + f"?pitch_deg_max={cut!r}&sort=pitch_deg", tmp_path)))
        assert got == want and len(want) < len(keys)


def test_view_page_shows_its_heatmaps(embree_dataset, tmp_path):
    from PIL import Image

    o, v = _keys(embree_dataset)[0]
    ref = f"{o}:{v}"
    with served(embree_dataset, cache_dir=tmp_path / "cache") as (base, _):
        dom = dump_dom(base + "view/" + quote(ref, safe=""), tmp_path)
        states = picture_states(dom)
        for kind in ("rgb", "fields", "ph_front", "ph_back", "depth_front", "depth_back"):
            assert states.get(kind) == "ok", (kind, states)
        assert "licence" in dom and "vfov" in dom and "camera_position" not in dom.split("<table")[0]
        # a heatmap is a colour map, not a blank: many colours, and grey where there is no object
        status, body, ctype = get(base, "/img/ph_front/" + quote(ref, safe=""))
        assert status == 200 and ctype == "image/png"
        px = np.asarray(Image.open(io.BytesIO(body)).convert("RGB")).reshape(-1, 3)
        assert len(np.unique(px, axis=0)) > 50
        # the chosen background is the one under the object
        status, body, _ = get(base, "/img/rgb/" + quote(ref, safe="") + "?bg=black")
        rgba = fmt.decode_png(fmt.rgb_png_of(pq.read_table(embree_dataset / "shards").slice(0, 1).to_pylist()[0]))
        img = np.asarray(Image.open(io.BytesIO(body)).convert("RGB"))
        off = rgba[..., 3] == 0
        assert off.any() and (img[off] == 0).all()


def _predictions(ds: Path, out: Path, scale: float = 1.25) -> Path:
    """A prediction folder in `orgdata predict`'s format whose pixel heights are the truth's ×
    ``scale`` and whose fields are the truth's (the error maps: |Δph| = (scale − 1) · ph)."""
    from orgdata.tools.predictions import INDEX_SCHEMA

    out.mkdir()
    recs = []
    for rec in pq.read_table(ds / "shards").to_pylist():
        L = fmt.labels_of(rec)
        L = {k: (v * scale if k.startswith("ph_") else v) for k, v in L.items() if k in fmt.LABEL_CHANNELS}
        recs.append({**rec, "labels_exr": fmt.encode_labels(L, full=True), "status": "ok", "reason": "",
                     "dir": f"{rec['object_id']}_{rec['view']}", "residual_deg": 0.0, "checkpoint_sha256": "0" * 64})
    pq.write_table(pa.Table.from_pylist(recs, schema=INDEX_SCHEMA), out / "predictions.parquet")
    (out / "predictions.json").write_text(json.dumps({"complete": True, "failures": []}))
    return out


def test_prediction_page_shows_error_maps_and_metrics(embree_dataset, tmp_path):
    from orgdata.geometry import metrics as M

    pred = _predictions(embree_dataset, tmp_path / "pred")
    rec = pq.read_table(embree_dataset / "shards").slice(0, 1).to_pylist()[0]
    ref = f"{rec['object_id']}:{rec['view']}"
    L = fmt.labels_of(rec)
    m = L["mask"] > 0.5
    g = np.stack([L["ph_front"], L["ph_back"]], -1).astype(np.float64)
    want_l1 = M.ph_l1_px(1.25 * g, g, m)
    assert want_l1 > 0.5
    with served(pred, "--against", embree_dataset, cache_dir=tmp_path / "cache") as (base, _):
        dom = dump_dom(base + "view/" + quote(ref, safe=""), tmp_path)
        states = picture_states(dom)
        for kind in ("err_ph_front", "err_ph_back", "err_latitude", "err_up", "pred_ph_front", "true_ph_front",
                     "pred_fields", "true_fields"):
            assert states.get(kind) == "ok", (kind, states)
        got = re.search(r"<th>ph L1 px</th><td>([^<]+)</td>", dom)
        assert got, dom[:3000]
        assert float(got.group(1)) == pytest.approx(want_l1, rel=0.01)
        grid = dump_dom(base, tmp_path)
        assert len(cards(grid)) == len(_keys(embree_dataset))
        assert re.search(r'<option value="ok" data-count="8"', grid)


# safety -------------------------------------------------------------------------------------

def test_only_rows_by_id_and_its_own_static_files_are_served(embree_dataset, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(embree_dataset, ds)
    secret = tmp_path / "secret.txt"
    secret.write_text("SECRET-CONTENT")
    (ds / "logs").mkdir(exist_ok=True)
    (ds / "logs" / "real.log").write_text("the renderer said: bad mesh")
    os.symlink(secret, ds / "logs" / "link.log")
    os.symlink(tmp_path, ds / "logs" / "dir")
    man = json.loads((ds / "manifest.json").read_text())
    man["failures"] = [{"object_id": "a.obj", "source": "/x/a.obj", "reason": "input: bad mesh", "class": "input",
                        "log": "logs/real.log"},
                       {"object_id": "b.obj", "source": "/x/b.obj", "reason": "input: x", "class": "input",
                        "log": "logs/link.log"},
                       {"object_id": "c.obj", "source": "/x/c.obj", "reason": "input: x", "class": "input",
                        "log": "logs/dir/secret.txt"},
                       {"object_id": "d.obj", "source": "/x/d.obj", "reason": "input: x", "class": "input",
                        "log": "logs/../../secret.txt"},
                       {"object_id": "e.obj", "source": "/x/e.obj", "reason": "input: x",  # no class: internal
                        "log": str(secret)}]
    (ds / "manifest.json").write_text(json.dumps(man))
    o, v = _keys(ds)[0]
    with served(ds, cache_dir=tmp_path / "cache") as (base, _):
        # controls: what is there is served
        assert get(base, "/static/view.css")[0] == 200
        assert get(base, "/view/" + quote(f"{o}:{v}"))[0] == 200
        assert get(base, "/log/0")[:2] == (200, b"the renderer said: bad mesh")
        status, body, _ = get(base, "/")
        assert b"input: bad mesh" in body and b"5 failed object(s)" in body
        assert b"<td>e.obj</td><td>internal</td>" in body  # the one rule for a record without a class
        bad = ["/static/../../../../etc/passwd", "/static/..%2F..%2F..%2Fetc%2Fpasswd", "/static/%2e%2e/app.py",
               "/static//etc/passwd", "/static/app.py", "/static/templates/grid.html", "/static/../app.py",
               "/view/../../../etc/passwd:0", "/view/..%2F..%2Fetc%2Fpasswd:0", "/view//etc/passwd:0",
               "/view/%2Fetc%2Fpasswd:0", "/thumb/..%2Fmanifest.json:0", "/img/rgb/..%2F..%2Fsecret.txt:0",
               "/img/..%2Fsecret/" + quote(f"{o}:{v}"), "/img/ph_front/" + quote(f"{o}:{v}") + "?bg=..%2Fx",
               "/view/" + "a" * 5000 + ":0", "/view/" + quote(o) + ":" + "9" * 40, "/thumb/" + "x/" * 3000 + ":0",
               "/manifest.json", "/shards/shard-00000.parquet", "/logs/real.log", "/log/1", "/log/2", "/log/3",
               "/log/4", "/log/5", "/log/-1", "/log/..%2Fmanifest.json", "/" + str(secret), "//" + str(secret)]
        for path in bad:
            status, body, _ = get(base, path)
            assert status == 404, (path, status)
            assert b"SECRET-CONTENT" not in body and b"root:" not in body, path
        # on loopback it answers to loopback names only: a page that rebinds its own name to
        # 127.0.0.1 (DNS rebinding) gets nothing
        port = urlparse(base).port
        assert get(base, "/", host=f"localhost:{port}")[0] == 200
        status, body, _ = get(base, "/", host=f"evil.example:{port}")
        assert status == 421 and b"card" not in body
        assert get(base, "/log/0", host="evil.example")[0] == 421


def test_loud_warning_when_not_on_loopback(embree_dataset, tmp_path):
    p = subprocess.Popen([*ORGDATA, "view", str(embree_dataset), "--host", "0.0.0.0", "--port", "0",
                          "--cache-dir", str(tmp_path / "c")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().startswith("http://0.0.0.0:")
    finally:
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
    assert "WARNING: listening on 0.0.0.0, not loopback" in err
    assert p.returncode == 130
    p = subprocess.run([*ORGDATA, "view", str(embree_dataset), "--port", "0", "--cache-dir", str(tmp_path / "c"),
                        "--help"], capture_output=True, text=True)
    assert "127.0.0.1" in p.stdout


# bad data, exit codes, signals ------------------------------------------------------------

def _two_shards(src: Path, dst: Path) -> Path:
    """``src``'s rows in two shard files (4 rows each), no manifest (shards/ is listed)."""
    (dst / "shards").mkdir(parents=True)
    t = pq.read_table(src / "shards")
    half = t.num_rows // 2
    pq.write_table(t.slice(0, half), dst / "shards" / "shard-00000.parquet", row_group_size=2)
    pq.write_table(t.slice(half), dst / "shards" / "shard-00001.parquet", row_group_size=2)
    return dst


def test_damaged_shard_and_row_show_error_cards_the_rest_works(embree_dataset, tmp_path):
    ds = _two_shards(embree_dataset, tmp_path / "ds")
    bad = ds / "shards" / "shard-00001.parquet"
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])  # a truncated copy
    first = pq.read_table(ds / "shards" / "shard-00000.parquet")
    recs = first.to_pylist()
    recs[1]["labels_exr"] = b"this is not an EXR file"
    recs[2]["rgb_png"] = {"bytes": b"this is not a PNG file", "path": None}
    pq.write_table(pa.Table.from_pylist(recs, schema=first.schema), ds / "shards" / "shard-00000.parquet",
                   row_group_size=2)
    good_ref = f"{recs[0]['object_id']}:{recs[0]['view']}"
    bad_ref = f"{recs[1]['object_id']}:{recs[1]['view']}"
    with served(ds, cache_dir=tmp_path / "cache") as (base, _):
        dom = dump_dom(base, tmp_path)
        assert len(cards(dom)) == 4
        shard_card = re.search(r'<div class="card error shard-error"><b>([^<]+)</b><p>([^<]+)</p>', dom)
        assert shard_card and shard_card.group(1) == "shards/shard-00001.parquet"
        assert "cannot read it" in shard_card.group(2)
        # a row whose image does not decode: its card turns into an error card with the reason
        bad_img = f"{recs[2]['object_id']}:{recs[2]['view']}"
        card = re.search(rf'<a class="card view[^"]*"[^>]*data-ref="{re.escape(bad_img)}">(.*?)</a>', dom, re.S)
        assert card and 'data-state="error"' in card.group(1) and "image does not decode" in card.group(1)
        assert re.search(r'class="card view error"', dom)
        assert dom.count('data-state="ok"') == 3
        page = dump_dom(base + "view/" + quote(bad_ref, safe=""), tmp_path)
        assert re.search(r'class="card error row-error".*labels do not decode', page, re.S)
        assert get(base, "/img/ph_front/" + quote(bad_ref, safe=""))[0] == 500
        # the same row group's other row, and the server, keep working
        ok = picture_states(dump_dom(base + "view/" + quote(good_ref, safe=""), tmp_path))
        assert ok.get("ph_front") == "ok" and ok.get("fields") == "ok"


def test_missing_dataset_is_exit_2_before_serving(tmp_path):
    for args in ([str(tmp_path / "nope")], [str(tmp_path)], [str(tmp_path), "--against", str(tmp_path / "nope")],
                 [str(tmp_path), "--index", str(tmp_path / "no-index.parquet")]):
        r = subprocess.run([*ORGDATA, "view", *args, "--port", "0", "--cache-dir", str(tmp_path / "c")],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, (args, r.stderr)
        assert r.stdout == "" and len(r.stderr.strip().splitlines()) == 1, (args, r.stderr)


def test_port_in_use_is_exit_2(embree_dataset, tmp_path):
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    try:
        r = subprocess.run([*ORGDATA, "view", str(embree_dataset), "--port", str(s.getsockname()[1]),
                            "--cache-dir", str(tmp_path / "c")], capture_output=True, text=True, timeout=60)
    finally:
        s.close()
    assert r.returncode == 2 and "--port 0" in r.stderr and r.stdout == ""


@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_stops_cleanly_on_a_stop_signal(embree_dataset, tmp_path, sig, code):
    import socket

    with served(embree_dataset, cache_dir=tmp_path / "cache") as (base, p):
        assert get(base, "/")[0] == 200
        p.send_signal(sig)
        assert p.wait(20) == code
        assert "Traceback" not in p.stderr.read()
        u = urlparse(base)
        with pytest.raises(OSError):
            socket.create_connection((u.hostname, u.port), timeout=2).close()


def test_the_index_is_cached_and_follows_a_changed_shard(embree_dataset, tmp_path):
    from orgdata.view.source import open_source

    ds = _two_shards(embree_dataset, tmp_path / "ds")
    cache = tmp_path / "cache"
    a = open_source(ds, cache_dir=cache)
    assert a.n == 8 and len(list(cache.glob("*.parquet"))) == 2
    b = open_source(ds, cache_dir=cache)
    assert b.ids == a.ids and list(b.views) == list(a.views)
    # a rewritten shard is indexed again, not read from the stale cache
    t = pq.read_table(ds / "shards" / "shard-00001.parquet")
    pq.write_table(t.slice(0, 1), ds / "shards" / "shard-00001.parquet")
    os.utime(ds / "shards" / "shard-00001.parquet", ns=(time.time_ns() + 10**9,) * 2)
    assert open_source(ds, cache_dir=cache).n == 5


def test_qc_index_facets(embree_dataset, tmp_path):
    from orgdata.view.source import Query, open_source

    keys = _keys(embree_dataset)
    idx = tmp_path / "index.parquet"
    pq.write_table(pa.table({"object_id": [o for o, _ in keys], "view": pa.array([v for _, v in keys], pa.int32()),
                             "keep": [i % 3 != 0 for i in range(len(keys))],
                             "failed_rules": [["too_small"] if i % 3 == 0 else [] for i in range(len(keys))],
                             "split": ["val"] * len(keys)}), idx)
    s = open_source(embree_dataset, cache_dir=tmp_path / "c", qc_index=idx)
    dropped = sum(i % 3 == 0 for i in range(len(keys)))
    r = s.query(Query())
    assert dict(r.counts["qc"]) == {"dropped": dropped, "kept": len(keys) - dropped}
    assert dict(r.counts["rule"]) == {"too_small": dropped, "(none)": len(keys) - dropped}
    assert dict(r.counts["split"]) == {"val": len(keys)}
    r = s.query(Query(facets={"rule": "too_small"}))
    assert r.total == dropped and sorted(s.ref(i) for i in r.rows) == sorted(
        f"{o}:{v}" for i, (o, v) in enumerate(keys) if i % 3 == 0)


def test_an_s3_dataset_is_browsed_in_place(s3, embree_dataset, tmp_path):
    from orgdata.view.app import create_app
    from orgdata.view.source import open_source

    uri = _upload(s3, embree_dataset, "datasets/view")
    src = open_source(uri, cache_dir=tmp_path / "cache")
    assert src.remote and src.n == len(_keys(embree_dataset)) and not src.errors
    c = create_app(src).test_client()
    assert len(cards(c.get("/").get_data(as_text=True))) == src.n
    ref = quote(src.ref(0), safe="")
    page = c.get("/view/" + ref).get_data(as_text=True)
    assert "row-error" not in page
    for kind in ("rgb", "fields", "ph_front", "depth_back"):
        r = c.get(f"/img/{kind}/{ref}")
        assert r.status_code == 200 and r.mimetype == "image/png", kind
    assert c.get("/thumb/" + ref).status_code == 200


def test_without_the_view_extra_it_says_which_extra(embree_dataset, tmp_path):
    hide = tmp_path / "hide"
    hide.mkdir()
    (hide / "flask.py").write_text("raise ModuleNotFoundError(\"No module named 'flask'\", name='flask')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(hide), *sys.path])}
    r = subprocess.run([*ORGDATA, "view", str(embree_dataset), "--port", "0", "--cache-dir", str(tmp_path / "c")],
                       capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 2 and "orgdata[view]" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "c").exists()  # said before the index was built


def test_the_feet_drawn_are_the_surface_points_projected_to_the_ground(embree_dataset):
    """The view page's feet (from the pixel-height label and the up field) against the 3D
    answer: the surface point from its depth and the camera, dropped to z = 0, projected."""
    from orgdata.view.pictures import surface_feet

    for rec in pq.read_table(embree_dataset / "shards").to_pylist():
        L = fmt.labels_of(rec)
        feet = surface_feet(L["mask"], L["ph_front"].astype(np.float64), L["up_x"].astype(np.float64),
                            L["up_y"].astype(np.float64))
        assert len(feet) >= 4
        cam = fmt.camera_of(rec)
        for u, v, fu, fv in feet:
            assert L["mask"][int(v), int(u)] > 0.5
            d = float(L["depth_front"][int(v), int(u)])
            X = cam.R.T @ (d * np.linalg.solve(cam.K, [u, v, 1.0])) + cam.position
            F = cam.K @ (cam.R @ (np.array([X[0], X[1], 0.0]) - cam.position))
            assert np.hypot(F[0] / F[2] - fu, F[1] / F[2] - fv) < 0.1, (rec["object_id"], u, v)


def test_opening_reads_no_payload(embree_dataset, tmp_path):
    """The index and the grid never touch label bytes: with the `labels_exr` bytes of one row
    group overwritten, every view is indexed and listed, its thumbnails draw, and only that
    row group's view pages say they cannot be read."""
    from orgdata.view.app import create_app
    from orgdata.view.source import open_source

    ds = tmp_path / "ds"
    (ds / "shards").mkdir(parents=True)
    shard = ds / "shards" / "shard-00000.parquet"
    pq.write_table(pq.read_table(embree_dataset / "shards"), shard, row_group_size=2)
    md = pq.ParquetFile(shard).metadata
    assert md.num_row_groups >= 2
    (cc,) = [md.row_group(0).column(j) for j in range(md.num_columns)
             if md.row_group(0).column(j).path_in_schema == "labels_exr"]
    start = cc.dictionary_page_offset or cc.data_page_offset
    data = bytearray(shard.read_bytes())
    data[start:start + cc.total_compressed_size] = b"\xff" * cc.total_compressed_size
    shard.write_bytes(bytes(data))
    src = open_source(ds, cache_dir=tmp_path / "cache")
    assert src.n == md.num_rows and not src.errors
    c = create_app(src).test_client()
    assert len(cards(c.get("/").get_data(as_text=True))) == md.num_rows
    in_first = [i for i in range(src.n) if src.group[i] == 0]
    others = [i for i in range(src.n) if src.group[i] != 0]
    for i in in_first:
        ref = quote(src.ref(i), safe="")
        assert c.get("/thumb/" + ref).status_code == 200
        page = c.get("/view/" + ref).get_data(as_text=True)
        assert "row-error" in page and "cannot" in page
        assert c.get("/img/ph_front/" + ref).status_code == 500
    page = c.get("/view/" + quote(src.ref(others[0]), safe="")).get_data(as_text=True)
    assert "row-error" not in page
    assert c.get("/img/ph_front/" + quote(src.ref(others[0]), safe="")).status_code == 200


def test_odd_ids_link_to_their_own_pages(embree_dataset, tmp_path):
    """Ids with `..` segments, `?`, `#`, `%`, `:`, spaces and non-ASCII letters: each card links to
    its own view, in the browser too (which would resolve an unescaped `..`)."""
    ds = tmp_path / "ds"
    (ds / "shards").mkdir(parents=True)
    t = pq.read_table(embree_dataset / "shards")
    ids = ["a/../b.obj", "we ird?#%.obj", "./x.obj", "é/ü.obj", "c.obj", "d.obj", "e.obj", "f:1.obj"][: t.num_rows]
    t = t.set_column(t.schema.get_field_index("object_id"), "object_id", pa.array(ids))
    pq.write_table(t, ds / "shards" / "shard-00000.parquet")
    with served(ds, cache_dir=tmp_path / "cache") as (base, _):
        dom = dump_dom(base, tmp_path)
        links = dict(re.findall(r'<a class="card view[^"]*" href="(/view/[^"]+)" data-ref="([^"]+)"', dom))
        assert len(links) == t.num_rows
        for href, ref in links.items():
            page = dump_dom(base.rstrip("/") + href, tmp_path) if ".." in ref else get(base, href)[1].decode()
            h1 = re.search(r"<h1>(.*?)</h1>", page, re.S).group(1)
            assert h1.replace("&amp;", "&").replace("&#39;", "'") == ref.replace("&amp;", "&"), (href, h1)
            if ".." in ref:
                assert picture_states(page).get("ph_front") == "ok"


def test_choosing_a_filter_in_the_browser_narrows_the_grid(embree_dataset, tmp_path):
    """Selenium driving Debian's chromium through its chromedriver: typing an id text and
    choosing a facet value (view.js submits the form on change) narrows the grid."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select, WebDriverWait

    from orgdata.dataset.splits import object_splits

    keys = _keys(embree_dataset)
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--disable-dev-shm-usage", f"--user-data-dir={tmp_path / 'selenium-profile'}"):
        opts.add_argument(flag)
    driver_path = shutil.which("chromedriver") or "/usr/bin/chromedriver"
    with served(embree_dataset, cache_dir=tmp_path / "cache") as (base, _):
        drv = webdriver.Chrome(service=Service(executable_path=driver_path), options=opts)
        try:
            drv.get(base)
            shown = lambda: sorted(e.get_attribute("data-ref") for e in drv.find_elements(By.CSS_SELECTOR, "a.card.view"))
            assert shown() == sorted(f"{o}:{v}" for o, v in keys)
            split = object_splits(sorted({o for o, _ in keys}))
            want = sorted(f"{o}:{v}" for o, v in keys if split[o] == "train")
            old = drv.find_element(By.ID, "total")
            Select(drv.find_element(By.NAME, "split")).select_by_value("train")
            WebDriverWait(drv, 30).until(lambda d: d.find_element(By.ID, "total") != old)
            assert shown() == want and 0 < len(want) < len(keys)
            old = drv.find_element(By.ID, "total")
            box = drv.find_element(By.NAME, "q")
            box.send_keys("o")  # e.g. box, tower, cylinder: any id with an 'o' among the train views
            box.submit()
            WebDriverWait(drv, 30).until(lambda d: d.find_element(By.ID, "total") != old)
            assert shown() == [r for r in want if "o" in r.rsplit(":", 1)[0].lower()]
            assert "split=train" in drv.current_url and "q=o" in drv.current_url
        finally:
            drv.quit()
