"""orgdata: training data, checks and models for single-image object-ground reconstruction (ORG).

The rooms (subpackages), what each may import and where each rule lives: docs/architecture.md.
"""
__version__ = "0.1.0"
