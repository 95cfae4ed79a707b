"""A small annotate + resume with the run directory (and the manifest and one video) on a real S3 server
(SeaweedFS on loopback, the `s3_server` fixture), on a local Ray whose workers read and write S3 themselves."""
from __future__ import annotations

import io
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from run_fixtures import (
    assert_every_frame_once, frames_of, ledger_by_video, local_ray as local_ray_session, synthetic_config)
from tamaththul3d import storage
from tamaththul3d.workflow.run import driver
from tamaththul3d.workflow.run.rundir import RunDir

pytestmark = [pytest.mark.ray, pytest.mark.s3, pytest.mark.slow]


@pytest.fixture(scope="module")
def s3_ray(s3_server):
    """A local Ray whose processes see the S3 server's endpoint and credentials (AWS_* variables)."""
    with local_ray_session("t3d-s3-", s3_server.env()):
        yield s3_server


def _put_video(fs, path: str, frames: int = 10) -> None:
    import cv2
    local = Path(tempfile.mkdtemp()) / "clip.mp4"
    writer = cv2.VideoWriter(str(local), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (64, 48))
    rng = np.random.default_rng(0)
    for _ in range(frames):
        writer.write(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    writer.release()
    storage.write_bytes(fs, path, local.read_bytes())


def test_annotate_and_resume_with_the_run_directory_on_s3(s3_ray, standin_model_dir):
    server = s3_ray
    fs = server.filesystem()
    prefix = f"{server.bucket}/s3run"
    _put_video(fs, f"{prefix}/videos/real.mp4")
    ids = [f"s{i}" for i in range(5)]
    manifest = pa.table({"video_id": ids + ["real"],
                         "path": [f"synthetic://{v}?frames={9 + i}" for i, v in enumerate(ids)] + ["videos/real.mp4"],
                         "signer": ["a", "a", "b", "b", "c", "c"]})
    buf = io.BytesIO()
    pq.write_table(manifest, buf)
    storage.write_bytes(fs, f"{prefix}/manifest.parquet", buf.getvalue())
    config = synthetic_config(standin_model_dir, synthetic={"min_frames": 30, "max_frames": 30}, run={"workers": 2})
    run_uri = server.uri("s3run", "run")

    summary = driver.annotate([server.uri("s3run", "manifest.parquet")], run_uri, config=config, shard_size=2,
                              progress_stream=io.StringIO())
    assert summary.ok and summary.videos_done == 6 and summary.shards_total == 3
    rundir = RunDir.open(run_uri)
    assert rundir.manifest().column("path").to_pylist()[0] == server.uri("s3run", "videos", "real.mp4")
    expected = {**{v: frames_of(f"synthetic://{v}?frames={9 + i}") for i, v in enumerate(ids)}, "real": 10}
    assert_every_frame_once(rundir, expected)

    # Lose one shard's smoothed output and garble another's refine stage: resume redoes exactly those two.
    storage.delete(fs, f"{prefix}/run/stages/smoothed/shard-00000.parquet")
    stage = f"{prefix}/run/stages/refined/shard-00002.parquet"
    data = bytearray(storage.read_bytes(fs, stage))
    data[len(data) // 2] ^= 0xFF
    storage.write_bytes(fs, stage, bytes(data))
    resumed = driver.resume(run_uri, progress_stream=io.StringIO())
    assert resumed.ok and resumed.shards_run == 2
    assert_every_frame_once(rundir, expected)
    assert {r["attempts"] for r in ledger_by_video(rundir).values()} == {1, 2}
    status = driver.run_status(run_uri)
    assert (status.videos_done, status.shards_complete, status.lock) == (6, 3, None)
