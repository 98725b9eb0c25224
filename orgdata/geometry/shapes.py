"""Procedural test objects with known geometry (trimesh), and writing them out as assets."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

__all__ = ["box", "cylinder", "composite_shape", "write_procedural_assets", "on_slab", "separated_pair",
           "write_obj", "simple_shape", "wire_chair", "write_textured_obj", "grid_texture"]


def box(extents=(1.0, 1.0, 1.0)):
    """Axis-aligned box resting on z = 0, centred in x/y (Z-up world frame)."""
    import trimesh  # lazy: trimesh takes seconds to import; only the mesh writers need it

    m = trimesh.creation.box(extents=extents)
    m.apply_translation((0, 0, extents[2] / 2.0))
    return m


def cylinder(radius=0.4, height=1.0, sections=64):
    """Upright cylinder resting on z = 0, axis along z."""
    import trimesh  # lazy: trimesh takes seconds to import; only the mesh writers need it

    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    m.apply_translation((0, 0, height / 2.0))
    return m


def composite_shape(rng: np.random.Generator):
    """A random union of 2–4 primitives (boxes, cylinders, spheres, cones, tori) touching each
    other, resting on z = 0: varied silhouettes, overhangs and concavities for training."""
    import trimesh  # lazy: trimesh takes seconds to import; only the mesh writers need it

    parts = []
    n = int(rng.integers(2, 5))
    top = 0.0
    for i in range(n):
        kind = rng.choice(["box", "cylinder", "sphere", "cone", "capsule"])
        s = rng.uniform(0.3, 1.0, size=3)
        m = _primitive(kind, s, detail=1)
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
        if y_up:
            m.vertices = _to_y_up(m.vertices)
        p = out / f"shape_{i:04d}.obj"
        m.export(p)
        paths.append(p)
    return paths


def simple_shape(rng: np.random.Generator):
    """One primitive (box, cylinder, sphere, cone, capsule, torus) of random proportions resting on
    z = 0: a clean single object (one connected part, nothing flat on the ground)."""
    import trimesh  # lazy: trimesh takes seconds to import; only the mesh writers need it

    kind = rng.choice(["box", "cylinder", "sphere", "cone", "capsule", "torus"])
    m = _primitive(kind, rng.uniform(0.4, 1.0, size=3), detail=1.5)
    m.apply_translation((0, 0, -m.bounds[0][2]))
    return m


def _primitive(kind: str, s: np.ndarray, detail: float = 1.0):
    """A trimesh primitive of size ``s`` (x, y, z extents; radii from ``s[0]``); ``detail``
    scales its tessellation (1: 32 sections, icosphere subdivision 2)."""
    import trimesh  # lazy: trimesh takes seconds to import; only the mesh writers need it

    sec = int(round(32 * detail))
    if kind == "box":
        return trimesh.creation.box(extents=s)
    if kind == "cylinder":
        return trimesh.creation.cylinder(radius=s[0] / 2, height=s[2], sections=sec)
    if kind == "sphere":
        return trimesh.creation.icosphere(subdivisions=2 if detail <= 1 else 3, radius=s[0] / 2)
    if kind == "cone":
        return trimesh.creation.cone(radius=s[0] / 2, height=s[2], sections=sec)
    if kind == "capsule":
        return trimesh.creation.capsule(radius=s[0] / 3, height=s[2], count=[sec // 2, sec // 2])
    if kind == "torus":
        return trimesh.creation.torus(major_radius=s[0] / 2, minor_radius=s[0] / 6, major_sections=sec,
                                      minor_sections=16)
    raise ValueError(f"unknown primitive {kind!r}")


def on_slab(mesh, margin: float = 0.5, thickness: float = 0.004):
    """``mesh`` standing on a thin slab (a baked-in floor): the slab extends ``margin`` × the
    object's size beyond it on every side and is ``thickness`` × its height thick."""
    import trimesh  # lazy: trimesh takes seconds to import; only the mesh writers need it

    lo, hi = mesh.bounds
    size = hi - lo
    t = thickness * size[2]
    slab = trimesh.creation.box(extents=(size[0] * (1 + 2 * margin), size[1] * (1 + 2 * margin), t))
    slab.apply_translation(((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, t / 2))
    obj = mesh.copy()
    obj.apply_translation((0, 0, t - lo[2]))
    return trimesh.util.concatenate([slab, obj])


def separated_pair(a, b, gap: float = 1.2):
    """Two objects side by side along x with a gap of ``gap`` × the larger one's size: not one
    object (a scene)."""
    import trimesh  # lazy: trimesh takes seconds to import; only the mesh writers need it

    a, b = a.copy(), b.copy()
    s = max(float(np.ptp(a.vertices, axis=0).max()), float(np.ptp(b.vertices, axis=0).max()))
    a.apply_translation((-a.bounds[1][0] - gap * s / 2, 0, -a.bounds[0][2]))
    b.apply_translation((-b.bounds[0][0] + gap * s / 2, 0, -b.bounds[0][2]))
    return trimesh.util.concatenate([a, b])


def wire_chair(leg_width: float = 0.012, size: float = 1.0):
    """A chair on wire legs, resting on z = 0: a seat (``size`` square, 0.5 high) and a backrest
    on four legs ``leg_width`` × ``size`` thick that stand on two floor runners (sled base). One
    body, whose legs are thinner than a pixel at small image sizes, so its silhouette breaks
    into the seat and the two runners in many views (a thin part's gap, not two objects)."""
    import trimesh  # lazy: trimesh takes seconds to import; only the mesh writers need it

    s, w = float(size), float(leg_width) * float(size)
    seat_z, seat_t, run_h, run_w = 0.5 * s, 0.06 * s, 0.05 * s, 0.08 * s
    parts = []

    def add(ext, centre):
        b = trimesh.creation.box(extents=ext)
        b.apply_translation(centre)
        parts.append(b)

    add((s, s, seat_t), (0, 0, seat_z + seat_t / 2))                        # seat
    add((s, 0.06 * s, 0.55 * s), (0, s / 2 - 0.03 * s, seat_z + seat_t + 0.275 * s))  # backrest
    inset = s / 2 - run_w / 2
    for x in (-inset, inset):
        add((run_w, s, run_h), (x, 0, run_h / 2))                            # runners
        for y in (-inset, inset):                                            # legs, runner to seat
            add((w, w, seat_z - run_h + 1e-3 * s), (x, y, run_h + (seat_z - run_h) / 2))
    return trimesh.util.concatenate(parts)


def grid_texture(size: int = 256, lines: int = 8, width: int = 3, background=(0, 0, 0),
                 line=(255, 0, 255)) -> np.ndarray:
    """``(size, size, 3)`` uint8: a ``background`` image with a ``lines`` × ``lines`` grid of
    ``line``-coloured lines ``width`` px wide (by default black with magenta lines: a dark
    material whose lines catch the light)."""
    img = np.empty((size, size, 3), dtype=np.uint8)
    img[:] = background
    period = size // lines
    on = (np.arange(size) % period) < width
    img[on, :] = line
    img[:, on] = line
    return img


def write_textured_obj(mesh, path: str | Path, texture: np.ndarray, y_up: bool = True) -> Path:
    """Write ``mesh`` (Z-up world frame) as an OBJ with an MTL whose diffuse map is ``texture``
    (``(H, W, 3)`` uint8, written as a PNG beside it; no specular). UVs are a cylindrical
    projection about the object's vertical axis (u: angle, v: height)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    c = v.mean(axis=0)
    u = (np.arctan2(v[:, 1] - c[1], v[:, 0] - c[0]) / (2 * np.pi)) % 1.0
    lo, hi = v[:, 2].min(), v[:, 2].max()
    vv = (v[:, 2] - lo) / max(hi - lo, 1e-12)
    out = _to_y_up(v) if y_up else v
    png = path.with_suffix(".png")
    Image.fromarray(np.ascontiguousarray(texture, dtype=np.uint8)).save(png)
    mtl = path.with_suffix(".mtl")
    mtl.write_text(f"newmtl m\nKd 1 1 1\nKs 0 0 0\nNs 1\nmap_Kd {png.name}\n")
    lines = [f"mtllib {mtl.name}", "usemtl m"]
    lines += [f"v {a:.7g} {b:.7g} {d:.7g}" for a, b, d in out]
    lines += [f"vt {a:.7g} {b:.7g}" for a, b in zip(u, vv)]
    lines += [f"f {a}/{a} {b}/{b} {d}/{d}" for a, b, d in np.asarray(mesh.faces, dtype=np.int64) + 1]
    path.write_text("\n".join(lines) + "\n")
    return path


def _to_y_up(vertices: np.ndarray) -> np.ndarray:
    """Z-up world vertices (n, 3) in a Y-up file's frame: world (x, y, z) = file (x, -z, y)
    ⇒ file = (x, z, -y) (the inverse of the importers' Y-up → Z-up turn)."""
    v = np.asarray(vertices)
    return np.column_stack([v[:, 0], v[:, 2], -v[:, 1]])


def write_obj(mesh, path: str | Path, y_up: bool = True, color: tuple[float, float, float] | None = None,
              emission: tuple[float, float, float] | None = None) -> Path:
    """Write ``mesh`` (Z-up world frame) as an OBJ, Y-up like ordinary exports unless ``y_up`` is
    False; ``color`` (linear RGB 0..1) adds an MTL with that diffuse colour and no specular,
    ``emission`` an emitted colour (MTL ``Ke``: a self-lit, always bright material)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    m = mesh.copy()
    if y_up:
        m.vertices = _to_y_up(m.vertices)
    text = m.export(file_type="obj", include_normals=False, include_texture=False)
    if color is not None or emission is not None:
        c = color if color is not None else (0.8, 0.8, 0.8)
        mtl = path.with_suffix(".mtl")
        ke = f"Ke {emission[0]:.4f} {emission[1]:.4f} {emission[2]:.4f}\n" if emission is not None else ""
        mtl.write_text(f"newmtl m\nKd {c[0]:.4f} {c[1]:.4f} {c[2]:.4f}\nKs 0 0 0\nNs 1\n{ke}")
        text = f"mtllib {mtl.name}\nusemtl m\n" + text
    path.write_text(text)
    return path
