"""Rebuild docs/benchmarks.md: the summary table below + every docs/benchmarks/<topic>.md.

    .venv/bin/python benchmarks/collect_docs.py
"""
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ORDER = ["tracer", "render", "blender", "validate", "cluster", "recover", "model", "shadow"]

SUMMARY = """# Benchmarks

Every number below was measured on this project's 2-core, GPU-less machine with the command
given in its section (`make bench` runs them all through `benchmarks/run_all.py`). Ratios are
always against a baseline run side by side in the same script. Several sections were measured
while other jobs loaded the machine; each section says so, and gives CPU seconds where wall
time was distorted.

| what | goal | measured | section |
|---|---|---|---|
| full labels of a 512² view vs trimesh multi-hit query | ≥ 5× | 1.76× (82k-tri icosphere), 0.82× (sword, 5.5k hit pixels) — **not met**; the raw two-query Embree floor is 3.4–5.3× | [tracer](#tracer) |
| `orgdata render` vs one Blender process per object (preview, 256²) | ≥ 1.5× | 1.87× (1 worker), 1.58× (2 workers) | [render](#render) |
| wall time outside Blender's render call | ≤ 10 % | 7 % warm steady state; 15–16 % over a 12-object run including each worker's `import bpy` | [render](#render) |
| bytes per 256² view (RGB + all labels) | ≤ 200 KB | 119 KB (512² paper spec: 275 KB) | [render](#render) |
| validate 1,000 views at 256² on 2 cores | well under 1 min | 10.8 s (`--jobs 2`), 24.6 s with `--deep` | [validate](#validate) |
| camera recovery, fast vs grid, 512² | ≤ 0.1 s, ≥ 50× | 0.03–0.06 s, 408–683× at equal accuracy | [recover](#recover) |
| loader decode + augment at 512², one core | ≥ 50 views/s | 120 decode-only, 54 validation item, 41 training item — **training path not met** | [model](#model) |
| tiny net learns: held-out MSE ≤ 0.5× training-mean MSE | every channel | 4 of 5 channels (up_sin 0.67× with the paper spec cameras, 1.47× with the test spec) — **not fully met**; beats the constant camera on every metric | [model](#model) |
| shadow IoU vs Cycles from GT labels | ≥ 0.85 | 0.953 mean (every object ≥ 0.87; baseline 0.774) | [shadow](#shadow) |
| 512² hard shadow, one core | ≤ 0.2 s | 0.17 s CPU | [shadow](#shadow) |
| loky vs Dask vs Ray images/min | — | Dask ≈ loky, Ray ~0.5–0.75× (actor pool per call); shards byte-identical | [cluster](#cluster) |

"""


def main():
    parts = [SUMMARY]
    for name in ORDER:
        p = ROOT / "docs" / "benchmarks" / f"{name}.md"
        if p.exists():
            text = p.read_text().strip()
            # demote the topic's own headings one level below this page's
            lines = [("#" + l if l.startswith("#") else l) for l in text.splitlines()]
            parts.append(f'<a id="{name}"></a>\n\n' + "\n".join(lines) + "\n")
    (ROOT / "docs" / "benchmarks.md").write_text("\n".join(parts))
    print("wrote docs/benchmarks.md")


if __name__ == "__main__":
    main()
