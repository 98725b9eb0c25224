"""Dataset tools behind the CLI: validate, preview, stats, export (logic only; click lives in orgdata.cli)."""
