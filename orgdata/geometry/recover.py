"""Camera (vfov, pitch, roll) from a perspective field (geometry.md §6).

Both methods minimise the same objective over the valid pixels (finite latitude and up vector,
inside the optional mask):

    E(vfov, pitch, roll) = mean |λ - λ̂| + mean ∠(U, Û)        (reported in degrees)

where ``λ̂``, ``Û`` are the closed-form fields of the candidate camera
(:func:`~orgdata.geometry.fields.latitude_at`, :func:`~orgdata.geometry.fields.up_at`) with the
given (or centred) principal point. Yaw is unobservable: the recovered rotation has yaw 0.

- ``method="grid"`` (reference, the paper's exhaustive search): every candidate of a full grid
  over the parameter ranges (3° steps, on a 32×32-strided subset of the valid pixels), then
  exhaustive 7×7×7 grids around the best at steps 1°, 0.25°, 0.05°, 0.01° on every valid pixel.
  Tens of seconds at 512².
- ``method="fast"``: closed form, then local refinement. For a candidate focal length both
  fields are *linear* in world-up-in-camera ``a = R (0,0,1)``: ``(K⁻¹p / |K⁻¹p|) · a = sin λ``
  and ``U × (f a_x - a_z du, f a_y - a_z dv) = 0``. A 1D search over f of that 3×3 least
  squares (then ``θ = asin a_z``, ``φ = atan2(-a_x, -a_y)``) lands next to the optimum; Nelder–
  Mead on ``E`` finishes the job. It runs on ~1k block means of the valid pixels rather than on
  a random subset: every pixel contributes (noise averages down by the block side) and the
  samples keep the field's full spatial extent, which is what constrains the focal length.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .camera import Camera, focal_from_vfov, intrinsics, rotation_from_angles
from .fields import latitude_at, up_at

__all__ = ["CameraFit", "recover_camera", "field_residual"]

#: Default grid-search ranges (degrees).
VFOV_RANGE_DEG = (10.0, 120.0)
PITCH_RANGE_DEG = (-89.0, 89.0)
ROLL_RANGE_DEG = (-45.0, 45.0)
#: The reported residual is evaluated on at most this many regularly strided valid pixels.
RESIDUAL_PIXELS = 16384


@dataclass(frozen=True)
class CameraFit:
    """A recovered camera (up to yaw) and how well its fields explain the input.

    ``residual_deg`` = ``latitude_l1_deg + up_l1_deg`` over the valid pixels of the input
    (a regular stride of at most :data:`RESIDUAL_PIXELS` of them);
    ``n_pixels``: valid pixels; ``seconds``: wall time of the fit."""

    width: int
    height: int
    vfov_deg: float
    pitch_deg: float
    roll_deg: float
    principal_point: tuple[float, float]
    residual_deg: float
    latitude_l1_deg: float
    up_l1_deg: float
    n_pixels: int
    method: str
    seconds: float

    @property
    def K(self) -> np.ndarray:
        return intrinsics(self.width, self.height, np.radians(self.vfov_deg), self.principal_point)

    @property
    def R(self) -> np.ndarray:
        """World→camera rotation with yaw 0."""
        return rotation_from_angles(np.radians(self.pitch_deg), np.radians(self.roll_deg), 0.0)

    def camera(self, yaw_deg: float = 0.0, position=(0.0, 0.0, 0.0)) -> Camera:
        return Camera.from_angles(self.width, self.height, self.vfov_deg, self.pitch_deg,
                                  self.roll_deg, yaw_deg, position, self.principal_point)

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "vfov_deg": self.vfov_deg,
                "pitch_deg": self.pitch_deg, "roll_deg": self.roll_deg,
                "principal_point": list(self.principal_point),
                "residual_deg": self.residual_deg, "latitude_l1_deg": self.latitude_l1_deg,
                "up_l1_deg": self.up_l1_deg, "n_pixels": self.n_pixels, "method": self.method,
                "K": self.K.tolist(), "R": self.R.tolist()}


@dataclass
class _Samples:
    u: np.ndarray
    v: np.ndarray
    lat: np.ndarray
    ux: np.ndarray
    uy: np.ndarray


def _strided(idx_valid: np.ndarray, n_target: int) -> np.ndarray:
    """About ``n_target`` of the flat indices ``idx_valid`` at a regular stride (deterministic)."""
    if n_target <= 0 or len(idx_valid) <= n_target:
        return idx_valid
    step = len(idx_valid) / n_target
    return idx_valid[(np.arange(n_target) * step).astype(np.int64)]


def _prepare(latitude, up_x, up_y, mask, with_valid=False):
    lat = np.asarray(latitude, dtype=np.float64)
    ux = np.asarray(up_x, dtype=np.float64)
    uy = np.asarray(up_y, dtype=np.float64)
    if lat.ndim != 2 or ux.shape != lat.shape or uy.shape != lat.shape:
        raise ValueError(f"recover_camera: latitude {lat.shape}, up_x {ux.shape}, up_y {uy.shape} "
                         "must be equal (H, W) arrays")
    n = np.hypot(ux, uy)
    valid = np.isfinite(lat) & np.isfinite(n) & (n > 1e-6) & (np.abs(lat) <= np.pi / 2)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != lat.shape:
            raise ValueError(f"recover_camera: mask {mask.shape} does not match the field {lat.shape}")
        valid &= mask
    idx = np.flatnonzero(valid)
    if len(idx) < 16:
        raise ValueError(f"recover_camera: only {len(idx)} valid pixels (need ≥ 16)")
    out = lat, ux / np.where(n > 0, n, 1.0), uy / np.where(n > 0, n, 1.0), idx
    return out + (valid,) if with_valid else out


def _block_samples(lat, ux, uy, valid, target: int) -> _Samples:
    """Block means of the valid pixels (``b×b`` blocks, ``b`` chosen for ~``target`` blocks):
    mean position, mean latitude, mean (renormalised) up vector. Averaging b² pixels divides
    i.i.d. noise by b while the smooth fields are biased only to second order (~(b/f)²)."""
    H, W = lat.shape
    n = int(valid.sum())
    b = max(1, int(np.ceil(np.sqrt(n / max(target, 1)))))
    Hp, Wp = -(-H // b) * b, -(-W // b) * b
    w = np.zeros((Hp, Wp))
    w[:H, :W] = valid

    def bsum(a):
        z = np.zeros((Hp, Wp))
        z[:H, :W] = np.where(valid, a, 0.0)
        return z.reshape(Hp // b, b, Wp // b, b).sum(axis=(1, 3))

    cnt = w.reshape(Hp // b, b, Wp // b, b).sum(axis=(1, 3))
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    keep = cnt > 0
    c = cnt[keep]
    mx, my = bsum(ux)[keep] / c, bsum(uy)[keep] / c
    nn = np.hypot(mx, my)
    ok = nn > 1e-3  # up vectors that cancel out (vanishing point inside the block) say nothing
    return _Samples((bsum(u)[keep] / c)[ok], (bsum(v)[keep] / c)[ok], (bsum(lat)[keep] / c)[ok],
                    (mx / nn)[ok], (my / nn)[ok])


def _take(lat, ux, uy, idx) -> _Samples:
    W = lat.shape[1]
    v, u = np.divmod(idx, W)
    return _Samples(u.astype(np.float64), v.astype(np.float64), lat.ravel()[idx],
                    ux.ravel()[idx], uy.ravel()[idx])


def _errors(s: _Samples, width, height, vfov_deg, pitch_deg, roll_deg, pp):
    """Per-pixel |Δλ| and ∠(U, Û) in radians for one candidate camera."""
    K = intrinsics(width, height, np.radians(vfov_deg), pp)
    R = rotation_from_angles(np.radians(pitch_deg), np.radians(roll_deg), 0.0)
    lat_hat = latitude_at(K, R, s.u, s.v)
    gx, gy, _ = up_at(K, R, s.u, s.v)
    # atan2(|cross|, dot) is accurate near 0 where arccos is not; NaN Û (vanishing point) → π
    ang = np.arctan2(np.abs(s.ux * gy - s.uy * gx), s.ux * gx + s.uy * gy)
    return np.abs(s.lat - lat_hat), np.where(np.isfinite(ang), ang, np.pi)


def _objective(s, width, height, params, pp) -> float:
    dl, da = _errors(s, width, height, params[0], params[1], params[2], pp)
    return float(dl.mean() + da.mean())


def field_residual(latitude, up_x, up_y, camera: Camera, mask=None) -> tuple[float, float]:
    """(latitude L1, up-angle L1) in degrees of ``camera``'s fields against the given ones, over
    the valid pixels (finite values, inside ``mask``). The camera's yaw is irrelevant."""
    lat, ux, uy, idx = _prepare(latitude, up_x, up_y, mask)
    s = _take(lat, ux, uy, idx)
    lat_hat = latitude_at(camera.K, camera.R, s.u, s.v)
    gx, gy, _ = up_at(camera.K, camera.R, s.u, s.v)
    ang = np.arctan2(np.abs(s.ux * gy - s.uy * gx), s.ux * gx + s.uy * gy)
    ang = np.where(np.isfinite(ang), ang, np.pi)
    return float(np.degrees(np.abs(s.lat - lat_hat).mean())), float(np.degrees(ang.mean()))


# fast: closed form + refinement ------------------------------------------------------------

def _linear_up(s: _Samples, f: float, cx: float, cy: float):
    """Least-squares ``a`` (3,) for focal ``f`` and its normalised residual."""
    du, dv = s.u - cx, s.v - cy
    q = np.stack([du, dv, np.full_like(du, f)], axis=1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    A_up = np.stack([-s.uy, s.ux, (s.uy * du - s.ux * dv) / f], axis=1)
    A = np.concatenate([q, A_up])
    b = np.concatenate([np.sin(s.lat), np.zeros_like(du)])
    a = np.linalg.solve(A.T @ A + 1e-12 * np.eye(3), A.T @ b)
    n = np.linalg.norm(a)
    if not n > 0:
        return a, np.inf
    a = a / n
    return a, float(np.mean((A @ a - b) ** 2))


def _closed_form(s: _Samples, width, height, pp):
    cx, cy = pp
    vfovs = np.linspace(*VFOV_RANGE_DEG, 23)
    res = [_linear_up(s, focal_from_vfov(height, np.radians(x)), cx, cy)[1] for x in vfovs]
    k = int(np.argmin(res))
    lo, hi = vfovs[max(k - 1, 0)], vfovs[min(k + 1, len(vfovs) - 1)]
    # golden-section on the bracket
    g = (np.sqrt(5) - 1) / 2
    fun = lambda x: _linear_up(s, focal_from_vfov(height, np.radians(x)), cx, cy)[1]
    x1, x2 = hi - g * (hi - lo), lo + g * (hi - lo)
    f1, f2 = fun(x1), fun(x2)
    for _ in range(18):
        if f1 < f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - g * (hi - lo)
            f1 = fun(x1)
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + g * (hi - lo)
            f2 = fun(x2)
    vfov = (lo + hi) / 2
    a, _ = _linear_up(s, focal_from_vfov(height, np.radians(vfov)), cx, cy)
    pitch = np.degrees(np.arcsin(np.clip(a[2], -1, 1)))
    roll = np.degrees(np.arctan2(-a[0], -a[1]))
    return np.array([vfov, pitch, roll])


def _fit_fast(s: _Samples, width, height, pp):
    from scipy.optimize import minimize  # lazy: scipy.optimize costs ~0.7 s to import

    x0 = _closed_form(s, width, height, pp)
    simplex = x0 + np.array([[0, 0, 0], [0.3, 0, 0], [0, 0.3, 0], [0, 0, 0.3]])
    r = minimize(lambda x: _objective(s, width, height, x, pp), x0, method="Nelder-Mead",
                 options={"initial_simplex": simplex, "xatol": 5e-4, "fatol": 1e-9,
                          "maxiter": 600})
    return r.x


# grid: exhaustive reference -----------------------------------------------------------------

def _batch_objective(s: _Samples, width, height, pp, vfov_deg: float, pitch_deg, roll_deg):
    """``E`` for one vfov and many (pitch, roll) candidates ``(M,)`` at once, in radians.

    The batched twin of :func:`_errors` (same formulas as ``latitude_at`` / ``up_at``, which
    take one camera at a time); ``test_recover`` checks that the two agree."""
    f = focal_from_vfov(height, np.radians(vfov_deg))
    th, ph = np.radians(pitch_deg)[:, None], np.radians(roll_deg)[:, None]
    ax, ay, az = -np.sin(ph) * np.cos(th), -np.cos(ph) * np.cos(th), np.sin(th)
    du, dv = s.u - pp[0], s.v - pp[1]
    x, y = du / f, dv / f
    lat_hat = np.arcsin(np.clip((ax * x + ay * y + az) / np.sqrt(x * x + y * y + 1.0), -1, 1))
    gx, gy = f * ax - az * du, f * ay - az * dv
    ang = np.arctan2(np.abs(s.ux * gy - s.uy * gx), s.ux * gx + s.uy * gy)
    return np.abs(s.lat - lat_hat).mean(axis=1) + ang.mean(axis=1)


def _grid_level(s, width, height, pp, vfovs, pitches, rolls, chunk_elems=4_000_000):
    P, Rr = (a.ravel() for a in np.meshgrid(pitches, rolls, indexing="ij"))
    step = max(1, chunk_elems // max(len(s.u), 1))
    best, best_x = np.inf, None
    for fv in vfovs:
        for i in range(0, len(P), step):
            e = _batch_objective(s, width, height, pp, fv, P[i:i + step], Rr[i:i + step])
            k = int(np.argmin(e))
            if e[k] < best:
                best, best_x = float(e[k]), np.array([fv, P[i + k], Rr[i + k]])
    return best_x


def _fit_grid(s_coarse, s_full, width, height, pp, ranges, coarse_step_deg=3.0,
              steps_deg=(1.0, 0.25, 0.05, 0.01)):
    grids = [np.arange(lo, hi + 1e-9, coarse_step_deg) for lo, hi in ranges]
    x = _grid_level(s_coarse, width, height, pp, *grids)
    for step in steps_deg:
        # 7 values per axis at ±3 steps: covers ±half the previous step (3·0.25 ≥ 1/2, ...)
        offs = np.linspace(-3 * step, 3 * step, 7)
        x = _grid_level(s_full, width, height, pp, *(x[i] + offs for i in range(3)))
    return x


def recover_camera(latitude, up_x, up_y, mask=None, principal_point=None, method: str = "fast",
                   max_pixels: int | None = None, ranges_deg=None) -> CameraFit:
    """Recover (vfov, pitch, roll) from latitude (radians) and unit up fields (image axes, y down).

    ``mask``: optional ``(H, W)`` bool of pixels to trust (e.g. the object); NaN pixels are
    always ignored. ``principal_point``: ``(cx, cy)``, default the image centre ``((W-1)/2,
    (H-1)/2)`` (carry it along after a crop). ``method``: ``"fast"`` or ``"grid"`` (module
    docstring). ``max_pixels``: pixels used by the fit (fast default 4096; grid default all for
    its fine levels; for fast it is the number of block means, default 1024). ``ranges_deg``: grid ranges ``((vfov), (pitch), (roll))``.
    """
    t0 = time.perf_counter()
    lat, ux, uy, idx, valid = _prepare(latitude, up_x, up_y, mask, with_valid=True)
    H, W = lat.shape
    pp = ((W - 1) / 2.0, (H - 1) / 2.0) if principal_point is None else tuple(map(float, principal_point))
    if method == "fast":
        s = _block_samples(lat, ux, uy, valid, 1024 if max_pixels is None else max_pixels)
        x = _fit_fast(s, W, H, pp)
    elif method == "grid":
        ranges = ranges_deg or (VFOV_RANGE_DEG, PITCH_RANGE_DEG, ROLL_RANGE_DEG)
        s_full = _take(lat, ux, uy, _strided(idx, max_pixels or 0))
        s_coarse = _take(lat, ux, uy, _strided(idx, 1024))
        x = _fit_grid(s_coarse, s_full, W, H, pp, ranges)
    else:
        raise ValueError(f"recover_camera: method must be 'fast' or 'grid', got {method!r}")
    vfov, pitch, roll = (float(v) for v in x)
    roll = float((roll + 180.0) % 360.0 - 180.0)
    s_all = _take(lat, ux, uy, _strided(idx, RESIDUAL_PIXELS))
    dl, da = _errors(s_all, W, H, vfov, pitch, roll, pp)
    lat_l1, up_l1 = float(np.degrees(dl.mean())), float(np.degrees(da.mean()))
    return CameraFit(W, H, vfov, pitch, roll, pp, lat_l1 + up_l1, lat_l1, up_l1, len(idx), method,
                     time.perf_counter() - t0)
