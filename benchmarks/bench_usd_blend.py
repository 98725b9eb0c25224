"""USD and .blend pre-flight: its cost beside the whole import, in-process against a subprocess.

The USD pre-flight reads layers with usd-core's ``pxr`` in the render worker, the process that
has bpy (and the wheel's own USD libraries) loaded. The alternative, had the two clashed, is a
short subprocess per file; this measures both side by side on the repository's real files
(tests/assets/): the in-process pre-flight (``triangle_lower_bound`` + ``prepare_input``, what
a worker runs before every import), the same in a fresh subprocess, and the whole
``BlenderSession.load_object`` (pre-flight, import, checks, normalisation). Medians of
``--reps`` runs; one warm-up load first.

    .venv/bin/python benchmarks/bench_usd_blend.py [--reps 5]
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _report import Report, asset_path  # noqa: E402

FILES = ["UtahTeapot.usd", "CesiumMan.usdz", "BlenderDefault_250_Compressed.blend", "HUMAN.blend"]
_SUB = ("import sys, tempfile; from pathlib import Path; from orgdata.meshes import prepare_input; "
        "from orgdata.meshes.preflight import triangle_lower_bound; p = Path(sys.argv[1]); "
        "triangle_lower_bound(p); d = tempfile.mkdtemp(); prepare_input(p, Path(d))")


def _preflight(p: Path) -> float:
    from orgdata.meshes import prepare_input
    from orgdata.meshes.preflight import triangle_lower_bound

    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        triangle_lower_bound(p)
        prepare_input(p, Path(d))
        return time.perf_counter() - t


def _subprocess(p: Path) -> float:
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", _SUB, str(p)], check=True, cwd=ROOT,
                   env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()
    rep = Report("usd_blend", "USD and .blend pre-flight: in-process against a subprocess",
                 description=__doc__.split("\n\n")[1].replace("\n", " "))
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import pxr.Sdf, pxr.UsdUtils"], check=True)
    t_pxr = time.perf_counter() - t
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", "pass"], check=True)
    t_py = time.perf_counter() - t
    from orgdata.blender import BlenderSession

    s = BlenderSession(device="cpu", log_path=str(Path(tempfile.mkdtemp()) / "blender.log"))
    s.load_object(asset_path(FILES[0]))  # warm-up: pxr and the importers loaded once
    rows, worst = [], 0.0
    for name in FILES:
        p = asset_path(name)
        pre, sub, load = [], [], []
        for _ in range(args.reps):  # interleaved, so load changes hit all three alike
            pre.append(_preflight(p))
            sub.append(_subprocess(p))
            t = time.perf_counter()
            s.load_object(p)
            load.append(time.perf_counter() - t)
        m_pre, m_sub, m_load = (statistics.median(x) for x in (pre, sub, load))
        worst = max(worst, m_pre / m_load)
        rows.append([name, f"{p.stat().st_size / 1e3:.0f}", f"{1e3 * m_pre:.1f}", f"{1e3 * m_sub:.0f}",
                     f"{m_sub / m_pre:.0f}×", f"{1e3 * m_load:.0f}", f"{100 * m_pre / m_load:.0f} %"])
    s.close()
    rep.table("Per file (medians)", ["file", "kB", "pre-flight in-process ms", "in a subprocess ms",
                                     "subprocess / in-process", "load_object ms", "pre-flight share"], rows)
    rep.summary("pre-flight share of load_object, worst file", "small beside the import",
                f"{100 * worst:.0f} %", met=None)
    rep.text(f"Importing `pxr` costs {t_pxr - t_py:.2f} s once per worker (a bare Python start: "
             f"{t_py:.2f} s); a subprocess per file would pay it, and the interpreter start, for every "
             f"object. usd-core's `pxr` and the bpy wheel's USD share the worker process without a clash "
             f"(their C++ namespaces are versioned), so the pre-flight runs in-process.")
    print(rep.write())


if __name__ == "__main__":
    main()
