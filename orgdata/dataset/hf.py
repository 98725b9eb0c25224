"""Hugging Face ``datasets`` feature metadata for orgdata's Parquet schemas (no ``datasets`` import).

``datasets`` reads a Parquet file's features from the schema metadata key ``huggingface``,
``{"info": {"features": {column: feature}}}`` (``datasets.Features.arrow_schema`` writes it,
``Features.from_arrow_schema`` reads it), and uses a column's feature only where the feature's
Arrow type equals the column's. :func:`with_features` writes that key for every column of a
schema, so ``datasets.load_dataset("parquet", data_files=...)`` decodes the image columns to
``PIL.Image`` and types the rest as their Arrow types say.
"""
from __future__ import annotations

import json

import pyarrow as pa

__all__ = ["IMAGE_TYPE", "HF_METADATA_KEY", "feature_of", "features_of", "with_features"]

#: The Arrow type of a ``datasets.Image()`` column: the PNG (or any image file) bytes, and a
#: path that is null when the bytes are the image.
IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
HF_METADATA_KEY = "huggingface"

_VALUES = {pa.string(): "string", pa.large_string(): "large_string", pa.binary(): "binary",
           pa.large_binary(): "large_binary", pa.bool_(): "bool", pa.int8(): "int8", pa.int16(): "int16",
           pa.int32(): "int32", pa.int64(): "int64", pa.uint8(): "uint8", pa.uint16(): "uint16",
           pa.uint32(): "uint32", pa.uint64(): "uint64", pa.float16(): "float16",
           pa.float32(): "float32", pa.float64(): "float64"}


def feature_of(t: pa.DataType, image: bool = False) -> dict:
    """The ``datasets`` feature (its ``to_dict`` form) of Arrow type ``t``: ``Image`` when
    ``image`` (``t`` must be :data:`IMAGE_TYPE`), else ``Value`` for scalars and ``List`` (with
    ``length`` for fixed-size lists) for lists, as ``datasets`` 3–5 name them."""
    if image:
        if t != IMAGE_TYPE:
            raise TypeError(f"an Image column must be {IMAGE_TYPE}, not {t}")
        return {"_type": "Image"}
    if t in _VALUES:
        return {"dtype": _VALUES[t], "_type": "Value"}
    if pa.types.is_fixed_size_list(t):
        return {"feature": feature_of(t.value_type), "length": t.list_size, "_type": "List"}
    if pa.types.is_list(t) or pa.types.is_large_list(t):
        return {"feature": feature_of(t.value_type), "_type": "List"}
    raise TypeError(f"no datasets feature for Arrow type {t}")


def features_of(schema: pa.Schema, images=()) -> dict:
    """``{column: feature}`` for every field of ``schema``; the columns named in ``images`` are
    images (:func:`feature_of`)."""
    return {f.name: feature_of(f.type, f.name in images) for f in schema}


def with_features(schema: pa.Schema, images=()) -> pa.Schema:
    """``schema`` with its ``huggingface`` metadata set from its own fields (other metadata kept)."""
    meta = dict(schema.metadata or {})
    meta[HF_METADATA_KEY.encode()] = json.dumps({"info": {"features": features_of(schema, images)}}).encode()
    return schema.with_metadata(meta)
