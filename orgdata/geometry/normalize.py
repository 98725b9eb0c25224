"""Put an object on the ground: uniform scale to unit size, centred in x/y, lowest point at z = 0."""
from __future__ import annotations

import numpy as np

__all__ = ["ground_normalisation", "apply_transform", "YUP_TO_ZUP"]

#: File Y-up → world Z-up, the importers' convention: world (x, y, z) = file (x, -z, y).
YUP_TO_ZUP = np.array([[1.0, 0, 0, 0], [0, 0, -1.0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]])


def ground_normalisation(vertices: np.ndarray, size: float = 1.0) -> np.ndarray:
    """4x4 transform that scales ``vertices`` (n, 3) so the largest bounding-box extent is
    ``size``, centres the box in x and y, and moves the lowest vertex to z = 0."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if len(v) == 0 or not np.isfinite(v).all():
        raise ValueError("cannot normalise: no vertices or non-finite coordinates")
    lo, hi = v.min(axis=0), v.max(axis=0)
    extent = float((hi - lo).max())
    if extent <= 0:
        raise ValueError("cannot normalise: the geometry has zero extent")
    s = size / extent
    T = np.eye(4)
    T[:3, :3] *= s
    T[:3, 3] = -s * np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    return T


def apply_transform(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Apply a 4x4 affine transform to points ``(..., 3)``."""
    p = np.asarray(points, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]
