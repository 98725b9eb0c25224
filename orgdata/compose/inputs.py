"""The object to compose: a dataset row, or an image with predicted (or any) field maps.

One function, :func:`read_object`, turns the command line's OBJECT into an
:class:`orgdata.shadow.ShadowInput` (image, camera, pixel heights, mask, up field), so a change in
how predictions are stored is adapted here only:

- ``DATASET --row ID:VIEW``: the row's ground-truth labels and its camera (K, R, position);
- ``DATASET --row ID:VIEW --predictions PRED``: that view's pixel heights and fields from the
  prediction folder ``PRED`` (``orgdata predict --dataset``; read through
  :class:`~orgdata.dataset.reader.Dataset`, which opens its ``predictions.parquet``), camera
  recovered from the predicted fields (scale-free, yaw 0) by the recovery every command shares;
- ``PRED --row ID:VIEW``: a prediction folder is itself a dataset; its rows carry the camera
  recovered at prediction time;
- ``IMAGE --predictions PRED``: the row of ``PRED`` predicted from this image (``--row``, else the
  row whose id is the image's file stem, as ``orgdata predict --images`` names them);
- ``IMAGE --fields FIELDS.exr``: channels ``ph_front``, ``ph_back``, ``latitude``, ``up_x``,
  ``up_y`` (optional ``mask``), camera recovered from the fields.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageOps

from ..dataset.reader import Dataset, parse_row_ref
from ..errors import ParameterError
from ..shadow import ShadowInput, input_from_fields, input_from_row, read_fields

__all__ = ["read_object", "read_photo", "require_back"]


def _image_rgba(path: Path) -> np.ndarray:
    try:
        with Image.open(path) as im:
            return np.asarray(ImageOps.exif_transpose(im).convert("RGBA"))
    except Exception as e:  # noqa: BLE001 - PIL raises many types for bad files
        raise ValueError(f"{path}: not a readable image ({type(e).__name__}: {e})") from None


def read_photo(path) -> np.ndarray:
    """The background photo as ``(H, W, 3)`` uint8, upright (EXIF orientation applied, as a
    viewer shows it: ``--at`` and ``--horizon`` pixels refer to that image)."""
    return _image_rgba(Path(path))[..., :3]


def _prediction_row(pred_dir: Path, row_ref: str | None, image: Path | None):
    ds = Dataset(pred_dir)
    if row_ref is not None:
        obj, view = parse_row_ref(row_ref)
        return ds.get(obj, view)
    keys = [k for k in ds.keys() if k[0] == image.stem]
    if not keys:
        raise ParameterError(f"{pred_dir}: no prediction row for {image.name} (no object id "
                             f"{image.stem!r}); give $row_ref OBJECT_ID:VIEW")
    if len(keys) > 1:
        raise ParameterError(f"{pred_dir}: {len(keys)} prediction rows are named {image.stem!r} "
                             f"({', '.join(f'{o}:{v}' for o, v in keys[:5])}): pick one with $row_ref")
    return ds.get(*keys[0])


def _with_mask(pred: dict, row, where: str) -> dict:
    for c in ("ph_front", "ph_back"):
        if c in pred and pred[c].shape != (row.height, row.width):
            raise ValueError(f"{where}: {c} is {pred[c].shape[1]}x{pred[c].shape[0]}, the row's "
                             f"image is {row.width}x{row.height}")
    return pred if "mask" in pred else dict(pred, mask=row.labels["mask"])


def read_object(source, row_ref: str | None = None, predictions=None, fields=None) -> ShadowInput:
    """The object of ``orgdata compose`` (module docstring); ``ValueError``/``KeyError`` name the
    input that is wrong."""
    src = Path(source)
    if src.is_dir():
        if fields is not None:
            raise ParameterError("$fields goes with an IMAGE, not a dataset directory")
        if row_ref is None:
            raise ParameterError(f"{src} is a directory: give $row_ref OBJECT_ID:VIEW")
        obj, view = parse_row_ref(row_ref)
        row = Dataset(src).get(obj, view)
        if predictions is None:
            inp = input_from_row(row)
        else:
            prow = _prediction_row(Path(predictions), row_ref, None)
            where = f"{predictions}: row {row_ref}"
            inp = input_from_row(row, _with_mask(prow.labels, row, where), recover=True)
    else:
        if predictions is None and fields is None:
            raise ParameterError(f"{src} is an image: give $fields FIELDS.exr or $predictions DIR")
        if predictions is not None and fields is not None:
            raise ParameterError("give $fields or $predictions with an IMAGE, not both")
        rgba = _image_rgba(src)
        if fields is not None:
            if row_ref is not None:
                raise ParameterError("$row_ref goes with a DATASET_DIR or $predictions")
            inp = input_from_fields(rgba, read_fields(fields), source=str(src))
        else:
            prow = _prediction_row(Path(predictions), row_ref, src)
            if prow.rgba.shape[:2] != rgba.shape[:2]:
                raise ValueError(f"{src} is {rgba.shape[1]}x{rgba.shape[0]} but its prediction "
                                 f"{prow.object_id}:{prow.view} in {predictions} is "
                                 f"{prow.width}x{prow.height}")
            inp = input_from_row(prow)  # its image carries the mask predict used as alpha
            inp.source = f"{src} ({predictions}: {prow.object_id}:{prow.view})"
    require_back(inp)
    return inp


def require_back(inp: ShadowInput) -> None:
    """``ValueError`` naming the object when it has no back pixel heights on its mask (the slab
    would have no thickness: compose needs both surfaces)."""
    m = np.asarray(inp.mask, dtype=bool)
    ok = None if inp.ph_back is None else np.isfinite(np.asarray(inp.ph_back)) & m
    if ok is None or not ok.any():
        raise ValueError(f"{inp.source or 'object'}: no back pixel heights (ph_back is "
                         f"{'missing' if ok is None else 'NaN on every object pixel'}): compose "
                         "needs front and back pixel heights to build the object's slab")
