"""Camera recovery at 512²: fast (closed form + Nelder-Mead on block means) vs the exhaustive
grid search, side by side in one process, one core. Prints a markdown table.

    .venv/bin/python benchmarks/bench_recover.py [--cameras N] [--size 512] [--fast-repeats 5]
"""
import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from orgdata.geometry.camera import Camera  # noqa: E402
from orgdata.geometry.fields import perspective_fields  # noqa: E402
from orgdata.geometry.recover import recover_camera  # noqa: E402


def _err(fit, cam):
    return np.abs([fit.vfov_deg - cam.vfov_deg, fit.pitch_deg - cam.pitch_deg,
                   (fit.roll_deg - cam.roll_deg + 180) % 360 - 180])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cameras", type=int, default=2)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--fast-repeats", type=int, default=5)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    S = args.size
    recover_camera(*(np.zeros((8, 8)),) * 2, -np.ones((8, 8)))  # import scipy outside the timing
    rows = []
    for i in range(args.cameras):
        cam = Camera.from_angles(S, S, rng.uniform(30, 90), rng.uniform(-60, 40),
                                 rng.uniform(-30, 30), 0.0)
        pf = perspective_fields(cam)
        lat = pf.latitude + np.radians(1.0) * rng.standard_normal((S, S))
        ang = pf.up_angle + np.radians(3.0) * rng.standard_normal((S, S))
        for kind, fields in (("exact", (pf.latitude, pf.up_x, pf.up_y)),
                             ("noisy 1°/3°", (lat, np.cos(ang), np.sin(ang)))):
            ts = []
            for _ in range(args.fast_repeats):
                t0 = time.perf_counter()
                fast = recover_camera(*fields, method="fast")
                ts.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            grid = recover_camera(*fields, method="grid")
            tg = time.perf_counter() - t0
            rows.append((i, cam, kind, fast, float(np.median(ts)), grid, tg))
    print(f"| camera (vfov, pitch, roll)° | field | fast max err° | fast s (median of {args.fast_repeats}) "
          "| grid max err° | grid s | grid / fast |")
    print("|---|---|---|---|---|---|---|")
    for i, cam, kind, fast, tf, grid, tg in rows:
        print(f"| {cam.vfov_deg:.1f}, {cam.pitch_deg:.1f}, {cam.roll_deg:.1f} | {kind} | "
              f"{_err(fast, cam).max():.4f} | {tf:.3f} | {_err(grid, cam).max():.4f} | {tg:.1f} | {tg / tf:.0f}× |")


if __name__ == "__main__":
    main()
