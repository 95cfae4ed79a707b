"""benchmarks/hand_depth.py's clip cache: tables are read back while they are of this code's schema version, and a
cache written at another version is annotated again."""
from __future__ import annotations

import pyarrow as pa
import pyarrow.parquet as pq

from benchmark_modules import load_benchmark

from tamaththul3d import schemas

class _Worker:
    """Stands for the embedded worker: counts its annotations and returns one tiny table of this code's version."""

    def __init__(self):
        self.calls = 0

    def annotate_video(self, video_id, uri):
        self.calls += 1
        table = pa.table({"x": [1, 2]}).replace_schema_metadata({schemas.VERSION_KEY: schemas.SCHEMA_VERSION})
        return type("Result", (), {"tables": {"keypoints": table}})()


def test_a_cache_of_another_schema_version_is_annotated_again(tmp_path, capsys):
    bench, worker, clip = load_benchmark("hand_depth"), _Worker(), tmp_path / "clip.mp4"
    assert bench.cached_tables(tmp_path / "none") is None
    first = bench.image_tables(worker, clip, tmp_path / "cache")
    again = bench.image_tables(worker, clip, tmp_path / "cache")
    assert worker.calls == 1 and again["keypoints"].equals(first["keypoints"])
    stale = pa.table({"x": [1]}).replace_schema_metadata({schemas.VERSION_KEY: b"0.9.0"})
    pq.write_table(stale, tmp_path / "cache" / "clip" / "keypoints.parquet")
    assert bench.cached_tables(tmp_path / "cache" / "clip") is None
    assert "cached at schema 0.9.0" in capsys.readouterr().err
    assert bench.image_tables(worker, clip, tmp_path / "cache")["keypoints"].num_rows == 2 and worker.calls == 2
    assert bench.image_tables(worker, clip, tmp_path / "cache", read_cache=False) and worker.calls == 3
