"""How docs/view*.png were taken: `orgdata view` over a dataset (and a prediction folder against
it), photographed by Debian's headless Chromium.

    .venv/bin/orgdata render orgdata/assets/demo --out /tmp/demo --spec preview --renderer embree --views 3
    .venv/bin/python docs/recipes/view_screenshots.py /tmp/demo

The prediction folder is synthetic (stated on the page it makes): the truth's pixel heights × 1.15
and its latitude shifted by 2°, written in `orgdata predict`'s format, so the error maps show a
known error.
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import tempfile
from pathlib import Path
from urllib.parse import quote

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

DOCS = Path(__file__).resolve().parents[1]
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--hide-scrollbars", "--virtual-time-budget=15000"]


def predictions(ds: Path, out: Path) -> Path:
    from orgdata.dataset import format as fmt
    from orgdata.tools.predictions import INDEX_SCHEMA

    out.mkdir()
    recs = []
    for rec in pq.read_table(ds / "shards").to_pylist():
        L = {k: v for k, v in fmt.labels_of(rec).items() if k in fmt.LABEL_CHANNELS}
        L["ph_front"], L["ph_back"] = L["ph_front"] * 1.15, L["ph_back"] * 1.15
        L["latitude"] = L["latitude"] + np.float32(np.radians(2.0))
        recs.append({**rec, "labels_exr": fmt.encode_labels(L, full=True), "status": "ok", "reason": "",
                     "dir": "", "residual_deg": 0.0, "checkpoint_sha256": "synthetic"})
    pq.write_table(pa.Table.from_pylist(recs, schema=INDEX_SCHEMA), out / "predictions.parquet")
    (out / "predictions.json").write_text(json.dumps({"complete": True, "failures": [],
                                                      "note": "synthetic: truth ph x 1.15, latitude + 2 deg"}))
    return out


def shoot(url: str, png: Path, size: str, profile: Path) -> None:
    subprocess.run(["chromium", *FLAGS, f"--user-data-dir={profile}", f"--window-size={size}",
                    f"--screenshot={png}", url], check=True, capture_output=True, timeout=180)
    from PIL import Image

    img = Image.open(png).convert("RGB")
    img = img.quantize(colors=128, method=Image.Quantize.MEDIANCUT)  # small PNGs for the docs
    img.save(png, optimize=True)
    print(f"wrote {png} ({png.stat().st_size // 1024} KB)")


def serve(*args: str):
    p = subprocess.Popen([sys.executable, "-m", "orgdata", "view", *args, "--port", "0"],
                         stdout=subprocess.PIPE, text=True)
    return p, p.stdout.readline().strip()


def main(ds: str) -> int:
    ds_path = Path(ds)
    tmp = Path(tempfile.mkdtemp(prefix="view-shots-"))
    first = pq.read_table(ds_path / "shards", columns=["object_id", "view"]).slice(0, 1).to_pylist()[0]
    ref = quote(f"{first['object_id']}:{first['view']}", safe="")
    p, url = serve(str(ds_path))
    try:
        shoot(url, DOCS / "view_grid.png", "1280,760", tmp / "a")
        shoot(url + f"view/{ref}", DOCS / "view_page.png", "1280,1150", tmp / "b")
    finally:
        p.send_signal(signal.SIGTERM)
        p.wait(30)
    p, url = serve(str(predictions(ds_path, tmp / "pred")), "--against", str(ds_path))
    try:
        shoot(url + f"view/{ref}", DOCS / "view_predictions.png", "1280,1500", tmp / "c")
    finally:
        p.send_signal(signal.SIGTERM)
        p.wait(30)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
