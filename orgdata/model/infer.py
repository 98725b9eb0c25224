"""Running a trained network on one picture at its own resolution (prediction of any objective)."""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

__all__ = ["forward_letterboxed", "resolve_device"]


def resolve_device(name: str) -> str:
    """``auto`` → ``cuda`` when torch sees a GPU, else ``cpu``; any other name as given."""
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return name


@torch.no_grad()
def forward_letterboxed(net, rgba: np.ndarray, size: int, device="cpu") -> tuple[np.ndarray, float]:
    """The network's raw outputs ``(C, H, W)`` float32 for an RGBA picture ``(H, W, 4)`` uint8,
    and the scale ``s`` it ran at.

    As in training the picture is premultiplied by its alpha (the object over black); it is scaled
    by ``s = size / max(H, W)`` (bilinear) and centred in the ``size``² input (padding black);
    the outputs are cropped back to the picture and resized bilinearly to ``H × W``. Outputs in
    pixel units of the network input (the ``org`` pixel heights) are in units of ``size / s``."""
    H, W = rgba.shape[:2]
    s = size / max(H, W)
    w, h = max(1, round(W * s)), max(1, round(H * s))
    small = np.asarray(Image.fromarray(rgba).resize((w, h), Image.BILINEAR), np.float32) / 255.0
    img = np.zeros((size, size, 3), np.float32)
    ox, oy = (size - w) // 2, (size - h) // 2
    img[oy:oy + h, ox:ox + w] = small[..., :3] * small[..., 3:4]
    x = torch.from_numpy(img.transpose(2, 0, 1)).unsqueeze(0).to(device)
    out = net(x)[:, :, oy:oy + h, ox:ox + w].float()
    out = F.interpolate(out, size=(H, W), mode="bilinear", align_corners=False)[0].cpu().numpy()
    return out, s
