"""Two importers for the same file: Blender's own (what orgdata uses for OBJ/PLY/STL) against
the converter route (trimesh reads the file, pre-flight writes a GLB, Blender's glTF importer
reads that: what orgdata uses for Collada/3MF/OFF).

For each real mesh of tests/assets (and PLY/STL copies of the largest one, exported by trimesh),
one Blender session loads it both ways, alternating, ``--reps`` times each; the time is
``BlenderSession.load_object`` (pre-flight, import, normalisation) and the normalised triangles
of the two routes are compared (vertex sets after normalisation, max distance). Also the
Collada, 3MF and OFF copies of the same mesh through the converter, against its OBJ through
Blender's importer.

    .venv/bin/python benchmarks/bench_importers.py [--reps 3]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _report import Report, asset_path  # noqa: E402

FILES = ["spot.obj", "penguin.obj", "hand_lowres.obj", "sword.obj"]


def _as_glb(src: Path, d: Path) -> Path:
    """The trimesh route: what pre-flight's converter writes for ``src``."""
    import trimesh

    from orgdata.meshes.convert import ContainedResolver

    scene = trimesh.load(str(src), force="scene", resolver=ContainedResolver(src.parent))
    out = d / f"{src.stem}_{src.suffix[1:]}_via_trimesh.glb"
    out.write_bytes(scene.export(file_type="glb"))
    return out


def _timed(session, path: Path) -> tuple[float, np.ndarray]:
    t = time.perf_counter()
    lo = session.load_object(path)
    return time.perf_counter() - t, lo.triangles


def _dist(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.spatial import cKDTree

    pa, pb = np.unique(a.reshape(-1, 3), axis=0), np.unique(b.reshape(-1, 3), axis=0)
    return float(max(cKDTree(pb).query(pa)[0].max(), cKDTree(pa).query(pb)[0].max()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    import trimesh

    from orgdata.blender import BlenderSession

    rep = Report("importers", "Blender's importers against the trimesh → GLB route",
                 description=__doc__.split("\n\n")[0] + "\n\n" + __doc__.split("\n\n")[1])
    rows, ratios, worst = [], [], 0.0
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        inputs = [asset_path(n) for n in FILES]
        big = trimesh.load(asset_path("sword.obj"), force="mesh")
        for ext in ("ply", "stl"):
            p = d / f"sword.{ext}"
            big.export(p)
            inputs.append(p)
        s = BlenderSession(device="cpu", log_path=str(d / "blender.log"))
        try:
            for src in inputs:
                glb = _as_glb(src, d)
                t_native, t_conv = [], []
                for _ in range(args.reps):
                    tn, tri_n = _timed(s, src)
                    tc, tri_c = _timed(s, glb)
                    t_native.append(tn)
                    t_conv.append(tc)
                conv_s = statistics.median(t_conv)
                t0 = time.perf_counter()
                _as_glb(src, d)
                conv_s += time.perf_counter() - t0  # the conversion itself, done once per object
                nat_s = statistics.median(t_native)
                dist = _dist(tri_n, tri_c)
                worst = max(worst, dist)
                ratios.append(conv_s / nat_s)
                rows.append([src.name, len(tri_n), len(tri_c), f"{nat_s:.3f}", f"{conv_s:.3f}",
                             f"{conv_s / nat_s:.2f}×", f"{dist:.1e}"])
            # the converted formats against the OBJ of the same mesh
            conv_rows = []
            spot = trimesh.load(asset_path("penguin.obj"), force="mesh")
            from trimesh.exchange.dae import export_collada

            (d / "penguin.dae").write_bytes(export_collada(spot))
            zup = spot.copy()
            zup.apply_transform([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])
            (d / "penguin.3mf").write_bytes(zup.export(file_type="3mf"))
            spot.export(d / "penguin.off")
            ref_t, ref_tri = None, None
            for p in [asset_path("penguin.obj"), d / "penguin.dae", d / "penguin.3mf", d / "penguin.off"]:
                ts = []
                for _ in range(args.reps):
                    t, tri = _timed(s, p)
                    ts.append(t)
                t = statistics.median(ts)
                if ref_t is None:
                    ref_t, ref_tri = t, tri
                conv_rows.append([p.suffix, len(tri), f"{t:.3f}", f"{t / ref_t:.2f}×", f"{_dist(ref_tri, tri):.1e}"])
        finally:
            s.close()
    rep.table("Same file, two importers (median of the reps; converter time includes the conversion)",
              ["file", "triangles (Blender)", "triangles (trimesh→GLB)", "Blender importer s",
               "trimesh→GLB→glTF s", "ratio", "max vertex distance"], rows)
    rep.table("penguin.obj saved as each converted format, loaded by orgdata",
              ["format", "triangles", "load s", "vs OBJ", "max vertex distance"], conv_rows)
    med = statistics.median(ratios)
    rep.summary("OBJ/PLY/STL: trimesh→GLB route vs Blender's importer (load time, median over files)",
                "≥ 1× (the converter is no faster)", f"{med:.2f}× (range {min(ratios):.2f}–{max(ratios):.2f}×)",
                met=med >= 1.0)
    rep.summary("same normalised geometry both ways", "≤ 1e-5", f"{worst:.1e}", met=worst <= 1e-5)
    rep.text(f"The converter route took {med:.2f}× (median; {min(ratios):.2f}–{max(ratios):.2f}×) the time "
             f"of Blender's own importer on these files, for the same normalised geometry (largest vertex "
             f"distance {worst:.1e}).")
    rep.write()


if __name__ == "__main__":
    main()
