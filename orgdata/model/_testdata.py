"""Procedural shard sets for tests and benchmarks (no Blender): trimesh primitives traced with
:class:`orgdata.geometry.tracer.Tracer`, shaded from the traced surface normals.

Not a renderer: the picture is Lambert shading of the first-hit normals with a per-object
colour, alpha = the traced mask. The labels are the real ones (``view_labels``). May be replaced
by the official procedural/Embree renderer of ``orgdata.pipeline`` later.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..dataset import format as fmt
from ..geometry.labels import view_labels
from ..geometry.sampler import sample_view, stable_id_int
from ..geometry.tracer import Tracer
from ..spec import load_spec

__all__ = ["procedural_mesh", "make_view", "write_shards"]


def procedural_mesh(object_id: str):
    """A composite trimesh (1–3 primitives) resting on z = 0, seeded by ``object_id``."""
    import trimesh  # lazy: trimesh takes seconds to import; only the mesh writers need it

    rng = np.random.default_rng(stable_id_int(object_id))
    parts = []
    z = 0.0
    for k in range(int(rng.integers(1, 4))):
        kind = rng.choice(["box", "cylinder", "sphere", "cone"])
        s = rng.uniform(0.3, 1.0, size=3) * (0.8 ** k)
        if kind == "box":
            m = trimesh.creation.box(extents=s)
        elif kind == "cylinder":
            m = trimesh.creation.cylinder(radius=s[0] / 2, height=s[2], sections=24)
        elif kind == "sphere":
            m = trimesh.creation.icosphere(subdivisions=2, radius=s[0] / 2)
        else:
            m = trimesh.creation.cone(radius=s[0] / 2, height=s[2], sections=24)
        ang = rng.uniform(0, 2 * np.pi)
        m.apply_transform(trimesh.transformations.rotation_matrix(ang, [0, 0, 1]))
        lo = m.bounds[0]
        off = rng.uniform(-0.2, 0.2, size=2) * (k > 0)
        m.apply_translation([off[0] - m.centroid[0], off[1] - m.centroid[1], z - lo[2]])
        z = m.bounds[1][2] * 0.95  # stack the next part on top
        parts.append(m)
    mesh = trimesh.util.concatenate(parts)
    mesh.apply_translation([0.0, 0.0, -mesh.bounds[0][2]])
    return mesh


def _shade(trace, colour, light=(0.4, -0.5, 0.75)) -> np.ndarray:
    """RGBA uint8: Lambert shading of normals estimated from the first-hit points."""
    P = trace.point_front
    gu = np.gradient(P, axis=1)
    gv = np.gradient(P, axis=0)
    n = np.cross(gu, gv)
    n /= np.linalg.norm(n, axis=-1, keepdims=True) + 1e-12
    L = np.asarray(light) / np.linalg.norm(light)
    lam = np.abs(np.nan_to_num(n @ L))
    shade = 0.25 + 0.75 * lam
    rgb = np.clip(shade[..., None] * np.asarray(colour)[None, None] * 255, 0, 255)
    rgb = np.where(trace.mask[..., None], rgb, 0.0)
    alpha = trace.mask.astype(np.float64) * 255
    return np.concatenate([rgb, alpha[..., None]], axis=-1).astype(np.uint8)


def make_view(object_id: str, view: int, spec, seed: int = 0, size: int | None = None,
              mesh=None, tracer=None) -> fmt.ViewRow:
    """One traced, shaded view of the procedural object ``object_id``."""
    mesh = procedural_mesh(object_id) if mesh is None else mesh
    tracer = Tracer(mesh.triangles) if tracer is None else tracer
    W = H = int(size) if size else None
    if W is None:
        W, H = spec.image.width, spec.image.height
    lo, hi = mesh.bounds
    center = (lo + hi) / 2
    radius = float(np.linalg.norm(mesh.vertices - center, axis=1).max())
    sv = sample_view(spec.camera, W, H, seed, object_id, view, center, radius)
    cam = sv.camera
    tr = tracer.trace(cam)
    labels = view_labels(tr, cam)
    colour = np.random.default_rng(stable_id_int(object_id) + 1).uniform(0.3, 1.0, 3)
    return fmt.ViewRow(
        object_id=object_id, view=view, source="procedural", seed=seed, width=W, height=H,
        vfov_deg=sv.vfov_deg, pitch_deg=cam.pitch_deg, roll_deg=cam.roll_deg,
        yaw_deg=cam.yaw_deg, K=cam.K, R=cam.R, camera_position=cam.position,
        object_to_world=np.eye(4), rgba=_shade(tr, colour), labels=labels,
        elevation_deg=sv.elevation_deg, fill=sv.fill, attempts=sv.attempts)


def write_shards(out_dir, object_ids, views: int = 2, spec="test", size: int | None = None,
                 seed: int = 0, views_per_shard: int = 64, row_group_size: int = 16,
                 full_labels: bool = False) -> list[Path]:
    """Write ``DIR/shards/shard-XXXXX.parquet`` for the given objects; returns the paths.
    ``full_labels``: every label channel stored (the format 3/4 layout) instead of format 5's."""
    spec = load_spec(spec) if isinstance(spec, (str, Path)) else spec
    shard_dir = Path(out_dir) / "shards"
    shard_dir.mkdir(parents=True, exist_ok=True)
    records, paths = [], []

    def flush():
        p = shard_dir / f"shard-{len(paths):05d}.parquet"
        pq.write_table(pa.Table.from_pylist(records, schema=fmt.SCHEMA), p,
                       row_group_size=row_group_size)
        paths.append(p)
        records.clear()

    for oid in object_ids:
        mesh = procedural_mesh(oid)
        tracer = Tracer(mesh.triangles)
        for v in range(views):
            row = make_view(oid, v, spec, seed, size, mesh, tracer)
            exr = fmt.encode_labels(row.labels, full=True) if full_labels else None
            records.append(fmt.row_to_record(row, labels_exr=exr))
            if len(records) >= views_per_shard:
                flush()
    if records:
        flush()
    return paths
