"""Assemble the stored label channels of one view from a trace and the closed-form fields."""
from __future__ import annotations

import numpy as np

from .camera import Camera
from .fields import perspective_fields
from .tracer import TraceResult

__all__ = ["view_labels"]


def view_labels(trace: TraceResult, camera: Camera) -> dict[str, np.ndarray]:
    """Channels of :data:`orgdata.dataset.format.LABEL_CHANNELS` as float64 ``(H, W)`` arrays.

    Float channels are NaN where they have no value: pixel heights and depths off the object,
    up vectors at pixels flagged singular (next to the vertical vanishing point)."""
    pf = perspective_fields(camera)
    return {
        "ph_front": trace.ph_front_px,
        "ph_back": trace.ph_back_px,
        "depth_front": trace.depth_front,
        "depth_back": trace.depth_back,
        "latitude": pf.latitude,
        "up_x": pf.up_x,
        "up_y": pf.up_y,
        "mask": trace.mask.astype(np.float64),
    }
