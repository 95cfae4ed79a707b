"""Release bundle export: layout, rows against the run, sharding, MCAP content, card, quality, npz, round trip."""
from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
import torch
import yaml

from tamaththul3d import schemas
from bundle_fixtures import make_run_dir
from tamaththul3d.workflow.release import export as export_mod
from tamaththul3d.workflow.release import mcap_writer
from tamaththul3d.workflow.config import Config
from tamaththul3d.workflow.release.export import ExportError, export_bundle, forward_joints, smplx_parameters
from tamaththul3d.workflow.release.quality import frame_timing, third_difference_jitter_mm

FAILED = 3


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_run_dir(tmp_path_factory.mktemp("run"), videos=5, shard_size=2, frames=[12, 9, 15, 10, 11],
                        failed=(FAILED,))


@pytest.fixture(scope="module")
def bundle(run_dir, tmp_path_factory, body_model):
    out = tmp_path_factory.mktemp("bundle") / "b"
    summary = export_bundle(run_dir.base, out, split_by="split", formats=("parquet", "mcap", "npz"),
                            body_model=body_model)
    return out, summary


def _all_rows(out) -> pa.Table:
    return pa.concat_tables([pq.read_table(p) for p in sorted((out / "data").glob("*.parquet"))])


def _expected_rows(run_dir) -> dict[str, pa.Table]:
    """video -> its rows in the run's smooth stage, for the videos the ledger marks done."""
    ledger = run_dir.ledger()
    done = set(ledger.filter(pc.equal(ledger.column("state"), "done")).column("video_id").to_pylist())
    out = {}
    for shard in run_dir.shards():
        stage = run_dir.read_stage("smoothed", shard)
        for v in set(stage.column("video_id").to_pylist()) & done:
            out[v] = stage.filter(pc.equal(stage.column("video_id"), v))
    return out


def _nan_as_none(values):
    if isinstance(values, list):
        return [_nan_as_none(v) for v in values]
    return None if isinstance(values, float) and values != values else values


def test_bundle_holds_exactly_the_done_videos_rows(bundle, run_dir):
    out, summary = bundle
    rows = schemas.validate(_all_rows(out), "release")
    expected = _expected_rows(run_dir)
    assert set(rows.column("video_id").to_pylist()) == set(expected) and f"vid{FAILED:03d}" not in expected
    assert rows.num_rows == summary.rows == sum(t.num_rows for t in expected.values())
    manifest = {r["video_id"]: r for r in run_dir.manifest().to_pylist()}
    for video_id, stage_rows in expected.items():
        got = rows.filter(pc.equal(rows.column("video_id"), video_id))
        for name in stage_rows.schema.names:  # every smoothed value unchanged, in frame order (NaN == NaN here)
            assert got.column(name).equals(stage_rows.column(name)) or \
                _nan_as_none(got.column(name).to_pylist()) == _nan_as_none(stage_rows.column(name).to_pylist()), name
        for name in ("signer", "sentence", "split"):
            assert set(got.column(name).to_pylist()) == {manifest[video_id][name]}
    provenance = json.loads((out / "provenance.json").read_text())
    assert [f["video_id"] for f in provenance["failed_videos"]] == [f"vid{FAILED:03d}"]
    assert provenance["run"]["config_hash"] == "test0000hash"
    file_prov = schemas.provenance(pq.read_schema(next((out / "data").glob("*.parquet"))))
    assert file_prov["config_hash"] == "test0000hash"
    assert summary.failed == [f"vid{FAILED:03d}"]


def test_layout_splits_and_checksums(bundle):
    out, summary = bundle
    names = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert {"README.md", "SHA256SUMS", "manifest.parquet", "provenance.json",
            "quality/video_quality.parquet"} <= set(names)
    # splits from the manifest's split column; null split -> "unassigned"
    assert sorted(p.name for p in (out / "data").iterdir()) == [
        "test-00000-of-00001.parquet", "train-00000-of-00001.parquet", "unassigned-00000-of-00001.parquet"]
    assert sorted(p.name for p in (out / "mcap").iterdir()) == [
        "test-00000-of-00001.mcap", "train-00000-of-00001.mcap", "unassigned-00000-of-00001.mcap"]
    assert not [n for n in names if n.rsplit("/", 1)[-1].startswith(".")]  # no leftover partial files
    listed = [line.split("  ", 1)[1] for line in (out / "SHA256SUMS").read_text().splitlines()]
    assert sorted(listed) == sorted(n for n in names if n != "SHA256SUMS")
    assert set(summary.files) == set(names)
    index = pq.read_table(out / "manifest.parquet")
    for row in index.to_pylist():
        table = pq.read_table(out / row["data_file"])
        assert row["video_id"] in table.column("video_id").to_pylist()
        assert row["split"] == (row["data_file"].split("/")[1].split("-")[0])


def test_shards_keep_videos_whole_and_in_order(run_dir, tmp_path, body_model):
    config = Config().replace(export={"rows_per_shard": 20, "videos_per_mcap": 1})
    out = tmp_path / "b"
    summary = export_bundle(run_dir.base, out, config=config, formats=("parquet", "mcap"), body_model=body_model)
    files = sorted((out / "data").glob("*.parquet"))
    assert [p.name for p in files] == [f"train-{i:05d}-of-{len(files):05d}.parquet" for i in range(len(files))]
    counts, expected_files, current = [12, 9, 15, 11], 0, 0  # done videos in export order (vid003 failed)
    for c in counts:  # a new file whenever the next video would overflow the open one
        if current == 0 or current + c > 20:
            expected_files, current = expected_files + 1, 0
        current += c
    assert len(files) == expected_files == 4
    seen = {}
    for p in files:
        t = pq.read_table(p)
        assert t.num_rows <= 20
        schemas.check_frame_keys(t)
        for v in pc.unique(t.column("video_id")).to_pylist():
            assert v not in seen, f"{v} spans {seen.get(v)} and {p.name}"
            seen[v] = p.name
    assert len(seen) == summary.videos == 4
    assert len(list((out / "mcap").glob("*.mcap"))) == 4  # one video per MCAP file


@pytest.mark.slow
def test_export_memory_does_not_grow_with_the_corpus(tmp_path, body_model, monkeypatch):
    """Arrow memory held when each shard is read stays at about one shard, however many shards came before."""
    import gc

    from tamaththul3d.workflow.run.rundir import RunDir

    rd = make_run_dir(tmp_path / "run", videos=16, shard_size=2, frames=40, failed=())
    held, sizes = [], []
    original = RunDir.read_stage

    def read_stage(self, operator, shard, **kw):
        if operator != "smoothed":  # the image-agreement evidence stages (absent in this run) are read per shard too
            return original(self, operator, shard, **kw)
        gc.collect()
        held.append(pa.total_allocated_bytes())
        table = original(self, operator, shard, **kw)
        sizes.append(table.nbytes)
        return table

    monkeypatch.setattr(RunDir, "read_stage", read_stage)
    monkeypatch.setattr(export_mod, "ROW_GROUP_ROWS", 100)  # so that row groups are flushed within this corpus
    summary = export_bundle(rd.base, tmp_path / "b", formats=("parquet", "mcap"), body_model=body_model)
    assert summary.videos == 16 and len(held) == 8
    # held memory at shard k: the writers' buffers + at most the previous shard; never the sum of all before it
    assert max(held[2:]) <= held[1] + 1.5 * max(sizes), (held, sizes)
    assert max(held) < sum(sizes) / 2


def test_round_trip_smplx_forward_matches_project_fk(bundle, standin_model_dir, body_model):
    """smplx forward with the release parameters unchanged == BodyModel.joints_forward (stand-in model)."""
    import smplx

    out, _ = bundle
    table = pq.read_table(next((out / "data").glob("train-*.parquet")))
    params = smplx_parameters(table)
    n = table.num_rows
    layer = smplx.create(str(standin_model_dir), model_type="smplx", gender="neutral", use_pca=False,
                         flat_hand_mean=False, num_betas=10, num_expression_coeffs=10, batch_size=n)
    with torch.no_grad():
        output = layer(**{k: torch.tensor(v) for k, v in params.items() if k != "camera_weak_perspective"})
    smplx_joints = output.joints[:, :55].numpy().astype(np.float64)
    p = {k: torch.as_tensor(v, dtype=torch.float64) for k, v in params.items()}
    rest = body_model.rest_joints(p["betas"], p["expression"])
    _glob, fk_joints = body_model.joints_forward(
        body_model.full_pose_rotmats(p["global_orient"], p["body_pose"], p["jaw_pose"], p["left_hand_pose"],
                                     p["right_hand_pose"]), rest, p["transl"])
    np.testing.assert_allclose(smplx_joints, fk_joints.numpy(), atol=2e-5)
    # the helper the MCAP scene, quality table and preview use is the same kinematics
    joints, _ = forward_joints(body_model, params)
    np.testing.assert_allclose(joints, smplx_joints, atol=2e-5)


def test_mcap_messages_match_rows_and_kinematics(bundle, body_model):
    from mcap.reader import make_reader

    out, _ = bundle
    path = out / "mcap" / "test-00000-of-00001.mcap"
    rows = pq.read_table(out / "data" / "test-00000-of-00001.parquet")
    with open(path, "rb") as f:
        records, provenance = mcap_writer.read_video_index(f)
        f.seek(0)
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary.statistics.chunk_count >= 1
        assert all(c.compression == "zstd" for c in summary.chunk_indexes)
        messages = list(reader.iter_messages(log_time_order=True))
    assert provenance["config_hash"] == "test0000hash"
    assert [r["video_id"] for r in records] == pc.unique(rows.column("video_id")).to_pylist()
    prev_end = -1
    for record in records:  # videos follow one another without overlap
        start, end = int(record["log_time_start_ns"]), int(record["log_time_end_ns"])
        assert start > prev_end
        prev_end = end
        assert record["signer"] and record["sentence"]
    by_topic = {}
    for schema, channel, message in messages:
        by_topic.setdefault(channel.topic, []).append((schema.name, message))
    assert {t: len(v) for t, v in by_topic.items()} == {t: rows.num_rows for t in mcap_writer.TOPICS}
    assert by_topic[mcap_writer.SCENE_TOPIC][0][0] == "foxglove.SceneUpdate"
    assert by_topic[mcap_writer.TF_TOPIC][0][0] == "foxglove.FrameTransforms"
    assert by_topic[mcap_writer.PARAMS_TOPIC][0][0] == mcap_writer.PARAMS_SCHEMA_NAME

    # log time - offset == the row's source timestamp; parameters equal the rows
    offsets = {r["video_id"]: float(r["log_time_offset_s"]) for r in records}
    params = [mcap_writer.SmplxParameters.FromString(m.data) for _, m in by_topic[mcap_writer.PARAMS_TOPIC]]
    log_s = np.array([m.log_time for _, m in by_topic[mcap_writer.PARAMS_TOPIC]]) / 1e9
    ts = rows.column("timestamp_s").to_numpy()
    np.testing.assert_allclose(log_s - [offsets[p.video_id] for p in params], ts, atol=1e-6)
    np.testing.assert_array_equal([p.frame_index for p in params], rows.column("frame_index").to_numpy())
    np.testing.assert_array_equal(np.stack([p.body_pose for p in params]).astype(np.float32),
                                  schemas.column_to_numpy(rows, "body_pose").reshape(-1, 63))
    for name in mcap_writer.SOURCE_FIELDS:   # the hand sources, `interpolated` included
        assert [getattr(p, name) for p in params] == rows.column(name).to_pylist()
    assert "interpolated" in rows.column("left_hand_source").to_pylist()
    # the face channel carries the rows' face source and features (NaN stays NaN)
    assert by_topic[mcap_writer.FACE_TOPIC][0][0] == mcap_writer.FACE_SCHEMA_NAME
    face = [mcap_writer.FaceFeatures.FromString(m.data) for _, m in by_topic[mcap_writer.FACE_TOPIC]]
    assert [f.face_source for f in face] == rows.column("face_source").to_pylist()
    assert [f.face_valid for f in face] == rows.column("face_valid").to_pylist()
    np.testing.assert_array_equal(np.array([f.nmm_brow_raise_left for f in face], np.float32),
                                  rows.column("nmm_brow_raise_left").to_numpy())
    np.testing.assert_array_equal(np.stack([f.nmm_gaze_left for f in face]).astype(np.float32),
                                  schemas.column_to_numpy(rows, "nmm_gaze_left"))

    # spheres at the FK joints; the transform tree composes back to the same joints
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from scipy.spatial.transform import Rotation

    joints, _ = forward_joints(body_model, smplx_parameters(rows))
    i = rows.num_rows - 1
    scene = SceneUpdate.FromString(by_topic[mcap_writer.SCENE_TOPIC][i][1].data)
    spheres = np.array([[s.pose.position.x, s.pose.position.y, s.pose.position.z] for s in scene.entities[0].spheres])
    np.testing.assert_allclose(spheres, joints[i], atol=1e-9)
    assert len(scene.entities[0].lines[0].points) == 2 * 54
    tf = FrameTransforms.FromString(by_topic[mcap_writer.TF_TOPIC][i][1].data)
    poses = {"camera": (np.eye(3), np.zeros(3))}
    for t in tf.transforms[1:]:  # parents come first (SMPL-X order)
        r_parent, x_parent = poses[t.parent_frame_id]
        r = Rotation.from_quat([t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w]).as_matrix()
        poses[t.child_frame_id] = (r_parent @ r, x_parent + r_parent @ [t.translation.x, t.translation.y,
                                                                        t.translation.z])
    from tamaththul3d.kinematics.skeleton import SMPLX_JOINT_NAMES
    composed = np.array([poses[n][1] for n in SMPLX_JOINT_NAMES])
    np.testing.assert_allclose(composed, joints[i], atol=1e-6)


def test_dataset_card_header_and_fields(bundle):
    out, _ = bundle
    text = (out / "README.md").read_text()
    assert text.startswith("---\n")
    header = yaml.safe_load(text.split("---\n")[1])
    files = header["configs"][0]["data_files"]
    splits = {f["split"]: f["path"] for f in files}
    assert set(splits) == {"train", "test", "unassigned"}
    for split, pattern in splits.items():
        assert sorted(p.relative_to(out).as_posix() for p in out.glob(pattern)) == sorted(
            p.relative_to(out).as_posix() for p in (out / "data").glob(f"{split}-*.parquet"))
    for field in schemas.get("release"):
        assert f"| {field.name} |" in text, field.name
    assert "flat_hand_mean=False" in text and "use_pca=False" in text
    assert "rad" in text and "OpenCV" in text


def test_quality_table_figures(bundle, run_dir, body_model):
    out, _ = bundle
    quality = schemas.validate(pq.read_table(out / "quality" / "video_quality.parquet"), "video_quality")
    expected = _expected_rows(run_dir)
    assert sorted(quality.column("video_id").to_pylist()) == sorted(expected)
    for row in quality.to_pylist():
        rows = expected[row["video_id"]]
        left = np.array(rows.column("left_hand_source").to_pylist())
        assert row["frames"] == rows.num_rows
        assert row["left_fallback_frames"] == int((left == "body_fallback").sum())
        assert row["left_interpolated_frames"] == int((left == "interpolated").sum())
        assert row["left_hand_detection_rate"] == pytest.approx((left == "hand_estimator").mean())
        assert row["reproj_error_px"] == pytest.approx(rows.column("reproj_error_px").to_numpy().mean(), rel=1e-5)
        twist = np.maximum(np.abs(rows.column("left_wrist_twist_rad").to_numpy()),
                           np.abs(rows.column("right_wrist_twist_rad").to_numpy()))
        assert row["broken_wrist_frames"] == int((twist > np.deg2rad(45.0)).sum())
        joints, _ = forward_joints(body_model, smplx_parameters(rows))
        seg = rows.column("segment_id").to_numpy()
        naive = [np.linalg.norm(joints[t + 3, j] - 3 * joints[t + 2, j] + 3 * joints[t + 1, j] - joints[t, j]) * 1000
                 for t in range(len(joints) - 3) if seg[t] == seg[t + 3] for j in range(22)]
        assert row["jitter_body_mm_per_frame3"] == pytest.approx(np.mean(naive), rel=1e-5)
        steps = np.diff(rows.column("timestamp_s").to_numpy())
        assert row["frame_rate_fps"] == pytest.approx(1.0 / np.median(steps), rel=1e-5)
        assert row["irregular_frame_steps"] == 0                 # the fixture's videos are at a constant rate


def test_frame_timing_counts_dropped_frames_not_clock_rounding():
    true = np.arange(60) * 1001.0 / 30000.0                            # 29.97 fps
    rounded = np.round(true * 1000.0) / 1000.0                         # a millisecond clock: 33 / 34 ms steps
    assert frame_timing(rounded) == {"frame_rate_fps": pytest.approx(30000 / 1001, rel=0.03),
                                     "irregular_frame_steps": 0}
    dropped = np.delete(rounded, [10, 30, 31])                         # one drop and one run of two
    assert frame_timing(dropped)["irregular_frame_steps"] == 2
    assert frame_timing(np.array([0.5])) == {"frame_rate_fps": None, "irregular_frame_steps": 0}


def test_jitter_ignores_windows_across_cuts():
    rng = np.random.default_rng(0)
    joints = np.cumsum(rng.normal(size=(20, 3, 3)), axis=0) * 0.01
    seg = np.repeat([0, 1], 10)
    jumped = joints.copy()
    jumped[10:] += 5.0  # a cut: a huge jump between segments must not count
    assert third_difference_jitter_mm(jumped, seg) == pytest.approx(third_difference_jitter_mm(joints, seg))
    assert third_difference_jitter_mm(joints[:3], seg[:3]) is None
    line = np.linspace(0, 1, 20)[:, None, None] * np.ones((1, 3, 3))  # constant velocity: no jitter
    assert third_difference_jitter_mm(line, np.zeros(20)) == pytest.approx(0.0, abs=1e-9)


def test_npz_layout_and_absolute_hands(bundle, standin_model_dir, body_model):
    import smplx

    out, _ = bundle
    index = {r["video_id"]: r for r in pq.read_table(out / "manifest.parquet").to_pylist()}
    row = index["vid000"]
    rows = pq.read_table(out / row["data_file"]).filter(pc.equal(pc.field("video_id"), "vid000"))
    with np.load(out / row["npz_file"]) as npz:
        data = {k: npz[k] for k in npz.files}
    n = rows.num_rows
    assert data["poses"].shape == (n, 165) and data["trans"].shape == (n, 3) and data["betas"].shape == (10,)
    assert str(data["gender"]) == "neutral" and float(data["mocap_frame_rate"]) == pytest.approx(25.0)
    np.testing.assert_array_equal(data["frame_index"], rows.column("frame_index").to_numpy())
    # poses' hands are absolute: smplx with flat_hand_mean=True on them == flat_hand_mean=False on the rows
    kw = dict(model_type="smplx", use_pca=False, num_betas=10, num_expression_coeffs=10, batch_size=n)
    flat = smplx.create(str(standin_model_dir), flat_hand_mean=True, **kw)
    relative = smplx.create(str(standin_model_dir), flat_hand_mean=False, **kw)
    params = {k: torch.tensor(v) for k, v in smplx_parameters(rows).items() if k != "camera_weak_perspective"}
    poses = torch.from_numpy(data["poses"])
    with torch.no_grad():
        a = flat(global_orient=poses[:, :3], body_pose=poses[:, 3:66], jaw_pose=poses[:, 66:69],
                 left_hand_pose=poses[:, 75:120], right_hand_pose=poses[:, 120:165],
                 betas=params["betas"], expression=params["expression"], transl=torch.from_numpy(data["trans"]))
        b = relative(**params)
    np.testing.assert_allclose(a.joints.numpy(), b.joints.numpy(), atol=1e-5)
    np.testing.assert_allclose(data["pose_hand"][:, :45] - data["left_hand_pose"],
                               np.broadcast_to(body_model.hands_mean_left, (n, 45)), atol=1e-6)


def test_refusals(run_dir, tmp_path, body_model):
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "x").write_text("x")
    with pytest.raises(ExportError, match="not empty"):
        export_bundle(run_dir.base, busy, body_model=body_model)
    with pytest.raises(ValueError, match="unknown export format"):
        export_bundle(run_dir.base, tmp_path / "a", formats=("parquet", "csv"), body_model=body_model)
    with pytest.raises(ValueError, match="split-by"):
        export_bundle(run_dir.base, tmp_path / "b", split_by="path", body_model=body_model)


def test_no_finished_video_is_an_error(tmp_path, body_model):
    rd = make_run_dir(tmp_path / "run", videos=2, shard_size=2, frames=6, failed=(0, 1))
    with pytest.raises(ExportError, match="no finished video"):
        export_bundle(rd.base, tmp_path / "b", body_model=body_model)


def test_safe_names():
    assert export_mod.safe_file_stem("abc_01") == "abc_01"
    a, b = export_mod.safe_file_stem("a/b c"), export_mod.safe_file_stem("a_b c")
    assert a != b and "/" not in a and " " not in a
    assert export_mod.split_name(None) == "unassigned" and export_mod.split_name("dev set") == "dev_set"


def _evidence_tables(smooth: pa.Table, body_model, offset_px: float) -> dict[str, pa.Table]:
    """keypoints / hand / detect stage tables whose arm keypoints and hand landmarks are the smoothed joints
    projected with the table's camera, moved `offset_px` to the right."""
    from tamaththul3d.operators import image_agreement as ia

    n = smooth.num_rows
    joints = ia.table_joints(smooth, body_model)
    uv = ia.project_points(joints, smooth, Config().body.camera) + np.array([offset_px, 0.0])  # the run's
    keys = {k: smooth.column(k) for k in ("video_id", "frame_index", "timestamp_s")}
    size = {k: smooth.column(k) for k in ("image_width", "image_height")}
    kp = np.full((n, 33, 2), np.nan)
    conf = np.zeros((n, 33))
    for side in ia.SIDES:
        kp[:, list(ia.ARM_LANDMARKS[side])] = uv[:, list(ia.ARM_JOINTS[side])]
        conf[:, list(ia.ARM_LANDMARKS[side])] = 0.9
    keypoints = schemas.build_table("keypoints", {**keys, **size, "pose_detected": np.ones(n, bool),
                                                  "keypoints_2d": kp, "keypoints_conf": conf,
                                                  "world_landmarks": np.zeros((n, 33, 3))})
    hand_cols = {}
    for side in ia.SIDES:
        lm = np.zeros((n, 21, 2))
        lm[:, list(ia.MANO_FROM_MEDIAPIPE)] = uv[:, list(ia.HAND_JOINTS[side])]
        hand_cols.update({f"{side}_present": np.ones(n, bool), f"{side}_score": np.full(n, 0.9),
                          f"{side}_global_orient": np.zeros((n, 3)), f"{side}_hand_pose": np.zeros((n, 45)),
                          f"{side}_betas": np.zeros((n, 10)), f"{side}_keypoints_3d": np.zeros((n, 63)),
                          f"{side}_keypoints_2d": lm, f"{side}_box": np.zeros((n, 4))})
    hands = schemas.build_table("hands", {**keys, **hand_cols},
                                metadata={"hand_pose_convention": "flat", "left_hand_mirrored": "false"})
    detections = schemas.build_table("detections", {
        **keys, **size, "person_box": np.tile([0.0, 0.0, 320.0, 200.0], (n, 1)), "person_score": np.ones(n),
        "track_id": np.zeros(n, np.int32), "left_hand_box": np.zeros((n, 4)), "left_hand_score": np.ones(n),
        "right_hand_box": np.zeros((n, 4)), "right_hand_score": np.ones(n)})
    return {"keypoints": keypoints, "hands": hands, "detections": detections}


def test_quality_table_measures_the_image_agreement(tmp_path, body_model):
    rd = make_run_dir(tmp_path / "run", videos=2, shard_size=2, frames=[10, 8], failed=())
    for shard in rd.shards():
        smooth = rd.read_stage("smoothed", shard)
        for stage, table in _evidence_tables(smooth, body_model, 2.0).items():
            rd.write_stage(stage, shard, table)
    export_bundle(rd.base, tmp_path / "b", formats=("parquet",), body_model=body_model)
    quality = schemas.validate(pq.read_table(tmp_path / "b" / "quality" / "video_quality.parquet"), "video_quality")
    smooth = pa.concat_tables([rd.read_stage("smoothed", s) for s in rd.shards()])
    for row in quality.to_pylist():
        rows = smooth.filter(pc.equal(smooth.column("video_id"), row["video_id"]))
        for side in ("left", "right"):
            assert row[f"{side}_arm_image_error_px"] == pytest.approx(2.0, abs=1e-3)
            assert row[f"{side}_arm_image_error_box_share"] == pytest.approx(2.0 / 200.0, abs=1e-5)
            used = np.asarray(rows.column(f"{side}_hand_source").to_pylist()) == "hand_estimator"
            if used.any():
                assert row[f"{side}_hand_image_error_px"] == pytest.approx(2.0, abs=1e-3)
                assert row[f"{side}_hand_articulation_error_hand_sizes"] == pytest.approx(0.0, abs=1e-4)
            else:
                assert row[f"{side}_hand_image_error_px"] is None
    # The bundle's own export of the fixture without those stages leaves the fields null (see `bundle`).
