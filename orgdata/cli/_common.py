"""Options shared by `orgdata render` and `orgdata plan` (the same plan must come out of both)."""
from __future__ import annotations

import click


def plan_options(f):
    """INPUTS, --out, --spec, --views, --seed, --limit, --renderer."""
    decorators = [
        click.argument("inputs", nargs=-1, required=True, type=click.Path(exists=True)),
        click.option("--out", "out", required=True, type=click.Path(file_okay=False),
                     help="Dataset directory."),
        click.option("--spec", "spec_path", default="preview", show_default=True,
                     help="Render spec: a TOML path or a built-in name (paper, preview, test)."),
        click.option("--views", type=int, default=None, help="Views per object (overrides the spec)."),
        click.option("--seed", type=int, default=0, show_default=True,
                     help="Global seed of the camera/light sampler."),
        click.option("--limit", type=int, default=None,
                     help="Only the first N objects (sorted by id)."),
        click.option("--renderer", type=click.Choice(["blender", "embree"]), default="blender",
                     show_default=True,
                     help="blender = Cycles RGB; embree = no Blender, shaded RGB (labels identical in kind)."),
    ]
    for d in reversed(decorators):
        f = d(f)
    return f
