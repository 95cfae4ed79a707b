"""`--format pose` and `--format rrd`: the files hold the avatar's joints as the release rows say, read back through
the project's .pose reader, pose-format itself (where installed) and the Rerun SDK; verify checks them."""
from __future__ import annotations

import importlib.util
import sys

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from bundle_fixtures import FPS, IMAGE_H, IMAGE_W, make_run_dir
from tamaththul3d import schemas
from tamaththul3d.operators.backends.pose_file import read_pose_file
from tamaththul3d.workflow.config import Config
from tamaththul3d.workflow.release import pose_export, rrd_writer
from tamaththul3d.workflow.release.export import export_bundle, forward_joints, smplx_parameters, write_checksums
from tamaththul3d.workflow.release.projection import camera_arrays, project_rows
from tamaththul3d.workflow.release.verify import verify_bundle

HAVE_POSE_FORMAT = importlib.util.find_spec("pose_format") is not None
#: The fixture run's config is the defaults, so its camera model is the default one.
RUN_CAMERA = Config().body.camera


def _add_keypoints_stage(run, video_id="vid000"):
    """A keypoints stage for the shard of `video_id` (observed 2D landmarks), so the recording has something to show."""
    shard = [s for s in run.shards() if video_id in run.videos(s)][0]
    smoothed = run.read_stage("smoothed", shard)
    n = smoothed.num_rows
    rng = np.random.default_rng(0)
    kp = rng.uniform(0, 200, (n, 33, 2)).astype(np.float32)
    table = schemas.build_table("keypoints", {
        "video_id": smoothed.column("video_id"), "frame_index": smoothed.column("frame_index"),
        "timestamp_s": smoothed.column("timestamp_s"), "image_width": smoothed.column("image_width"),
        "image_height": smoothed.column("image_height"), "pose_detected": np.ones(n, bool),
        "keypoints_2d": kp.reshape(n, -1), "keypoints_conf": np.ones((n, 33), np.float32),
        "world_landmarks": np.zeros((n, 99), np.float32)})
    run.write_stage("keypoints", shard, table)
    return table


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    run = make_run_dir(tmp_path_factory.mktemp("run"), videos=3, shard_size=2, frames=[12, 9, 15], failed=())
    _add_keypoints_stage(run)
    return run


@pytest.fixture(scope="module")
def bundle(run_dir, tmp_path_factory, body_model):
    out = tmp_path_factory.mktemp("bundle") / "b"
    export_bundle(run_dir.base, out, formats=("parquet", "pose", "rrd"), body_model=body_model)
    return out


def _video(bundle, video_id):
    index = pq.read_table(bundle / "manifest.parquet")
    row = index.filter(pc.equal(index.column("video_id"), video_id)).to_pylist()[0]
    table = pq.read_table(bundle / row["data_file"], filters=[("video_id", "=", video_id)])
    return row, table


def test_verify_accepts_the_bundle(bundle):
    assert verify_bundle(bundle) == []
    index = pq.read_table(bundle / "manifest.parquet").to_pylist()
    assert all(r["pose_file"].endswith(".pose") and r["pose3d_file"].endswith(".3d.pose") and
               r["rrd_file"].endswith(".rrd") for r in index)


def test_pose_files_round_trip_through_the_project_reader(bundle, body_model):
    for video_id in ("vid000", "vid002"):
        row, table = _video(bundle, video_id)
        params = smplx_parameters(table)
        joints, _ = forward_joints(body_model, params)
        uv, _ = project_rows(joints, camera_arrays(table, RUN_CAMERA))
        p2, p3 = read_pose_file(bundle / row["pose_file"]), read_pose_file(bundle / row["pose3d_file"])
        for pose, fmt in ((p2, "XYC"), (p3, "XYZC")):
            assert [c for c in pose.components] == ["BODY", "LEFT_HAND", "RIGHT_HAND", "FACE"]
            assert {c.point_format for c in pose.components.values()} == {fmt}
            assert pose.frame_count == table.num_rows and pose.people == 1
            assert (pose.width, pose.height) == (IMAGE_W, IMAGE_H) and pose.fps == pytest.approx(FPS)
        assert p2.components["BODY"].points[:3] == ("pelvis", "left_hip", "right_hip")
        assert p2.components["LEFT_HAND"].points[0] == "left_wrist"
        assert len(p2.components["LEFT_HAND"].points) == 16 and len(p2.components["FACE"].points) == 4
        data2 = np.concatenate([c.data[:, 0] for c in p2.components.values()], axis=1)
        data3 = np.concatenate([c.data[:, 0] for c in p3.components.values()], axis=1)
        np.testing.assert_allclose(data2, uv[:, pose_export.POINT_JOINTS], atol=1e-3)   # pixels
        np.testing.assert_allclose(data3, joints[:, pose_export.POINT_JOINTS], atol=1e-6)  # metres
        left_conf = p2.components["LEFT_HAND"].confidence[:, 0]
        missing = np.array(table.column("left_hand_source").to_pylist()) == "missing"
        valid = table.column("body_valid").to_numpy(zero_copy_only=False)
        assert (left_conf[missing | ~valid] == 0).all() and (left_conf[~missing & valid] == 1).all()
        body_conf = p2.components["BODY"].confidence[:, 0]
        assert (body_conf[~valid] == 0).all() and (body_conf[valid] == 1).all()


@pytest.mark.skipif(not HAVE_POSE_FORMAT, reason="pose-format is not installed (the dev extra has it)")
def test_pose_files_read_by_pose_format(bundle):
    from pose_format import Pose

    row, table = _video(bundle, "vid001")
    pose = Pose.read((bundle / row["pose_file"]).read_bytes())
    assert [c.name for c in pose.header.components] == ["BODY", "LEFT_HAND", "RIGHT_HAND", "FACE"]
    assert pose.body.data.shape == (table.num_rows, 1, len(pose_export.POINT_JOINTS), 2)
    assert pose.body.fps == pytest.approx(FPS)
    ours = read_pose_file(bundle / row["pose_file"])
    np.testing.assert_allclose(np.asarray(pose.body.data.data)[:, 0, :22], ours.components["BODY"].data[:, 0])
    # its normalisation by the shoulder width works on our component names
    info = pose.header.normalization_info(p1=("BODY", "left_shoulder"), p2=("BODY", "right_shoulder"))
    pose.normalize(info)
    pose3d = Pose.read((bundle / row["pose3d_file"]).read_bytes())
    assert pose3d.body.data.shape[-1] == 3


def test_rrd_read_back_with_the_sdk(bundle, body_model):
    from rerun.chunk import RrdReader

    row, table = _video(bundle, "vid000")
    frames = table.column("frame_index").to_numpy()
    summary = rrd_writer.read_recording(bundle / row["rrd_file"])
    assert summary.application_id == "tamaththul3d" and summary.recording_id == "vid000"
    for entity in ("/world/joints", "/world/mesh", "/image/avatar/joints", "/image/avatar/bones",
                   "/quality/reproj_error_px", "/image/keypoints"):
        np.testing.assert_array_equal(summary.frames[entity], frames)
    assert "/world/mesh" in summary.static_entities  # the triangle indices, once
    params = smplx_parameters(table)
    joints, _ = forward_joints(body_model, params)
    uv, _ = project_rows(joints, camera_arrays(table, RUN_CAMERA))
    rows: dict[tuple[str, bool], list[dict]] = {}  # (entity, static) -> rows of all its chunks
    for chunk in RrdReader(bundle / row["rrd_file"]).stream():
        rows.setdefault((chunk.entity_path, chunk.is_static), []).extend(chunk.to_record_batch().to_pylist())

    def by_frame(entity, column):
        got = sorted(rows[(entity, False)], key=lambda r: r["frame_index"])
        return [r[column] for r in got], [r for r in got]

    scalars, _ = by_frame("/quality/reproj_error_px", "Scalars:scalars")
    np.testing.assert_allclose([v[0] for v in scalars], table.column("reproj_error_px").to_numpy(), rtol=1e-6)
    points, _ = by_frame("/image/avatar/joints", "Points2D:positions")
    np.testing.assert_allclose(np.array(points[4]), uv[4], atol=1e-3)
    assert len(rows[("/world/mesh", True)][0]["Mesh3D:triangle_indices"]) == len(body_model.faces)
    times, _ = by_frame("/world/mesh", "video_time")
    np.testing.assert_allclose([t.total_seconds() for t in times], table.column("timestamp_s").to_numpy(),
                               atol=1e-6)
    vertices, _ = by_frame("/world/mesh", "Mesh3D:vertex_positions")
    assert len(vertices[0]) == body_model.num_vertices
    # a video without a keypoints stage in the run: the avatar only
    other = rrd_writer.read_recording(bundle / _video(bundle, "vid002")[0]["rrd_file"])
    assert "/image/keypoints" not in other.frames and "/world/joints" in other.frames


def test_skeleton_option_and_verify_catches_damage(run_dir, tmp_path, body_model):
    out = tmp_path / "b"
    config = Config().replace(export={"rrd_geometry": "skeleton"})
    export_bundle(run_dir.base, out, formats=("rrd", "pose"), config=config, body_model=body_model)
    assert verify_bundle(out) == []
    row, table = _video(out, "vid001")
    summary = rrd_writer.read_recording(out / row["rrd_file"])
    assert "/world/skeleton" in summary.frames and "/world/mesh" not in summary.frames
    # a recording with a frame short, a truncated pose file: both reported, once the checksums are redone
    params = smplx_parameters(table.slice(1))
    joints, _ = forward_joints(body_model, params)
    rrd_writer.write_video_rrd(out / row["rrd_file"], table.slice(1), joints, geometry="skeleton")
    pose_path = out / row["pose_file"]
    pose_path.write_bytes(pose_path.read_bytes()[:-40])
    write_checksums(out)
    problems = verify_bundle(out)
    assert any(row["rrd_file"] in p and "/world/joints has" in p for p in problems), problems
    assert any(row["pose_file"] in p and "truncated" in p for p in problems), problems


def test_bad_geometry_and_missing_sdk(run_dir, tmp_path, body_model, monkeypatch):
    from tamaththul3d.workflow.config import ConfigError

    with pytest.raises(ConfigError, match="rrd_geometry"):
        export_bundle(run_dir.base, tmp_path / "a", formats=("rrd",), body_model=body_model,
                      config=Config().replace(export={"rrd_geometry": "points"}))
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` now fails as if not installed
    with pytest.raises(rrd_writer.RrdUnavailableError, match=r"pip install 'rerun-sdk==0.41.0'"):
        export_bundle(run_dir.base, tmp_path / "b", formats=("rrd",), body_model=body_model)
    assert not (tmp_path / "b").exists()


def test_cli_export_pose_rrd_and_verify(run_dir, tmp_path, standin_model_dir, capsys):
    from tamaththul3d.workflow.cli import main

    out = tmp_path / "cli"
    assert main(["export", run_dir.base, "--out", str(out), "--format", "pose", "--format", "rrd",
                 "--set", f"body_model.path={standin_model_dir}"]) == 0
    assert main(["verify", str(out)]) == 0
    assert "consistent" in capsys.readouterr().out
    assert len(list((out / "rrd").rglob("*.rrd"))) == 3 and len(list((out / "pose").rglob("*.3d.pose"))) == 3


def test_mesh_in_blocks_equals_the_whole_mesh(tmp_path, body_model, monkeypatch):
    """The export hands the writer a function of frame blocks: the logged vertices are the same as from the
    whole (T, V, 3) array, across block boundaries."""
    from bundle_fixtures import smoothed_table
    from rerun.chunk import RrdReader

    from tamaththul3d.workflow.release.export import mesh_vertices

    monkeypatch.setattr(rrd_writer, "MESH_BLOCK", 4)
    table = smoothed_table("blk", 9, seed=2)
    params = smplx_parameters(table)
    joints, _ = forward_joints(body_model, params)
    whole = mesh_vertices(body_model, params)
    calls = []

    def blocks(a, b):
        calls.append((a, b))
        return whole[a:b]

    faces = np.asarray(body_model.faces)
    for name, vertices in (("whole", whole), ("blocks", blocks)):
        rrd_writer.write_video_rrd(tmp_path / f"{name}.rrd", table, joints, vertices=vertices, faces=faces)
    assert calls == [(0, 4), (4, 8), (8, 9)]

    def logged(path):
        rows = [r for c in RrdReader(path).stream() if c.entity_path == "/world/mesh" and not c.is_static
                for r in c.to_record_batch().to_pylist()]
        return np.array([r["Mesh3D:vertex_positions"] for r in sorted(rows, key=lambda r: r["frame_index"])])

    got = logged(tmp_path / "blocks.rrd")
    np.testing.assert_array_equal(got, logged(tmp_path / "whole.rrd"))
    np.testing.assert_allclose(got, whole, atol=1e-6)


def test_verify_still_accepts_a_bundle_from_before_these_formats(run_dir, tmp_path, body_model):
    """A manifest without the pose/rrd columns (a bundle exported before them) verifies; a manifest missing
    another column still does not."""
    out = tmp_path / "old"
    export_bundle(run_dir.base, out, formats=("parquet",), body_model=body_model)
    manifest = pq.read_table(out / "manifest.parquet")
    pq.write_table(manifest.drop_columns(["pose_file", "pose3d_file", "rrd_file"]), out / "manifest.parquet")
    write_checksums(out)
    assert verify_bundle(out) == []
    pq.write_table(manifest.drop_columns(["npz_file"]), out / "manifest.parquet")
    write_checksums(out)
    assert any("is not the bundle manifest schema" in p for p in verify_bundle(out))
