"""Helpers shared by the run tests (runner, driver, faults, S3, CLI): synthetic configs and corpora, checks that
every frame is present exactly once, Ray environment, and a pixel-gated body estimator plugin."""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np
import pyarrow as pa

from tamaththul3d.workflow.config import Config, load_config

HERE = Path(__file__).resolve().parent
SYNTHETIC_BACKENDS = {s: {"backend": "synthetic"} for s in ("keypoints", "detect", "body", "hand", "face")}


def synthetic_config(standin_model_dir: Path, **sections: Mapping[str, Any]) -> Config:
    """Synthetic estimators (no pixels needed), the session's stand-in body model, a short refinement."""
    overrides: dict[str, dict[str, Any]] = {k: dict(v) for k, v in SYNTHETIC_BACKENDS.items()}
    overrides["body_model"] = {"path": str(standin_model_dir)}
    overrides["refine"] = {"iterations": 5}
    for sec, values in sections.items():
        overrides.setdefault(sec, {}).update(values)
    return load_config(overrides=overrides)


def synthetic_image_stage(standin_model_dir: Path, video_id: str, frames: int, **sections: Mapping[str, Any],
                          ) -> tuple[Config, Any, Any]:
    """(config, worker, image result): one 640x480, 30 fps synthetic video of `frames` frames through a shard
    worker's image operators under `synthetic_config(standin_model_dir, **sections)`."""
    from tamaththul3d.workflow.run.runner import ShardWorker

    config = synthetic_config(standin_model_dir, **sections)
    worker = ShardWorker(config)
    image = worker.annotate_video(video_id, f"synthetic://{video_id}?frames={frames}&width=640&height=480&fps=30")
    return config, worker, image


def config_toml(config: Config) -> str:
    """A TOML file for `config` (the keys that differ from the defaults), for CLI tests."""
    import json
    default = load_config().to_dict()
    lines = []
    for sec, values in config.to_dict().items():
        changed = {k: v for k, v in values.items() if v != default[sec][k] and v is not None}
        if changed:
            lines.append(f"[{sec}]")
            lines += [f"{k} = {json.dumps(v)}" for k, v in changed.items()]
    return "\n".join(lines) + "\n"


def synthetic_uris(n: int, frames: int = 12, prefix: str = "v") -> dict[str, str]:
    """video id -> synthetic:// URI of a video with `frames` + (i % 3) frames."""
    return {f"{prefix}{i:03d}": f"synthetic://{prefix}{i:03d}?frames={frames + i % 3}&width=320&height=240"
            for i in range(n)}


def frames_of(uri: str) -> int:
    from tamaththul3d.media import parse_synthetic
    return parse_synthetic(uri).frames


def stage_table(rundir, operator: str) -> pa.Table:
    """Every shard's table of one stage (checksums verified), concatenated."""
    tables = [rundir.read_stage(operator, s) for s in rundir.shards() if rundir.read_marker(operator, s)]
    return pa.concat_tables(tables, promote_options="default")


def assert_every_frame_once(rundir, expected_frames: Mapping[str, int], tables=("keypoints", "smoothed")) -> None:
    """Each listed stage table holds frames 0..N-1 of every expected video exactly once, and no other video."""
    for op in tables:
        table = stage_table(rundir, op)
        vids = table.column("video_id").to_numpy(zero_copy_only=False)
        idx = table.column("frame_index").to_numpy()
        assert set(vids.tolist()) == set(expected_frames), (op, set(vids.tolist()) ^ set(expected_frames))
        for vid, n in expected_frames.items():
            got = np.sort(idx[vids == vid])
            np.testing.assert_array_equal(got, np.arange(n), err_msg=f"{op} {vid}")


def ledger_by_video(rundir) -> dict[str, dict]:
    return {r["video_id"]: r for r in rundir.ledger().to_pylist()}


def markers_written(rundir, operator: str = "smoothed") -> int:
    """How many shards have a completion marker of `operator` (a cheap progress probe: one listing)."""
    from tamaththul3d import storage
    return len(storage.list_files(rundir.fs, rundir.path("markers", operator), suffix=".json"))


def ray_environment(tmp_dir: Path) -> dict[str, str]:
    """Environment for Ray in tests: no token auth, caches and Ray's temp dir of the test's own, and this folder
    on PYTHONPATH so that Ray workers can import the plugin below. RAY_TMPDIR moves what Ray writes outside a
    session folder (ray_current_cluster) there too."""
    (tmp_dir / "ray").mkdir(parents=True, exist_ok=True)
    return {"RAY_AUTH_MODE": "disabled", "RAY_TMPDIR": str(tmp_dir), "XDG_CACHE_HOME": str(tmp_dir / "cache"),
            "MPLCONFIGDIR": str(tmp_dir / "mpl"), "TAMATHTHUL3D_RAY_TMPDIR": str(tmp_dir / "ray"),
            "PYTHONPATH": os.pathsep.join(p for p in (str(HERE), str(HERE.parents[1]),
                                                      os.environ.get("PYTHONPATH", "")) if p)}



@contextlib.contextmanager
def local_ray(prefix: str, extra_env: Mapping[str, str] | None = None) -> Iterator[Path]:
    """A local Ray (2 CPUs) with `ray_environment` (plus `extra_env`) set before Ray starts, so its processes and
    workers inherit it; yields the temp folder. Ray is shut down and the environment restored on exit."""
    tmp = Path(tempfile.mkdtemp(prefix=prefix))
    saved = dict(os.environ)
    os.environ.update({**ray_environment(tmp), **(extra_env or {})})
    import ray
    ray.init(num_cpus=2, include_dashboard=False, _temp_dir=str(tmp / "ray"), log_to_driver=False)
    try:
        yield tmp
    finally:
        ray.shutdown()
        os.environ.clear()
        os.environ.update(saved)

class UniformFrameBody:
    """[body] plugin for the fault tests: the synthetic body estimator, except that like MediaPipe on a uniform grey
    frame it finds no person where a frame's pixels are (nearly) all equal. It sees real decoded pixels, so a
    generated blank clip is a person-less input."""

    def __init__(self, config, context):
        from tamaththul3d.operators.backends.synthetic import SyntheticBodyBackend
        self.inner = SyntheticBodyBackend(config, context)

    def setup(self) -> None:
        self.inner.setup()

    def identity(self) -> dict[str, Any]:
        return {"model": "synthetic body, no person in uniform frames (tests)"}

    def predict(self, frames, inputs, stats):
        columns = dict(self.inner.predict(frames, inputs, stats))
        # Per-frame pixel spread: a blank frame (up to codec noise) holds nobody.
        spread = frames.images.reshape(len(frames), -1).astype(np.int16)
        blank = (spread.max(axis=1) - spread.min(axis=1)) <= 8
        columns["body_valid"] = np.asarray(columns["body_valid"], bool) & ~blank
        return columns


class SlowBody:
    """[body] plugin for the lock tests: the synthetic body estimator, 1 s per frame batch, so that a driver is
    certainly still running while another process asks for its run directory."""

    def __init__(self, config, context):
        from tamaththul3d.operators.backends.synthetic import SyntheticBodyBackend
        self.inner = SyntheticBodyBackend(config, context)

    def setup(self) -> None:
        self.inner.setup()

    def identity(self) -> dict[str, Any]:
        return {"model": "synthetic body, 1 s per batch (tests)"}

    def predict(self, frames, inputs, stats):
        import time
        time.sleep(1.0)
        return self.inner.predict(frames, inputs, stats)


class PacedBody(SlowBody):
    """[body] plugin for the live-progress tests: the synthetic body estimator, 0.25 s per frame batch, so that a
    shard of a few short videos takes long enough for the driver's live line to be seen moving."""

    def identity(self) -> dict[str, Any]:
        return {"model": "synthetic body, 0.25 s per batch (tests)"}

    def predict(self, frames, inputs, stats):
        import time
        time.sleep(0.25)
        return self.inner.predict(frames, inputs, stats)
