"""Run a trained ORG network on pictures: the predicted labels of each picture (no files).

Per image: the picture is premultiplied by its mask (as in training), letterboxed into the
network's square input (isotropic scale, centred padding), the 5 outputs are cropped back,
resized to the original resolution and decoded (:func:`~orgdata.model.targets.decode_outputs`).
The labels are then rounded to the precision the dataset row format stores (float16 fields,
24-bit pixel heights; :func:`orgdata.dataset.format.as_stored`), so that the prediction folder's geometry and every later reader
(``eval``, ``reconstruct``, ``shadow``) start from exactly the same numbers. Writing the
prediction folder (camera, depth, cloud, pictures, index) is :mod:`orgdata.tools.predictions`.

The object mask comes from the picture's alpha, a mask file per picture, or a user-provided
U²-Net ONNX file run offline through ``rembg`` (:class:`RembgMasker`); without any of these the
picture is refused (a whole-image "object" gives meaningless pixel heights).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from ..dataset import format as fmt
from ..errors import InputError, ParameterError
from ..fileio import sha256_file
from .infer import forward_letterboxed, resolve_device
from .targets import decode_outputs
from .train import latest_checkpoint, load_checkpoint

__all__ = ["Predictor", "load_predictor", "checkpoint_identity", "predict_image", "load_rgba",
           "image_has_alpha", "RembgMasker"]


@dataclass
class Predictor:
    """A loaded network and where it came from (``checkpoint``: :func:`checkpoint_identity`)."""

    net: torch.nn.Module
    size: int
    device: torch.device
    checkpoint: dict
    #: The run's object-split seed (``predict --dataset --split`` selects the run's own split).
    split_seed: int = 0

    def labels(self, rgba: np.ndarray) -> dict[str, np.ndarray]:
        return predict_image(self.net, rgba, self.size, self.device)


def checkpoint_identity(path) -> dict:
    """``{"path", "weights", "sha256", "step"}`` of a run directory (its latest checkpoint) or a
    ``.safetensors`` file: the weights' sha256 is what "the same checkpoint" means."""
    p = Path(path).resolve()
    if p.is_dir():
        info = latest_checkpoint(p)
        if info is None:
            raise FileNotFoundError(f"{p}: no checkpoint (checkpoints/latest.json missing)")
        weights, step = Path(info["weights"]).resolve(), int(info["step"])
    else:
        weights, step = p, -1
    return {"path": str(p), "weights": str(weights), "sha256": sha256_file(weights), "step": step}


def load_predictor(checkpoint, device="auto", size: int | None = None) -> Predictor:
    """Load a checkpoint for prediction. Refuses a checkpoint trained for another objective than
    ORG's labels (e.g. the depth ablation: score its maps with ``orgdata eval --depth``)."""
    dev = torch.device(resolve_device(device))
    ident = checkpoint_identity(checkpoint)
    # the weights file identified above (a run's latest.json is read once), refused by
    # load_checkpoint unless it is an ORG-objective checkpoint
    net, cfg, _ = load_checkpoint(ident["weights"], dev)
    ident["objective"] = "org"
    S = int(size or cfg.size)
    if S < 16:
        raise ValueError(f"network input size must be ≥ 16, got {S}")
    return Predictor(net, S, dev, ident, int(getattr(cfg, "split_seed", 0)))


def image_has_alpha(path) -> bool:
    """True if the image file has an alpha channel (or a transparency key). Raises ``ValueError``
    naming the file if it cannot be opened."""
    try:
        with Image.open(path) as im:
            return "A" in im.getbands() or "transparency" in im.info
    except Exception as e:  # noqa: BLE001 - PIL raises many types
        raise ValueError(f"{path}: cannot read image ({type(e).__name__}: {e})") from None


def load_rgba(path, mask_path=None, masker=None) -> np.ndarray:
    """RGBA uint8 of an image file; the alpha (object = 255) from ``mask_path`` (> 127 = object)
    if given, else from ``masker(rgb)`` if given, else the file's own alpha (> 127). Raises
    ``ValueError`` naming the file when it cannot be read, the mask does not match, or there is
    no mask at all."""
    path = Path(path)
    try:
        with Image.open(path) as im:
            has_alpha = "A" in im.getbands() or "transparency" in im.info
            rgba = np.array(im.convert("RGBA"))
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"{path}: cannot read image ({type(e).__name__}: {e})") from None
    if mask_path is not None:
        try:
            with Image.open(mask_path) as m:
                mk = np.asarray(m.convert("L"))
        except Exception as e:  # noqa: BLE001
            raise ValueError(f"{mask_path}: cannot read mask ({type(e).__name__}: {e})") from None
        if mk.shape != rgba.shape[:2]:
            raise ValueError(f"{mask_path}: mask is {mk.shape[1]}x{mk.shape[0]}, image {path} is "
                             f"{rgba.shape[1]}x{rgba.shape[0]}")
        rgba[..., 3] = np.where(mk > 127, 255, 0)
    elif masker is not None:
        rgba[..., 3] = np.where(masker(rgba[..., :3]) > 127, 255, 0)
    elif has_alpha:
        rgba[..., 3] = np.where(rgba[..., 3] > 127, 255, 0)
    else:
        raise ParameterError(f"{path}: no alpha channel and no mask: give $mask_path FILE for it (or "
                             "$masker U2NET.onnx)")
    if not (rgba[..., 3] > 0).any():
        raise ValueError(f"{mask_path or path}: the mask is empty (no object pixel)")
    return rgba


class RembgMasker:
    """Object masks from a user-provided U²-Net-family ONNX file (e.g. rembg's ``u2net.onnx``),
    run offline by rembg's ``u2net_custom`` session: nothing is downloaded. Needs ``rembg`` and
    ``onnxruntime`` (``pip install "rembg[cpu]"``), which orgdata does not install."""

    def __init__(self, model_path):
        p = Path(model_path).resolve()
        if not p.is_file():
            raise FileNotFoundError(f"{p}: no such mask model file")
        try:
            from rembg import new_session, remove  # lazy: optional, never installed by orgdata
        except ImportError as e:
            raise ParameterError(f"$masker needs rembg with onnxruntime (pip install 'rembg[cpu]'), "
                                 f"which is not installed here ({e}); or give $mask_path FILE per image") from None
        old = os.environ.get("U2NET_HOME")
        # rembg accepts custom model paths only inside its models directory: point it at the file's.
        os.environ["U2NET_HOME"] = str(p.parent)
        try:
            self._session = new_session("u2net_custom", model_path=str(p))
        except Exception as e:  # noqa: BLE001 - onnxruntime raises its own types
            raise ValueError(f"{p}: rembg cannot load it as a U²-Net ONNX model "
                             f"({type(e).__name__}: {e})") from None
        finally:
            if old is None:
                os.environ.pop("U2NET_HOME", None)
            else:
                os.environ["U2NET_HOME"] = old
        self._remove = remove

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        m = self._remove(Image.fromarray(np.ascontiguousarray(rgb, np.uint8)), session=self._session,
                         only_mask=True)
        return np.asarray(m.convert("L"))


#: The smallest picture side :func:`predict_image` accepts, px (contours and gradients of a
#: field need two samples per axis).
MIN_SIDE_PX = 2


@torch.no_grad()
def predict_image(net, rgba: np.ndarray, size: int, device="cpu") -> dict[str, np.ndarray]:
    """Labels of one RGBA picture (alpha > 127 = object) with the network at ``size``²:
    ``ph_front``, ``ph_back`` (pixels, NaN off the mask), ``latitude`` (radians), ``up_x``,
    ``up_y`` (unit, image axes; every pixel) and ``mask`` (1/0), float32 ``(H, W)`` at the
    row format's stored precision."""
    H, W = rgba.shape[:2]
    if H < MIN_SIDE_PX or W < MIN_SIDE_PX:  # no field, picture or camera can be made of it
        raise InputError(f"the picture is {W}×{H} px; predict needs at least "
                         f"{MIN_SIDE_PX}×{MIN_SIDE_PX}")
    out, s = forward_letterboxed(net, rgba, size, device)
    # ph was encoded as ph / (network input height) = ph_orig * s / size.
    lab = decode_outputs(out, height=size / s)
    mask = rgba[..., 3] > 127
    for k in ("ph_front", "ph_back"):
        lab[k] = np.where(mask, lab[k], np.nan)
    lab["mask"] = mask.astype(np.float32)
    return fmt.as_stored(lab)
