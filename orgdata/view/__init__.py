"""``orgdata view``: a read-only browser view of a dataset (a folder or ``s3://``), or of a
prediction folder against its dataset.

- :mod:`.source` opens the shards lazily (Parquet metadata, then one row group per request) and
  keeps a small index of the filterable columns, built on first open and cached on disk;
- :mod:`.pictures` draws the PNGs server-side (numpy, matplotlib's object API, Pillow);
- :mod:`.app` is the Flask application (Jinja2 templates, two static files of its own);
- :mod:`.serve` runs it on werkzeug's threaded server and stops on the project's stop signals.

Needs the ``view`` extra (Flask). docs/view.md describes the pages and why these parts.
"""
