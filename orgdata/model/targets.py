"""Training-time encodings of the ORG labels (pure numpy; geometry.md §4 last paragraph).

Network channel order (:data:`CHANNELS`), all at full image resolution:

====  ============  ==========================================  ==================
 ch   name          encoding                                    defined on
====  ============  ==========================================  ==================
 0    ph_front      ``ph_front_px / H`` (H = network input height)  object pixels
 1    ph_back       ``ph_back_px / H``                          object pixels
 2    latitude      ``λ / π + ½`` (λ radians; 0.5 = horizon)    every pixel
 3    up_sin        ``sin θ_up``                                every non-singular pixel
 4    up_cos        ``cos θ_up``                                every non-singular pixel
====  ============  ==========================================  ==================

``θ_up = atan2(up_y, up_x)`` in image axes (x right, y **down**), measured from +x toward +y
(clockwise on screen). An upright camera has ``up = (0, -1)``, i.e. ``θ_up = -π/2``,
``(sin, cos) = (-1, 0)``. Because ``(up_x, up_y)`` is a unit vector, ``sin θ_up = up_y`` and
``cos θ_up = up_x``.
"""
from __future__ import annotations

import numpy as np

__all__ = ["CHANNELS", "encode_targets", "decode_outputs"]

CHANNELS = ("ph_front", "ph_back", "latitude", "up_sin", "up_cos")


def encode_targets(ph_front_px, ph_back_px, latitude, up_x, up_y, mask, height: int,
                   unit_up: bool = False):
    """Targets ``(5, H, W)`` float32 (0 where undefined) and validity ``(5, H, W)`` bool.

    Inputs are ``(H, W)`` maps in storage units (pixels, radians, unit vector); NaN = no value.
    Pixel heights count only on ``mask``. ``unit_up``: the up maps are exactly unit already
    (closed form), skip renormalising (stored float16 maps are renormalised)."""
    mask = np.asarray(mask) > 0.5
    t = np.empty((5,) + mask.shape, np.float32)
    with np.errstate(invalid="ignore", divide="ignore"):
        np.multiply(ph_front_px, np.float32(1 / height), out=t[0], casting="unsafe")
        np.multiply(ph_back_px, np.float32(1 / height), out=t[1], casting="unsafe")
        np.multiply(latitude, 1 / np.pi, out=t[2], casting="unsafe")
        t[2] += np.float32(0.5)
        # (sin, cos) of θ_up = atan2(up_y, up_x) without the trigonometry: the unit vector.
        t[3] = up_y
        t[4] = up_x
        if not unit_up:
            n = np.hypot(t[3], t[4])
            t[3] /= n
            t[4] /= n
    valid = np.isfinite(t)
    valid[:2] &= mask[None]
    np.copyto(t, 0.0, where=~valid)
    return t, valid


def decode_outputs(pred, height: int) -> dict[str, np.ndarray]:
    """Network output ``(5, H, W)`` (encoded) → storage units: ``ph_front``/``ph_back`` (pixels
    of an image ``height`` tall, clipped at 0), ``latitude`` (radians, clipped to ±π/2),
    ``up_x``/``up_y`` (the (cos, sin) pair renormalised to a unit vector)."""
    p = np.asarray(pred, dtype=np.float64)
    s, c = p[3], p[4]
    n = np.hypot(s, c)
    with np.errstate(invalid="ignore", divide="ignore"):
        ux = np.where(n > 0, c / n, np.nan)
        uy = np.where(n > 0, s / n, np.nan)
    return {
        "ph_front": np.maximum(p[0], 0.0) * height,
        "ph_back": np.maximum(p[1], 0.0) * height,
        "latitude": np.clip((p[2] - 0.5) * np.pi, -np.pi / 2, np.pi / 2),
        "up_x": ux,
        "up_y": uy,
    }
