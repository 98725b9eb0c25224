"""orgdata: training data, checks and models for single-image object-ground reconstruction (ORG).

Layout: ``orgdata.geometry`` (pure numpy: camera, fields, sampler, tracer, reprojection, metrics),
``orgdata.dataset`` (Parquet/EXR format, shards, manifest), ``orgdata.blender`` (the only code
that imports bpy, inside workers), ``orgdata.pipeline`` (render orchestration and backends),
``orgdata.tools`` (validate, preview, stats, export), ``orgdata.model`` (torch, optional extra),
``orgdata.cli`` (thin click front end).
"""
__version__ = "0.1.0"
