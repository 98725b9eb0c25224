"""Procedural test objects with known geometry (trimesh), and writing them out as assets."""
from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["box", "cylinder", "composite_shape", "write_procedural_assets"]


def box(extents=(1.0, 1.0, 1.0)):
    """Axis-aligned box resting on z = 0, centred in x/y (Z-up world frame)."""
    import trimesh

    m = trimesh.creation.box(extents=extents)
    m.apply_translation((0, 0, extents[2] / 2.0))
    return m


def cylinder(radius=0.4, height=1.0, sections=64):
    """Upright cylinder resting on z = 0, axis along z."""
    import trimesh

    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    m.apply_translation((0, 0, height / 2.0))
    return m


def composite_shape(rng: np.random.Generator):
    """A random union of 2–4 primitives (boxes, cylinders, spheres, cones, tori) touching each
    other, resting on z = 0: varied silhouettes, overhangs and concavities for training."""
    import trimesh

    parts = []
    n = int(rng.integers(2, 5))
    top = 0.0
    for i in range(n):
        kind = rng.choice(["box", "cylinder", "sphere", "cone", "capsule"])
        s = rng.uniform(0.3, 1.0, size=3)
        if kind == "box":
            m = trimesh.creation.box(extents=s)
        elif kind == "cylinder":
            m = trimesh.creation.cylinder(radius=s[0] / 2, height=s[2], sections=32)
        elif kind == "sphere":
            m = trimesh.creation.icosphere(subdivisions=2, radius=s[0] / 2)
        elif kind == "cone":
            m = trimesh.creation.cone(radius=s[0] / 2, height=s[2], sections=32)
        else:
            m = trimesh.creation.capsule(radius=s[0] / 3, height=s[2], count=[16, 16])
        R = trimesh.transformations.random_rotation_matrix(rng.random(3)) if rng.random() < 0.5 else np.eye(4)
        m.apply_transform(R)
        lo, hi = m.bounds
        off = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), 0.0])
        # stack on what is there, or stand beside it on the ground
        off[2] = (top - lo[2] - 0.05) if (i > 0 and rng.random() < 0.6) else -lo[2]
        m.apply_translation(off)
        top = max(top, m.bounds[1][2])
        parts.append(m)
    return trimesh.util.concatenate(parts)


def write_procedural_assets(out_dir: str | Path, n: int, seed: int = 0, y_up: bool = True) -> list[Path]:
    """Write ``n`` composite shapes as OBJ files (Y-up like ordinary OBJ exports, so the
    importers' Y-up → Z-up conversion puts them back upright)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    paths = []
    for i in range(n):
        m = composite_shape(rng)
        if y_up:  # world (x, y, z) = file (x, -z, y)  ⇒  file = (x, z, -y)
            m.vertices = np.column_stack([m.vertices[:, 0], m.vertices[:, 2], -m.vertices[:, 1]])
        p = out / f"shape_{i:04d}.obj"
        m.export(p)
        paths.append(p)
    return paths
