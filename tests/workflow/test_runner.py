"""The shard runner (the one code path of local and Ray runs), in-process with the synthetic estimators."""
from __future__ import annotations

import json

import pytest

from run_fixtures import assert_every_frame_once, frames_of, ledger_by_video, synthetic_config, synthetic_uris
from tamaththul3d.operators import pipeline
from tamaththul3d.workflow.run.plan import expand_inputs, manifest_rows, plan_manifest
from tamaththul3d.workflow.run.rundir import RunDir
from tamaththul3d.workflow.run.runner import ShardSystemError, ShardWorker


@pytest.fixture(scope="module")
def config(standin_model_dir):
    return synthetic_config(standin_model_dir)


@pytest.fixture(scope="module")
def worker(config):
    w = ShardWorker(config)
    w.setup()
    return w


def make_run(tmp_path, config, uris, shard_size=4) -> RunDir:
    manifest = plan_manifest(expand_inputs(list(uris)), shard_size)
    info = {"config": config.to_dict(), "config_hash": config.hash(), "code_version": "test", "body_model": {},
            "estimators": {}}
    return RunDir.create(str(tmp_path / "run"), manifest, info)


def run_all(worker, rundir, **kw):
    return [worker.run_shard(rundir, s, manifest_rows(rundir.manifest(), s), **kw) for s in rundir.shards()]


def test_shard_writes_every_stage_with_markers_and_ledger(tmp_path, config, worker):
    uris = synthetic_uris(6)
    rundir = make_run(tmp_path, config, uris.values())
    reports = run_all(worker, rundir)
    assert [r.videos_done for r in reports] == [4, 2] and all(r.videos_failed == 0 for r in reports)
    for table in pipeline().tables:
        assert rundir.completed_shards(table, verify_checksum=True) == set(rundir.shards())
    assert_every_frame_once(rundir, {v: frames_of(u) for v, u in uris.items()},
                            tables=("keypoints", "detections", "body", "hands", "aligned", "refined", "smoothed"))
    ledger = ledger_by_video(rundir)
    for vid, uri in uris.items():
        row = ledger[vid]
        assert (row["state"], row["attempts"], row["frames"]) == ("done", 1, frames_of(uri))
        secs = json.loads(row["seconds_by_stage"])
        assert set(pipeline().names) | {"decode", "video_total"} <= set(secs) and all(v >= 0 for v in secs.values())
    # Geometry time is split between a shard's videos by frame share: it adds up to the shard's operator time.
    shard0 = [json.loads(ledger[v]["seconds_by_stage"])["refine"] for v in list(uris)[:4]]
    assert sum(shard0) == pytest.approx(reports[0].operator_seconds["refine"], rel=1e-6)
    # Every stage table says what produced it: config hash, code version, body model, each operator's backend.
    from tamaththul3d import schemas
    prov = schemas.provenance(rundir.read_stage("smoothed", rundir.shards()[0]))
    assert prov["config_hash"] == config.hash() and prov["code_version"]
    assert prov["body_model"] == worker.body_model_identity() and "sha256:" in prov["body_model"]
    assert prov["operators"]["body"]["backend"] == "synthetic" and set(prov["operators"]) == set(pipeline().names)


def test_models_load_once_per_worker(tmp_path, config, worker, monkeypatch):
    calls = []
    for name, op in worker.operators.items():
        monkeypatch.setattr(op, "setup", lambda name=name: calls.append(name))
    rundir = make_run(tmp_path, config, synthetic_uris(3).values(), shard_size=1)
    run_all(worker, rundir)
    assert calls == []  # already set up by the fixture: three shards, no reload


def test_bad_videos_recorded_with_reason_and_shard_completes(tmp_path, config, worker):
    uris = {**synthetic_uris(3), "x-fail-video": "synthetic://x-fail-video?frames=9"}
    missing = tmp_path / "nowhere.mp4"
    rundir = make_run(tmp_path, config, [*uris.values(), str(missing)], shard_size=8)
    (report,) = run_all(worker, rundir)
    assert (report.videos_done, report.videos_failed) == (3, 2)
    ledger = ledger_by_video(rundir)
    assert ledger["x-fail-video"]["error"].startswith("[injected_failure] ")
    assert ledger["nowhere"]["error"].startswith("[missing] ")
    assert {ledger[v]["error_kind"] for v in ("x-fail-video", "nowhere")} == {"video"}
    assert_every_frame_once(rundir, {v: frames_of(u) for v, u in synthetic_uris(3).items()})


def test_keep_existing_reuses_done_videos_and_counts_attempts(tmp_path, config, worker, monkeypatch):
    uris = synthetic_uris(3)
    rundir = make_run(tmp_path, config, uris.values(), shard_size=8)
    (shard,) = rundir.shards()
    rows = manifest_rows(rundir.manifest(), shard)
    worker.run_shard(rundir, shard, rows)
    before = rundir.read_stage("keypoints", shard)
    annotated = []
    original = worker.annotate_video
    monkeypatch.setattr(worker, "annotate_video",
                        lambda vid, path, **kw: annotated.append(vid) or original(vid, path, **kw))
    report = worker.run_shard(rundir, shard, rows, attempt=2, keep_existing=["v000", "v002"])
    assert annotated == ["v001"] and report.videos_done == 3
    assert rundir.read_stage("keypoints", shard).sort_by("video_id").equals(before.sort_by("video_id"))
    attempts = {v: r["attempts"] for v, r in ledger_by_video(rundir).items()}
    assert attempts == {"v000": 1, "v001": 2, "v002": 1}


def test_same_generic_error_everywhere_is_a_system_error(tmp_path, config, worker, monkeypatch):
    def broken(inputs, frames=None):
        raise ValueError("backend misconfigured")
    monkeypatch.setattr(worker.operators["keypoints"], "process", broken)
    rundir = make_run(tmp_path, config, synthetic_uris(3).values(), shard_size=8)
    with pytest.raises(ShardSystemError, match="all 3 videos of shard-00000 failed with ValueError"):
        run_all(worker, rundir)
    assert rundir.read_ledger("shard-00000") is None  # nothing recorded as a per-video failure


def test_storage_errors_propagate_without_ledger(tmp_path, config, worker, monkeypatch):
    rundir = make_run(tmp_path, config, synthetic_uris(2).values(), shard_size=8)

    def storage_down(*a, **k):
        raise OSError("storage unreachable")
    monkeypatch.setattr(rundir, "write_stage", storage_down)
    with pytest.raises(OSError, match="storage unreachable"):
        run_all(worker, rundir)
    assert rundir.read_ledger("shard-00000") is None and not rundir.completed_shards("smoothed")


def test_non_ascii_spaces_and_a_directory_row_through_run_export_verify(tmp_path, config, worker, standin_model_dir):
    """A manifest with an Arabic video id and a path with spaces and non-ASCII letters (a real decoded file), and a
    row whose path is a folder: the folder row is recorded as failed with its reason, the others are annotated and
    exported under their ids, and the bundle verifies."""
    import cv2
    import numpy as np

    from tamaththul3d.workflow.release.export import export_bundle
    from tamaththul3d.workflow.release.verify import verify_bundle

    folder = tmp_path / "فيديوهات مع مسافات"
    folder.mkdir()
    video = folder / "clip é ü 1.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (64, 48))
    rng = np.random.default_rng(0)
    for _ in range(8):
        writer.write(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    writer.release()
    (tmp_path / "a folder.mp4").mkdir()  # a directory that even looks like a video
    manifest = tmp_path / "manifest with spaces.csv"
    manifest.write_text("video_id,path\n"
                        f"جملة ١,{video}\n"
                        f"folder row,{tmp_path / 'a folder.mp4'}\n"
                        "synthetic-ok,synthetic://synthetic-ok?frames=6\n", encoding="utf-8")
    rundir = RunDir.create(str(tmp_path / "run"), plan_manifest(expand_inputs([str(manifest)]), 4),
                           {"config": config.to_dict(), "config_hash": config.hash(), "code_version": "test",
                            "body_model": {}, "estimators": {}})
    (report,) = run_all(worker, rundir)
    assert report.videos_done == 2 and set(report.failures) == {"folder row"}
    assert "directory" in report.failures["folder row"] and report.failures["folder row"].startswith("[missing]")
    ledger = ledger_by_video(rundir)
    assert ledger["جملة ١"]["state"] == "done" and ledger["جملة ١"]["frames"] == 8
    summary = export_bundle(rundir.uri, tmp_path / "bundle ü", config=config)
    assert summary.videos == 2 and summary.failed == ["folder row"]
    assert verify_bundle(tmp_path / "bundle ü") == []
    import pyarrow.parquet as pq
    index = pq.read_table(tmp_path / "bundle ü" / "manifest.parquet")
    assert sorted(index.column("video_id").to_pylist()) == sorted(["جملة ١", "synthetic-ok"])
