"""The formats a release bundle can hold (`export --format`), in one light module the CLI reads at start-up."""
from __future__ import annotations

#: Every format `export` writes; parquet is always written, the others on request.
FORMATS = ("parquet", "mcap", "npz", "pose", "rrd", "glb", "bvh", "fbx")
#: What `export` writes when no format is named.
DEFAULT_FORMATS = ("parquet", "mcap")
