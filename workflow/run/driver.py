"""The run commands: plan a run, annotate it, resume it (scheduling lives in workflow/scheduler.py, progress and
status in workflow/progress.py)."""
from __future__ import annotations

import logging
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import pyarrow as pa
import pyarrow.compute as pc

from tamaththul3d import operators as ops_pkg
from tamaththul3d.operators import pipeline

from tamaththul3d.workflow import code_version
from tamaththul3d.workflow.config import Config, from_dict
from tamaththul3d.workflow.run.ledger import state_counts
from tamaththul3d.workflow.run.plan import expand_inputs, plan_manifest
from tamaththul3d.workflow.run.progress import (  # noqa: F401  (the driver's public API)
    PROGRESS_EVERY_S, Progress, RunStatus, run_status,
)
from tamaththul3d.workflow.run.rundir import RunDir, RunDirExistsError
from tamaththul3d.workflow.run.scheduler import (  # noqa: F401  (the driver's public API)
    Outcome, WorkerSetupError, init_ray, run_shards, actor_resources, release_workers,
)

log = logging.getLogger(__name__)


class RunConfigChangedError(ValueError):
    """`resume` was given a config whose annotation settings differ from the run's."""


@dataclass
class RunSummary:
    """The outcome of one annotate/resume call (`ok` is False when any video or shard failed)."""
    run_dir: str
    shards_total: int
    shards_run: int
    videos_total: int
    videos_done: int
    videos_failed: int
    frames: int
    seconds: float
    workers: int = 0
    shards_retried: int = 0      # shard submissions repeated after a lost worker or a transient error
    workers_lost: int = 0        # actors that died (process crash, node lost)
    failures: dict[str, str] = field(default_factory=dict)
    system_failures: dict[str, str] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.videos_failed == 0 and not self.system_failures and self.videos_done == self.videos_total

    def as_dict(self) -> dict[str, Any]:
        return {**self.__dict__, "ok": self.ok}

    def render(self, max_listed: int = 50) -> str:
        lines = [f"run {self.run_dir}: {self.videos_done}/{self.videos_total} videos done, "
                 f"{self.videos_failed} failed, {self.frames} frames; {self.shards_run}/{self.shards_total} shards "
                 f"run by {self.workers} worker(s) in {self.seconds:.1f} s"
                 + (f"; {self.workers_lost} worker(s) lost, {self.shards_retried} shard(s) retried"
                    if self.workers_lost or self.shards_retried else "")]
        for vid, err in sorted(self.failures.items())[:max_listed]:
            lines.append(f"  failed {vid}: {err}")
        if len(self.failures) > max_listed:
            lines.append(f"  ... and {len(self.failures) - max_listed} more (`tamaththul3d status {self.run_dir}`)")
        for shard, err in sorted(self.system_failures.items()):
            lines.append(f"  shard {shard} lost to system errors: {err} (`tamaththul3d resume` retries it)")
        if self.failures:
            lines.append("  videos that failed on their own are retried only by `tamaththul3d resume "
                         f"{self.run_dir} --retry-failed` (after fixing the inputs)")
        return "\n".join(lines)


def _identities(config: Config) -> dict[str, Any]:
    """Body model and estimator identities for run.json, without loading any model."""
    image_ops = ops_pkg.build_operators(config, pipeline().image_names)
    estimators = {n: {"backend": getattr(op, "backend_name", None),
                      "model_path": getattr(getattr(config, op.config_section), "model_path", None),
                      "plugin": getattr(getattr(config, op.config_section), "plugin", None)}
                  for n, op in image_ops.items()}
    return {"estimators": estimators, "body_model": body_model_identity(config)}


def body_model_identity(config: Config) -> dict[str, Any]:
    """Which body model the workers will use: the file and its sha256, or the generated stand-in (not loaded)."""
    from tamaththul3d.kinematics.body_model import BodyModelNotFoundError, file_sha256, resolve_model_path
    from tamaththul3d.kinematics.standin import STANDIN_VERSION
    out: dict[str, Any] = {"path": config.body_model.path, "allow_standin": config.body_model.allow_standin}
    try:
        found = resolve_model_path(config.body_model.path)
        out.update(resolved=str(found), identity=f"{found.name} sha256:{file_sha256(found)[:16]}")
    except BodyModelNotFoundError:
        if not config.body_model.allow_standin:
            raise
        out["identity"] = f"{STANDIN_VERSION} seed 0 (generated stand-in, not the licensed SMPL-X model)"
    return out


def effective_shard_size(num_videos: int, config: Config, *, explicit: bool, local: bool) -> int:
    """config.run.shard_size, or smaller for a small run so that every worker slot gets a shard."""
    size = config.run.shard_size
    if explicit or not config.run.spread_small_runs:
        return size
    slots = config.run.workers or (max(1, int((os.cpu_count() or 1) / max(config.run.num_cpus_per_worker, 1e-3)))
                                   if local else 0)
    if slots <= 1 or num_videos >= size * slots:
        return size
    return max(1, -(-num_videos // slots))  # ceil


def plan_run(inputs: Sequence[str], out: str, *, config: Config, new_run: bool = False,
             explicit_shard_size: bool = True, local: bool = False) -> RunDir:
    """Expand `inputs` into the frozen manifest and write `manifest.parquet` and `run.json` under `out`."""
    t0 = time.perf_counter()
    videos = expand_inputs(list(inputs))
    shard_size = effective_shard_size(videos.num_rows, config, explicit=explicit_shard_size, local=local)
    manifest = plan_manifest(videos, shard_size)
    run_info = {"config": config.to_dict(), "config_hash": config.hash(), "code_version": code_version(),
                **_identities(config), "inputs": [str(i) for i in inputs], "shard_size": shard_size,
                "plan_seconds": time.perf_counter() - t0}  # inputs -> manifest, identities (before writing)
    if new_run and RunDir.is_run(out):
        _remove_run(out)
    try:
        rundir = RunDir.create(out, manifest, run_info)
    except RunDirExistsError as error:
        raise RunDirExistsError(f"{error} To continue it: `tamaththul3d resume {out}`; to start over with these "
                                f"inputs and config: `tamaththul3d annotate ... --out {out} --new-run`.") from None
    log.info("planned %d videos in %d shards in %.2f s", manifest.num_rows, len(rundir.shards()),
             time.perf_counter() - t0)
    return rundir


def annotate(inputs: Sequence[str], out: str, *, config: Config, address: str | None = None,
             shard_size: int | None = None, workers: int | None = None, new_run: bool = False,
             progress_stream=sys.stderr, progress_every_s: float = PROGRESS_EVERY_S) -> RunSummary:
    """Plan `inputs` into the run directory `out` (local path or URI) and annotate every shard.
    progress_every_s: the live line is printed (and written for `status`) at most this often."""
    t0 = time.perf_counter()
    if shard_size:
        config = config.replace(run={"shard_size": shard_size})
    rundir = plan_run(inputs, out, config=config, new_run=new_run, explicit_shard_size=bool(shard_size),
                      local=not (address or os.environ.get("RAY_ADDRESS")))
    return _execute(rundir, config, address=address, workers=workers, retry_failed=False,
                    progress_stream=progress_stream, t0=t0, verify_checksum=False, progress_every_s=progress_every_s)


def resume(run_dir: str, *, retry_failed: bool = False, address: str | None = None, workers: int | None = None,
           config: Config | None = None, progress_stream=sys.stderr,
           progress_every_s: float = PROGRESS_EVERY_S) -> RunSummary:
    """Run only what is not complete (or fails its checksum), with the run's own config.

    `config`: optional; its annotation settings must hash like the run's (else RunConfigChangedError: a changed
    config needs a new run), and its [run] section (workers, GPUs per worker, retries) is used for scheduling.
    """
    t0 = time.perf_counter()
    rundir = RunDir.open(run_dir)
    info = rundir.run_info()
    stored = from_dict(info["config"])
    if stored.hash() != info["config_hash"]:
        raise RunConfigChangedError(f"run.json's config hashes to {stored.hash()}, not the recorded "
                                    f"{info['config_hash']}: this code version reads the config differently. "
                                    "Resume with the code version that planned the run, or start a new run.")
    if config is not None:
        if config.hash() != info["config_hash"]:
            raise RunConfigChangedError(
                f"the given config's annotation settings differ from the run's (hash {config.hash()} != "
                f"{info['config_hash']}); a resumed run keeps its config. Resume without --config, or start a new "
                f"run: `tamaththul3d annotate INPUT... --out NEW_DIR --config FILE` (or --out {run_dir} --new-run "
                "to replace this one).")
        stored = stored.replace(run=config.to_dict()["run"])
    return _execute(rundir, stored, address=address, workers=workers, retry_failed=retry_failed,
                    progress_stream=progress_stream, t0=t0, verify_checksum=True, progress_every_s=progress_every_s)


def _execute(rundir: RunDir, config: Config, *, address, workers, retry_failed, progress_stream, t0,
             verify_checksum: bool, progress_every_s: float = PROGRESS_EVERY_S) -> RunSummary:
    import ray
    with rundir.lock(stale_after_s=config.run.heartbeat_timeout_s, note="tamaththul3d annotate/resume") as lock:
        shards = rundir.shards_to_run(pipeline().tables, retry_failed=retry_failed, verify_checksum=verify_checksum)
        keep = _videos_to_keep(rundir, shards)
        manifest = rundir.manifest()
        ledger = rundir.ledger()
        todo = set(shards)
        before = ledger.filter(pc.invert(pc.is_in(ledger.column("shard"), pa.array(sorted(todo), pa.string()))))
        counts = state_counts(before)
        # Videos of a re-run shard that are kept (read back, not recomputed) come back in that shard's report:
        # counting them here too read "2/1 videos" with a negative ETA.
        progress = Progress(manifest.num_rows, videos_before=counts["done"] + counts["failed"],
                            failed_before=counts["failed"], frames_before=pc.sum(before.column("frames")).as_py() or 0,
                            stream=progress_stream, every_s=progress_every_s, rundir=rundir)
        outcome = Outcome()
        started = init_ray(address) if shards else False
        try:
            if shards:
                progress.show(force=True)
                outcome = run_shards(rundir, config, shards, keep, workers, progress, lock, reuse_workers=not started)
        finally:
            if started:
                ray.shutdown()
        progress.show(force=True)
    status = run_status(rundir)
    summary = RunSummary(run_dir=rundir.uri, shards_total=status.shards_total, shards_run=len(shards),
                         videos_total=status.videos_total, videos_done=status.videos_done,
                         videos_failed=status.videos_failed, frames=status.frames,
                         seconds=time.perf_counter() - t0, workers=outcome.workers, shards_retried=outcome.retried,
                         workers_lost=outcome.lost, failures=status.failures,
                         system_failures=outcome.system_failures)
    print(summary.render(), file=progress_stream)
    return summary


def _videos_to_keep(rundir: RunDir, shards: list[str]) -> dict[str, list[str]]:
    """For shards to run whose stages are all complete (so they are run again only because some videos failed:
    --retry-failed or system failures): the videos already done, whose image tables are reused."""
    keep: dict[str, list[str]] = {}
    for s in shards:
        # shards_to_run just verified the markers (with checksums on resume): a size check suffices here.
        if not all(rundir.stage_complete(t, s) for t in pipeline().tables):
            continue
        ledger = rundir.read_ledger(s)
        if ledger is None:
            continue
        done = [r["video_id"] for r in ledger.select(["video_id", "state"]).to_pylist() if r["state"] == "done"]
        if done:
            keep[s] = done
    return keep


def _remove_run(uri: str) -> None:
    """Delete a run directory's contents for `annotate --new-run`, refusing while a live driver holds its lock."""
    from tamaththul3d import storage

    from tamaththul3d.workflow.run.lock import DEFAULT_STALE_AFTER_S, LOCK_NAME, LockHeldError, read_lock

    fs, base = storage.open_location(uri)
    current = read_lock(fs, storage.join(base, LOCK_NAME))
    if current is not None and current.stale_reason(DEFAULT_STALE_AFTER_S) is None:
        raise LockHeldError(f"cannot replace run {uri}: a live process runs it ({current.describe()}); stop it first")
    fs.delete_dir_contents(base, missing_dir_ok=True)
