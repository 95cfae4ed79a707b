"""The Ray driver on a local Ray: annotate, resume (only what is incomplete or fails its checksum), retry-failed,
system failures, the lock, a changed config, status and the progress line."""
from __future__ import annotations

import io
import re
from pathlib import Path

import pytest

from run_fixtures import (
    assert_every_frame_once, frames_of, ledger_by_video, local_ray as local_ray_session, synthetic_config,
    synthetic_uris)
from tamaththul3d.workflow.run import driver
from tamaththul3d.workflow.run import scheduler
from tamaththul3d.workflow.run.lock import LockHeldError
from tamaththul3d.workflow.run.rundir import RunDir, RunDirExistsError

pytestmark = [pytest.mark.ray, pytest.mark.slow]


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray (2 CPUs) for the module; the driver sees it initialised and leaves it running."""
    with local_ray_session("t3d-drv-"):
        yield


@pytest.fixture(scope="module")
def config(standin_model_dir):
    return synthetic_config(standin_model_dir, run={"workers": 2})


def annotate(uris, out, config, **kw):
    return driver.annotate(list(uris), str(out), config=config, progress_stream=io.StringIO(), **kw)


def resume(out, **kw):
    return driver.resume(str(out), progress_stream=io.StringIO(), **kw)


def test_annotate_then_resume_runs_nothing_more(tmp_path, local_ray, config):
    uris = synthetic_uris(7)
    summary = annotate(uris.values(), tmp_path / "run", config, shard_size=3)
    assert summary.ok and (summary.videos_done, summary.shards_run, summary.workers) == (7, 3, 2)
    rundir = RunDir.open(str(tmp_path / "run"))
    assert_every_frame_once(rundir, {v: frames_of(u) for v, u in uris.items()})
    info = rundir.run_info()
    assert info["config_hash"] == config.hash() and info["estimators"]["body"]["backend"] == "synthetic"
    again = resume(tmp_path / "run")
    assert again.ok and again.shards_run == 0 and again.videos_done == 7
    with pytest.raises(RunDirExistsError, match="tamaththul3d resume"):
        annotate(uris.values(), tmp_path / "run", config, shard_size=3)


def test_resume_reruns_only_a_shard_whose_stage_fails_its_checksum(tmp_path, local_ray, config):
    annotate(synthetic_uris(6).values(), tmp_path / "run", config, shard_size=2)
    rundir = RunDir.open(str(tmp_path / "run"))
    path = Path(rundir.stage_path("refined", "shard-00001"))
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size: only the sha256 tells
    path.write_bytes(bytes(data))
    markers = {s: rundir.read_marker("smoothed", s)["written_at"] for s in rundir.shards()}
    stream = io.StringIO()
    summary = driver.resume(str(tmp_path / "run"), progress_stream=stream)
    assert summary.ok and summary.shards_run == 1
    # Progress stays within its totals although the shard's kept videos come back in its report.
    lines = [ln for ln in stream.getvalue().splitlines() if ln.startswith("[tamaththul3d]")]
    counts = [tuple(map(int, re.search(r"\] (\d+)/(\d+) videos", ln).groups())) for ln in lines]
    assert lines and all(done <= total for done, total in counts) and counts[-1] == (6, 6), lines
    assert not any("ETA -" in ln for ln in lines), lines
    after = {s: rundir.read_marker("smoothed", s)["written_at"] for s in rundir.shards()}
    assert [s for s in markers if markers[s] != after[s]] == ["shard-00001"]


def test_video_failures_not_retried_unless_asked(tmp_path, local_ray, config):
    uris = {**synthetic_uris(4), "x-fail-video": "synthetic://x-fail-video?frames=9"}
    summary = annotate(uris.values(), tmp_path / "run", config, shard_size=3)
    assert not summary.ok and summary.videos_failed == 1
    assert summary.failures["x-fail-video"].startswith("[injected_failure]")
    assert "failed x-fail-video" in summary.render()
    assert resume(tmp_path / "run").shards_run == 0
    retried = resume(tmp_path / "run", retry_failed=True)
    assert retried.shards_run == 1 and retried.videos_failed == 1
    ledger = ledger_by_video(RunDir.open(str(tmp_path / "run")))
    assert ledger["x-fail-video"]["attempts"] == 2
    # The other videos of that shard were kept, not recomputed.
    shard = ledger["x-fail-video"]["shard"]
    assert all(r["attempts"] == 1 for v, r in ledger.items() if r["shard"] == shard and v != "x-fail-video")
    status = driver.run_status(str(tmp_path / "run"))
    assert status.failed_by_reason == {"injected_failure": 1} and "failed x-fail-video" in status.render()


def test_storage_error_retried_then_recorded_as_system_and_resumed(tmp_path, local_ray, config):
    rundir = driver.plan_run(list(synthetic_uris(4).values()), str(tmp_path / "run"),
                             config=config.replace(run={"shard_size": 2}))
    blocker = Path(rundir.stage_path("keypoints", "shard-00001"))
    blocker.mkdir(parents=True)  # a directory where the stage file must go: every write of that shard fails
    (blocker / "x").write_text("x")
    summary = resume(tmp_path / "run")
    assert not summary.ok and list(summary.system_failures) == ["shard-00001"]
    assert summary.shards_retried == config.run.max_system_retries
    kinds = {v: r["error_kind"] for v, r in ledger_by_video(rundir).items() if r["state"] == "failed"}
    assert set(kinds.values()) == {"system"} and len(kinds) == 2
    (blocker / "x").unlink()
    blocker.rmdir()
    again = resume(tmp_path / "run")  # system failures always rerun
    assert again.ok and again.shards_run == 1 and again.videos_done == 4


def test_live_lock_refuses_and_changed_config_refused(tmp_path, local_ray, config):
    annotate(synthetic_uris(2).values(), tmp_path / "run", config)
    rundir = RunDir.open(str(tmp_path / "run"))
    with rundir.lock(stale_after_s=60):
        with pytest.raises(LockHeldError, match="locked by another process"):
            resume(tmp_path / "run")
    changed = config.replace(refine={"iterations": 7})
    with pytest.raises(driver.RunConfigChangedError, match="start a new run"):
        resume(tmp_path / "run", config=changed)
    # Scheduling settings are not part of the hash: a resume may use other [run] settings.
    assert resume(tmp_path / "run", config=config.replace(run={"workers": 1})).ok
    replaced = annotate(synthetic_uris(3).values(), tmp_path / "run", changed, new_run=True)
    assert replaced.ok and replaced.videos_total == 3
    assert RunDir.open(str(tmp_path / "run")).run_info()["config_hash"] == changed.hash()


def test_progress_line_counts_and_eta():
    out = io.StringIO()
    progress = driver.Progress(10, videos_before=4, frames_before=40, failed_before=1, every_s=0.0, stream=out)
    progress.update({"videos_done": 2, "videos_failed": 1, "frames": 30})
    line = out.getvalue().strip()
    assert line.startswith("[tamaththul3d] 7/10 videos (2 failed), 70 frames;") and "ETA 0h00m" in line


@pytest.mark.parametrize("resources, run, requested, expected", [
    # two actors per GPU; then the same, bound by the CPUs
    ({"CPU": 16.0, "GPU": 2.0}, {"num_gpus_per_worker": 0.5, "num_cpus_per_worker": 3.0, "workers": 0}, None, 4),
    ({"CPU": 8.0, "GPU": 2.0}, {"num_gpus_per_worker": 0.5, "num_cpus_per_worker": 3.0, "workers": 0}, None, 2),
    ({"CPU": 2.0}, {"num_gpus_per_worker": 0.0, "num_cpus_per_worker": 1.0}, 5, 2),  # capped to the slots
    ({"CPU": 4.0}, {"num_gpus_per_worker": 0.0, "num_cpus_per_worker": 1.0, "workers": 3}, None, 3),
])
def test_worker_count_from_cluster_slots(monkeypatch, config, resources, run, requested, expected):
    import ray
    monkeypatch.setattr(ray, "cluster_resources", lambda: resources)
    assert scheduler._worker_count(config.replace(run=run), requested) == expected


def test_no_slot_for_one_worker_is_a_clear_error(monkeypatch, config):
    import ray
    monkeypatch.setattr(ray, "cluster_resources", lambda: {"CPU": 8.0})
    with pytest.raises(driver.WorkerSetupError, match="cannot host one worker actor"):
        scheduler._worker_count(config.replace(run={"num_gpus_per_worker": 1.0}), None)


def test_small_local_runs_spread_over_the_worker_slots():
    from tamaththul3d.workflow.config import load_config
    cfg = load_config(overrides={"run": {"shard_size": 64, "workers": 4}})
    # 10 videos, 4 slots: shards of 3 so that every slot has work; an explicit size is kept as given.
    assert driver.effective_shard_size(10, cfg, explicit=False, local=True) == 3
    assert driver.effective_shard_size(10, cfg, explicit=True, local=True) == 64
    # A large run keeps the configured size, and so does a run that turns spreading off.
    assert driver.effective_shard_size(1000, cfg, explicit=False, local=True) == 64
    off = cfg.replace(run={"spread_small_runs": False})
    assert driver.effective_shard_size(10, off, explicit=False, local=True) == 64
    # On a cluster of unknown size (no run.workers) the size is kept.
    auto = cfg.replace(run={"workers": 0})
    assert driver.effective_shard_size(10, auto, explicit=False, local=False) == 64


def test_run_json_names_the_body_model_file_and_its_hash(standin_model_dir, tmp_path):
    from tamaththul3d.workflow.config import load_config
    cfg = load_config(overrides={"body_model": {"path": str(standin_model_dir), "allow_standin": False}})
    ident = driver.body_model_identity(cfg)
    assert ident["identity"].startswith("SMPLX_NEUTRAL.npz sha256:") and ident["resolved"].endswith(".npz")
    with pytest.raises(FileNotFoundError, match="smpl-x.is.tue.mpg.de"):
        driver.body_model_identity(cfg.replace(body_model={"path": str(tmp_path / "nothing")}))

