"""The face operator, its backends, the non-manual features and the face through align and smooth."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import torch

from tamaththul3d import schemas
from tamaththul3d.kinematics.face_landmarks import CANONICAL_IBUG68, mediapipe_to_ibug68
from tamaththul3d.kinematics.rotations import rotvec_to_rotmat
from tamaththul3d.operators import face_features as ffeat
from tamaththul3d.operators.base import FrameBatch
from tamaththul3d.operators.face import FaceOperator, face_columns, face_crop_boxes
from tamaththul3d.workflow.config import Config

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


def _frames(n, video_id="v", width=320, height=240):
    return FrameBatch(video_id=video_id, frame_indices=np.arange(n, dtype=np.int32),
                      timestamps_s=np.arange(n) / 30.0, images=np.zeros((n, height, width, 3), np.uint8),
                      original_width=width, original_height=height)


def _canonical_face_pixels(head_rotvec, scale=400.0, centre=(160.0, 100.0), brow_up_m=0.0, mouth_open_m=0.0):
    """A 478-point layout built from the canonical face (only the points the features read), seen by a
    weak-perspective camera: the canonical face turned by head_rotvec (model axes), brows lifted, mouth opened."""
    from tamaththul3d.operators.backends.synthetic_face import ibug_to_mesh_layout
    face = CANONICAL_IBUG68.copy()
    face[17:27, 1] += brow_up_m
    face[65:68, 1] -= mouth_open_m
    r = np.diag([1.0, -1.0, -1.0]) @ rotvec_to_rotmat(torch.as_tensor(head_rotvec, dtype=torch.float64)).numpy()
    px = scale * face @ r.T + np.array([*centre, 0.0])
    mesh = ibug_to_mesh_layout(px[None])[0]
    for iris, corners in ((468, (36, 39)), (473, (42, 45))):
        mesh[iris] = px[list(corners)].mean(0)
    return mesh


def test_mesh_layout_round_trip():
    from tamaththul3d.operators.backends.synthetic_face import ibug_to_mesh_layout
    ibug = np.random.default_rng(0).normal(size=(3, 68, 3))
    np.testing.assert_allclose(mediapipe_to_ibug68(ibug_to_mesh_layout(ibug)), ibug, atol=1e-12)


def test_features_of_known_faces():
    neutral = _canonical_face_pixels([0.0, 0.0, 0.0])
    raised = _canonical_face_pixels([0.0, 0.0, 0.0], brow_up_m=0.008)
    opened = _canonical_face_pixels([0.0, 0.0, 0.0], mouth_open_m=0.015)
    turned = _canonical_face_pixels([0.0, 0.3, 0.0])          # yaw towards the subject's left
    nodded = _canonical_face_pixels([-0.2, 0.0, 0.0])         # about -x: chin up
    tilted = _canonical_face_pixels([0.0, 0.0, 0.15])         # left ear up
    f = ffeat.nmm_features(np.stack([neutral, raised, opened, turned, nodded, tilted]), np.ones(6, bool))
    iod = np.linalg.norm(CANONICAL_IBUG68[45] - CANONICAL_IBUG68[36])
    assert f["nmm_face_size_px"][0] == pytest.approx(400 * iod, rel=1e-3)
    assert f["nmm_brow_raise_left"][1] - f["nmm_brow_raise_left"][0] == pytest.approx(0.008 / iod, rel=0.05)
    assert f["nmm_brow_raise_right"][1] > f["nmm_brow_raise_right"][0]
    assert f["nmm_mouth_opening"][2] - f["nmm_mouth_opening"][0] == pytest.approx(0.015 / iod, rel=0.1)
    np.testing.assert_allclose([f["nmm_head_yaw"][3], f["nmm_head_pitch"][4], f["nmm_head_roll"][5]],
                               [0.3, 0.2, 0.15], atol=0.02)
    assert abs(f["nmm_head_yaw"][0]) < 1e-3 and abs(f["nmm_head_pitch"][0]) < 1e-3
    np.testing.assert_allclose(f["nmm_gaze_left"][:3], 0.0, atol=1e-6)   # iris at the corner midpoint
    # a face not seen: NaN features
    g = ffeat.nmm_features(np.stack([neutral, neutral]), np.array([True, False]))
    assert np.isfinite(g["nmm_brow_raise_left"][0]) and np.isnan(g["nmm_brow_raise_left"][1])


def test_face_columns_pad_468_and_flag_missing():
    frames = _frames(2)
    lm = np.stack([_canonical_face_pixels([0, 0, 0])[:468], np.full((468, 3), np.nan)])
    cols = face_columns(frames, np.array([True, True]), np.array([1.0, 1.0]), lm)
    table = schemas.build_table("faces", cols)
    assert table.column("face_detected").to_pylist() == [True, False]   # no landmarks: not a face
    assert table.column("face_score").to_pylist() == [1.0, 0.0]
    lm2d = schemas.column_to_numpy(table, "face_landmarks_2d")
    assert lm2d.shape == (2, 478, 2) and np.isnan(lm2d[0, 468:]).all() and np.isnan(lm2d[1]).all()
    assert np.isnan(schemas.column_to_numpy(table, "nmm_gaze_left")[0]).all()  # no iris in a 468 mesh
    with pytest.raises(ValueError, match="468 or 478"):
        face_columns(frames, np.ones(2, bool), np.ones(2), np.zeros((2, 100, 3)))


def test_crop_boxes_from_pose():
    kp = np.full((2, 33, 2), np.nan)
    conf = np.zeros((2, 33))
    kp[0, 7], kp[0, 8], kp[0, 0] = (100, 50), (140, 50), (120, 55)
    conf[0, [0, 7, 8]] = 1.0
    box = face_crop_boxes(kp, conf, 2.0)
    np.testing.assert_allclose(box[0, 2] - box[0, 0], 80.0)
    assert np.isnan(box[1]).all()


def test_disabled_operator_runs_no_backend():
    op = FaceOperator.from_run_config(Config().replace(face={"enabled": False}))
    kp = schemas.empty("keypoints")
    frames = _frames(3)
    from tamaththul3d.operators.keypoints import frame_key_columns
    kp = schemas.build_table("keypoints", {**frame_key_columns(frames), "pose_detected": np.zeros(3, bool),
                                           "keypoints_2d": np.full((3, 33, 2), np.nan),
                                           "keypoints_conf": np.zeros((3, 33)),
                                           "world_landmarks": np.full((3, 33, 3), np.nan)})
    out = op({"keypoints": kp}, frames)
    assert not any(out.column("face_detected").to_pylist())
    assert schemas.provenance(out)["face"]["backend"] == "disabled"


# ---- the face through the chain (synthetic) ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def synthetic_run(standin_model_dir):
    import sys
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "workflow"))
    from run_fixtures import synthetic_image_stage
    from tamaththul3d.operators.backends import synthetic as sb
    sb.clear_cache()

    def run(**sections):
        config, worker, image = synthetic_image_stage(standin_model_dir, "face-v", 90, **sections)
        return config, worker.run_geometry(image.tables), image.tables
    return run


def test_face_through_align_and_smooth_recovers_the_ground_truth(synthetic_run, body_model):
    from tamaththul3d.synthetic.motion import corpus_settings, corpus_video
    config, geo, image = synthetic_run()
    seq = corpus_video(config.synthetic.seed, "face-v", corpus_settings(config.synthetic, fps=30.0,
                                                                       image_size=(640, 480)), num_frames=90)
    aligned, smoothed = geo["aligned"], geo["smoothed"]
    assert set(aligned.column("face_source").to_pylist()) == {"face_operator"}
    assert all(smoothed.column("face_valid").to_pylist())
    err = aligned.column("face_fit_error").to_numpy()
    assert np.nanmean(err) < 0.03
    # The fit takes the synthetic body estimator's betas, which are biased (its girth beta is ~0.4 off here, and
    # girth widens the stand-in's head and jaw capsules): that costs the jaw ~3 degrees here. With the true betas the
    # same landmarks give 0.3 deg (tests/kinematics/test_face_fit.py holds the 2-degree floor on the fit itself).
    for table in (aligned, smoothed):
        jaw = schemas.column_to_numpy(table, "jaw_pose", np.float64)
        assert np.rad2deg(np.abs(jaw[:, 0] - seq.jaw_pose[:, 0])).mean() < 4.0
        expr = schemas.column_to_numpy(table, "expression", np.float64)
        # The synthetic expression varies little (resting face + 0.3-amplitude sinusoids), so the correlation is
        # lower than for the N(0, 1) expressions of the fit's own test.
        corr = [np.corrcoef(expr[:, k], seq.expression[:, k])[0, 1] for k in range(10)
                if seq.expression[:, k].std() > 0.05]
        assert np.median(corr) >= 0.7, np.round(corr, 2)
    # the head follows the face: the head's global rotation equals the face fit's (checked in align)
    from tamaththul3d.operators.face_align import head_rotmats
    from tamaththul3d.kinematics.rotations import geodesic_distance
    p = {c: torch.from_numpy(schemas.column_to_numpy(aligned, c, np.float64)) for c in ("global_orient", "body_pose")}
    truth = head_rotmats(torch.from_numpy(seq.global_orient), torch.from_numpy(seq.body_pose).reshape(-1, 21, 3))
    got = head_rotmats(p["global_orient"], p["body_pose"])
    # in the camera frame: the synthetic head is seen some 8 degrees off the optical axis, which the weak fit alone
    # would carry into the head's rotation (face_align turns it onto the viewing ray)
    assert torch.rad2deg(geodesic_distance(got[:, 5], truth[:, 5])).mean() < 1.5


def test_aligned_keeps_the_face_fit_and_depth_starts_from_it(synthetic_run, body_model):
    """The aligned table's face_fit_* columns are align's fit: the head's global rotation is the stored one (camera
    frame), and its weak camera, looking along the head's viewing ray, s R_ray^T R L + t, reprojects the stored jaw
    and expression to the face_fit_error align measured. The depth operator's head from them is the head from a
    fresh face fit (the path it replaces), to float32 rounding."""
    from tamaththul3d.kinematics.face_fit import (contour_view, face_landmarks_local, face_model_from_body_model,
                                                  fit_face_in_chunks, reprojection_error)
    from tamaththul3d.kinematics.rotations import geodesic_distance, viewing_ray_rotmats
    from tamaththul3d.operators.face_align import camera_frame_head, fit_settings, head_rotmats, per_segment_median
    from tamaththul3d.operators.fit.camera import table_camera
    from tamaththul3d.operators.hand_depth import head_depth
    config, geo, image = synthetic_run()
    aligned, faces, depth = geo["aligned"], image["faces"], geo["hand_depth"]
    valid = aligned.column("face_valid").to_numpy(zero_copy_only=False).astype(bool)
    assert valid.all()
    col = lambda t, c: torch.from_numpy(schemas.column_to_numpy(t, c, np.float64))  # noqa: E731
    rot = rotvec_to_rotmat(col(aligned, "face_fit_head_orient"))
    scale, transl = col(aligned, "face_fit_scale"), col(aligned, "face_fit_transl_px")
    head = head_rotmats(col(aligned, "global_orient"), col(aligned, "body_pose"))[:, 5]
    assert torch.rad2deg(geodesic_distance(head, rot)).max() < 1e-3
    _, focal, principal = table_camera(aligned)
    seen = viewing_ray_rotmats(transl, torch.from_numpy(focal), torch.from_numpy(principal)).transpose(-1, -2) @ rot
    fm = face_model_from_body_model(body_model, num_expression=config.face.num_expression)
    betas = torch.from_numpy(per_segment_median(schemas.column_to_numpy(aligned, "betas", np.float64),
                                                aligned.column("video_id").to_numpy(zero_copy_only=False), valid,
                                                aligned.column("signer_segment").to_numpy()))
    local = face_landmarks_local(fm, betas, col(aligned, "expression"), rotvec_to_rotmat(col(aligned, "jaw_pose")),
                                 contour_view(seen))
    q = scale[:, None, None] * torch.einsum("nij,nlj->nli", seen, local)[..., :2] + transl[:, None]
    observed = torch.from_numpy(mediapipe_to_ibug68(schemas.column_to_numpy(faces, "face_landmarks_3d", np.float64)))
    conf = col(faces, "face_score")[:, None].clamp(0, 1).expand(-1, 68)
    box = schemas.column_to_numpy(faces, "face_box", np.float64)
    size = torch.from_numpy(np.sqrt((box[:, 2] - box[:, 0]) * (box[:, 3] - box[:, 1])))
    np.testing.assert_allclose(reprojection_error(q, observed[..., :2], conf, size).numpy(),
                               aligned.column("face_fit_error").to_numpy(), rtol=1e-3, atol=1e-6)
    fit = fit_face_in_chunks(fm, observed, conf, betas, fit_settings(config.face))
    inner = conf.clone()
    inner[:, :17] = 0.0
    fresh = head_depth(face_landmarks_local(fm, betas, fit.expression, rotvec_to_rotmat(fit.jaw_rotvecs), fit.views),
                       camera_frame_head(fit, focal, principal), observed[..., :2], inner, fit.scale, fit.transl,
                       torch.from_numpy(focal), torch.from_numpy(principal), size)
    np.testing.assert_allclose(col(depth, "head_position_m").numpy(), fresh.position_m.numpy(), atol=2e-5)
    np.testing.assert_allclose(depth.column("head_ray_std_m").to_numpy(), fresh.ray_std_m.numpy(), rtol=1e-3)


def test_face_disabled_releases_neutral_flagged_values(synthetic_run):
    _, geo, image = synthetic_run(face={"enabled": False})
    smoothed = geo["smoothed"]
    assert set(smoothed.column("face_source").to_pylist()) == {"disabled"}
    assert not any(smoothed.column("face_valid").to_pylist())
    for c in ("jaw_pose", "expression", "leye_pose", "reye_pose"):
        np.testing.assert_allclose(schemas.column_to_numpy(smoothed, c), 0.0, atol=1e-6)
    assert smoothed.column("face_fit_error").null_count == smoothed.num_rows


def test_face_source_body_keeps_the_body_estimator_face(synthetic_run):
    _, geo, image = synthetic_run(face={"source": "body"})
    aligned = geo["aligned"]
    assert set(aligned.column("face_source").to_pylist()) == {"body_estimator"}
    np.testing.assert_allclose(schemas.column_to_numpy(aligned, "expression"),
                               schemas.column_to_numpy(image["body"], "expression"), atol=1e-6)


def test_smoother_keeps_a_short_brow_raise():
    """A 0.3 s (9 frames at 30 fps) expression pulse of amplitude 1 keeps most of its peak through the smoother."""
    from tamaththul3d.operators.smooth import SmoothSettings, whittaker_smooth
    s = SmoothSettings.from_config()
    y = np.zeros((90, 1))
    y[40:49] = 1.0
    out = whittaker_smooth(y, np.ones(90), np.zeros(90, int), s.body_lambdas * s.expression_multiplier)
    assert out[40:49].max() > 0.9 and out[40:49].mean() > 0.75
    flattened = whittaker_smooth(y, np.ones(90), np.zeros(90, int), s.body_lambdas * s.shape_multiplier)
    assert flattened[40:49].max() < 0.75   # the old (shape) weights cut a third of it


# ---- real clips -------------------------------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.realdata
def test_mediapipe_finds_and_fits_the_face_in_every_frame(body_model):
    video = SHARED / "videos" / "asl_house.mp4"
    if not video.is_file():
        pytest.skip(f"{video} not found: the shared real clips are not on this machine")
    pytest.importorskip("mediapipe")
    from tamaththul3d.operators.face_align import align_face
    from tamaththul3d.operators.keypoints import KeypointsOperator
    from tamaththul3d.workflow.run.frames import iter_frame_batches
    config = Config().replace(frames={"max_frames": 40})
    kp_op, face_op = KeypointsOperator.from_run_config(config), FaceOperator.from_run_config(config)
    faces = []
    for batch in iter_frame_batches(str(video), config, video_id="asl_house"):
        faces.append(face_op({"keypoints": kp_op({}, batch)}, batch))
    faces = pa.concat_tables(faces)
    assert all(faces.column("face_detected").to_pylist())
    n = faces.num_rows
    params = {"global_orient": np.tile([np.pi, 0, 0], (n, 1)), "body_pose": np.zeros((n, 21, 3)),
              "jaw_pose": np.zeros((n, 3)), "betas": np.zeros((n, 10)), "expression": np.zeros((n, 10))}
    _, cols = align_face(params, np.ones(n, bool), faces, body_model, config.face)
    assert np.count_nonzero(cols["face_valid"]) >= np.count_nonzero(faces.column("face_detected").to_numpy())
    assert np.nanmean(cols["face_fit_error"].to_numpy(zero_copy_only=False)) < 0.03


@pytest.mark.slow
@pytest.mark.realdata
def test_pose_file_backend_reads_holistic_faces():
    pose = SHARED / "poses" / "fingerspelling_left.pose"
    if not pose.is_file():
        pytest.skip(f"{pose} not found: the shared .pose files are not on this machine")
    from tamaththul3d.operators.backends.face_pose_file import holistic_face_landmarks
    from tamaththul3d.operators.backends.pose_file import read_pose_file
    pf = read_pose_file(pose)
    lm = holistic_face_landmarks(pf)
    assert lm["face_landmarks_3d"].shape == (pf.frame_count, 478, 3) and lm["face_detected"].all()
    config = Config().replace(face={"backend": "pose_file", "pose_dir": str(pose.parent)})
    op = FaceOperator.from_run_config(config)
    frames = _frames(5, video_id="fingerspelling_left", width=pf.width, height=pf.height)
    from tamaththul3d.operators.keypoints import frame_key_columns
    kp = schemas.build_table("keypoints", {**frame_key_columns(frames), "pose_detected": np.zeros(5, bool),
                                           "keypoints_2d": np.full((5, 33, 2), np.nan),
                                           "keypoints_conf": np.zeros((5, 33)),
                                           "world_landmarks": np.full((5, 33, 3), np.nan)})
    out = op({"keypoints": kp}, frames)
    assert all(out.column("face_detected").to_pylist())
    np.testing.assert_allclose(schemas.column_to_numpy(out, "face_landmarks_2d")[0, :468],
                               lm["face_landmarks_3d"][0, :468, :2], atol=1e-3)
    assert np.isfinite(schemas.column_to_numpy(out, "nmm_gaze_left")).all()


def test_match_head_gives_the_face_rotation_and_keeps_the_torso():
    from tamaththul3d.kinematics.rotations import geodesic_distance
    from tamaththul3d.operators.face_align import head_rotmats, match_head
    g = torch.Generator().manual_seed(2)
    n = 20
    go = torch.randn(n, 3, generator=g, dtype=torch.float64)
    bp = 0.3 * torch.randn(n, 21, 3, generator=g, dtype=torch.float64)
    target = rotvec_to_rotmat(torch.randn(n, 3, generator=g, dtype=torch.float64))
    use = torch.arange(n) % 2 == 0
    out = match_head(go, bp, target, use, neck_share=0.5)
    before, after = head_rotmats(go, bp), head_rotmats(go, out)
    assert geodesic_distance(after[use, 5], target[use]).max() < 1e-9          # the head is the face's
    assert torch.equal(out[~use], bp[~use])                                    # frames without a face: untouched
    assert torch.allclose(after[:, :4], before[:, :4])                         # pelvis .. spine3 unchanged
    changed = [i for i in range(21) if not torch.allclose(out[:, i], bp[:, i])]
    assert changed == [11, 14]                                                 # only neck (12) and head (15)


def test_the_refined_head_is_the_face_fits_under_the_fitted_focal_length(synthetic_run):
    """align turns the weak face fit's head onto its viewing ray under the body table's focal length; refine,
    which fits the focal length per video, turns it again onto the ray under the fitted one (neck and head only).
    Under the same focal length the head does not move."""
    from tamaththul3d.kinematics.rotations import geodesic_distance, viewing_ray_rotmats
    from tamaththul3d.operators.face_align import head_onto_focal, head_rotmats
    from tamaththul3d.operators.fit.camera import table_camera

    _, geo, _ = synthetic_run()
    aligned, refined = geo["aligned"], geo["refined"]
    col = lambda t, c: torch.from_numpy(schemas.column_to_numpy(t, c, np.float64))  # noqa: E731
    _, focal_a, principal = table_camera(aligned)
    _, focal_r, _ = table_camera(refined)
    assert np.abs(focal_r / focal_a - 1).max() > 0.005                   # refine did move the focal length
    px = col(aligned, "face_fit_transl_px")
    turn = viewing_ray_rotmats(px, torch.from_numpy(focal_r), torch.from_numpy(principal)) \
        @ viewing_ray_rotmats(px, torch.from_numpy(focal_a), torch.from_numpy(principal)).transpose(-1, -2)
    head_a = head_rotmats(col(aligned, "global_orient"), col(aligned, "body_pose").reshape(-1, 21, 3))
    head_r = head_rotmats(col(refined, "global_orient"), col(refined, "body_pose").reshape(-1, 21, 3))
    assert torch.rad2deg(geodesic_distance(head_r[:, 5], turn @ head_a[:, 5])).max() < 1e-3
    assert torch.allclose(head_r[:, :4], head_a[:, :4], atol=1e-6)               # pelvis .. spine3 as aligned
    same = head_onto_focal(col(aligned, "global_orient"), col(aligned, "body_pose").reshape(-1, 21, 3), px,
                           torch.from_numpy(focal_a), torch.from_numpy(focal_a), torch.from_numpy(principal),
                           torch.ones(len(px), dtype=torch.bool), 0.5)
    torch.testing.assert_close(same, col(aligned, "body_pose").reshape(-1, 21, 3), atol=1e-9, rtol=0)


def test_eye_poses_follow_the_iris(body_model):
    """An iris moved towards the subject's left in both eyes turns both eye joints about +y (gaze towards +x)."""
    from tamaththul3d.operators.face_align import align_face
    frames = _frames(2)
    base = _canonical_face_pixels([0.0, 0.0, 0.0])
    looking = base.copy()
    looking[[468, 473], 0] += 400 * 0.004        # 4 mm on the face, image x = subject's left for a frontal face
    cols = face_columns(frames, np.ones(2, bool), np.ones(2), np.stack([base, looking]))
    faces = schemas.build_table("faces", cols)
    params = {"global_orient": np.tile([np.pi, 0, 0], (2, 1)), "body_pose": np.zeros((2, 21, 3)),
              "jaw_pose": np.zeros((2, 3)), "betas": np.zeros((2, 10)), "expression": np.zeros((2, 10))}
    _, out = align_face(params, np.ones(2, bool), faces, body_model, Config().face)
    assert list(out["face_source"]) == ["face_operator", "face_operator"]
    for key in ("leye_pose", "reye_pose"):
        np.testing.assert_allclose(out[key][0], 0.0, atol=1e-4)
        assert out[key][1, 1] == pytest.approx(np.arcsin(0.004 / 0.012), rel=0.05) and abs(out[key][1, 0]) < 1e-3


def test_face_pose_file_backend_round_trip(tmp_path):
    """A generated Holistic .pose file (478 face points) read back through the face operator: pixels rescaled to
    the video's size, z x width as depth, the frame without a face flagged, a file without faces refused."""
    import sys
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from test_keypoints import write_pose_bytes

    from tamaththul3d.operators.backends.face_pose_file import holistic_face_landmarks
    from tamaththul3d.operators.backends.pose_file import PoseFileError, read_pose_file
    components = (("POSE_LANDMARKS", 33), ("FACE_LANDMARKS", 478))
    frames_n, width, height = 4, 640, 360
    face = _canonical_face_pixels([0.0, 0.1, 0.0], scale=800.0, centre=(320.0, 150.0))
    face_norm_z = np.nan_to_num(face) * np.array([1.0, 1.0, 1.0 / width])     # pose-format keeps z normalised
    data = np.zeros((frames_n, 1, 33 + 478, 3), np.float32)
    conf = np.zeros((frames_n, 1, 33 + 478), np.float32)
    data[:, 0, 33:] = face_norm_z
    conf[:, 0, 33:] = 1.0
    data[1], conf[1] = 0, 0                                                     # no face in frame 1
    (tmp_path / "clip.pose").write_bytes(write_pose_bytes(data, conf, version=0.2, width=width, height=height,
                                                          fps=25.0, components=components))
    lm = holistic_face_landmarks(read_pose_file(tmp_path / "clip.pose"))
    assert lm["face_detected"].tolist() == [True, False, True, True]
    ok = np.isfinite(face).all(-1)
    np.testing.assert_allclose(lm["face_landmarks_3d"][0][ok], face[ok], rtol=1e-5, atol=1e-3)
    op = FaceOperator.from_run_config(Config().replace(face={"backend": "pose_file", "pose_dir": str(tmp_path)}))
    frames = _frames(frames_n, video_id="clip", width=width // 2, height=height // 2)   # the video is half size
    from tamaththul3d.operators.keypoints import frame_key_columns
    kp = schemas.build_table("keypoints", {**frame_key_columns(frames), "pose_detected": np.zeros(frames_n, bool),
                                           "keypoints_2d": np.full((frames_n, 33, 2), np.nan),
                                           "keypoints_conf": np.zeros((frames_n, 33)),
                                           "world_landmarks": np.full((frames_n, 33, 3), np.nan)})
    out = op({"keypoints": kp}, frames)
    assert out.column("face_detected").to_pylist() == [True, False, True, True]
    got = schemas.column_to_numpy(out, "face_landmarks_3d")[0]
    np.testing.assert_allclose(got[ok], face[ok] / 2, rtol=1e-5, atol=1e-3)
    assert abs(out.column("nmm_head_yaw")[0].as_py() - 0.1) < 0.02
    (tmp_path / "noface.pose").write_bytes(write_pose_bytes(data[..., :33, :], conf[..., :33], version=0.2,
                                                            width=width, height=height, fps=25.0,
                                                            components=components[:1]))
    with pytest.raises(PoseFileError, match="FACE_LANDMARKS"):
        holistic_face_landmarks(read_pose_file(tmp_path / "noface.pose"))


def test_face_operator_is_cheap_and_picklable():
    import pickle
    for backend in ("mediapipe", "synthetic", "pose_file"):
        op = FaceOperator.from_run_config(Config().replace(face={"backend": backend}))
        clone = pickle.loads(pickle.dumps(op))
        assert clone.backend_name == backend and not clone._ready


def test_per_segment_median_takes_each_signers_own_shape():
    """Medians per (video, segment), over the valid frames (all frames of a segment where none is valid)."""
    from tamaththul3d.operators.face_align import per_segment_median

    betas = np.array([[1.0], [3.0], [2.0], [10.0], [12.0], [-1.0], [-5.0]])
    videos = np.array(["a", "a", "a", "a", "a", "b", "b"])
    segments = np.array([0, 0, 0, 1, 1, 0, 0])
    valid = np.array([True, True, True, True, True, False, False])
    out = per_segment_median(betas, videos, valid, segments)[:, 0]
    np.testing.assert_array_equal(out, [2.0, 2.0, 2.0, 11.0, 11.0, -3.0, -3.0])
    np.testing.assert_array_equal(per_segment_median(betas, videos, valid)[:, 0], [3.0] * 5 + [-3.0] * 2)
