"""synthetic.observations: schemas, determinism, and each estimator's error shaped as documented."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from tamaththul3d import schemas
from tamaththul3d.kinematics.rotations import (
    geodesic_distance, mirror_rotvec, procrustes, project_weak_perspective, rotvec_to_rotmat, twist_angle,
)
from tamaththul3d.kinematics.skeleton import L_ELBOW, L_SHOULDER, L_WRIST, R_ELBOW, R_SHOULDER, R_WRIST
from tamaththul3d.synthetic.motion import generate_corpus, generate_sequence, rng_for
from tamaththul3d.synthetic.observations import (
    BODY_QUALITIES, HANDS_METADATA, HandNoise, _miss_mask, _project, ground_truth_table, hand_keypoints_21,
    mediapipe_points, observe, pose_ground_truth, pose_parameters, resolve_body_noise,
)

PARAMS = ("global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "jaw_pose", "betas", "expression",
          "transl")
WRISTS = {"left": L_WRIST, "right": R_WRIST}


@pytest.fixture(scope="module")
def case(body_model):
    seq = generate_sequence(21, 240, cuts=1)
    return seq, observe(seq, body_model, 4), pose_ground_truth(seq, body_model)


def params_of(table, rows=slice(None)):
    return {k: schemas.column_to_numpy(table, k, np.float64).reshape(table.num_rows, -1)[rows] for k in PARAMS}


def hand_errors_mm(body_model, pred, true_vertices):
    """Mean per-hand PA-MPVPE (mm) of table-layout parameters `pred` against the mesh `true_vertices` (N, V, 3)."""
    pred_vertices, _ = body_model.mesh_forward(pred, dtype=torch.float64)
    out = {}
    for side in ("left", "right"):
        ids = torch.tensor(body_model.hand_vertex_ids[side])
        aligned, *_ = procrustes(pred_vertices[:, ids], true_vertices[:, ids])
        out[side] = 1000 * (aligned - true_vertices[:, ids]).norm(dim=-1).mean().item()
    return out


def test_tables_validate_and_carry_conventions(case):
    seq, obs, _ = case
    assert set(obs) == {"keypoints", "detections", "body", "hands"}
    for name, table in obs.items():
        schemas.validate(table, name)
        assert table.num_rows == seq.num_frames
        np.testing.assert_array_equal(table.column("frame_index").to_numpy(), seq.frame_indices)
        assert table.column("video_id").to_pylist() == [seq.video_id] * seq.num_frames
        assert schemas.provenance(table)["synthetic"]["seed"] == 4
    meta = obs["hands"].schema.metadata
    assert {k: meta[k.encode()].decode() for k in HANDS_METADATA} == HANDS_METADATA
    np.testing.assert_array_equal(obs["detections"].column("track_id").to_numpy(), seq.segment_ids)


def test_observations_are_deterministic(body_model):
    seq = generate_sequence(3, 60)
    a, b, c = observe(seq, body_model, 1), observe(seq, body_model, 1), observe(seq, body_model, 2)
    for name in a:
        assert a[name].schema.equals(b[name].schema, check_metadata=True), name
        for column in a[name].column_names:  # NaN (a missing box) equals NaN here, unlike pa.Table.equals
            np.testing.assert_array_equal(schemas.column_to_numpy(a[name], column, np.float64),
                                          schemas.column_to_numpy(b[name], column, np.float64), err_msg=column)
    assert not np.allclose(schemas.column_to_numpy(a["body"], "body_pose"),
                           schemas.column_to_numpy(c["body"], "body_pose"))


def test_keypoints_are_projected_landmarks_with_pixel_noise(case):
    seq, obs, pose = case
    kp = obs["keypoints"]
    truth = _project(mediapipe_points(pose), seq)
    observed = schemas.column_to_numpy(kp, "keypoints_2d", np.float64)
    conf = schemas.column_to_numpy(kp, "keypoints_conf", np.float64)
    assert ((conf >= 0) & (conf <= 1)).all()
    confident = conf > 0.5
    error = np.linalg.norm(observed - truth, axis=-1)
    assert 1.5 < np.median(error[confident]) < 4.0
    # Upper-body landmarks are in the image: there, low confidence marks the outliers.
    upper_error, upper_confident = error[:, :23], confident[:, :23]
    assert upper_error[~upper_confident].mean() > 3 * np.median(upper_error[upper_confident])
    assert 0.01 < (conf[:, 11:17] < 0.5).mean() < 0.08, "occasional low confidence on the arms"
    # The subject's own left shoulder (11) appears on the image's right for a signer facing the camera.
    assert (observed[:, 11, 0] > observed[:, 12, 0]).all()
    # Legs are below the frame of an upper-body shot: low visibility.
    assert conf[:, 27:].mean() < 0.3 and conf[:, 11:17].mean() > 0.85
    world = schemas.column_to_numpy(kp, "world_landmarks", np.float64)
    np.testing.assert_allclose((world[:, 23] + world[:, 24]) / 2, 0.0, atol=0.05)


def test_detections_box_the_signer_and_the_found_hands(case):
    seq, obs, pose = case
    det, hands = obs["detections"], obs["hands"]
    person = schemas.column_to_numpy(det, "person_box", np.float64)
    shoulders = _project(pose.joints[:, [L_SHOULDER, R_SHOULDER]], seq)
    assert ((shoulders[..., 0] > person[:, None, 0]) & (shoulders[..., 0] < person[:, None, 2])
            & (shoulders[..., 1] > person[:, None, 1]) & (shoulders[..., 1] < person[:, None, 3])).all()
    for side in ("left", "right"):
        box = schemas.column_to_numpy(det, f"{side}_hand_box", np.float64)
        present = hands.column(f"{side}_present").to_numpy(zero_copy_only=False)
        found = np.isfinite(box).all(axis=1)
        np.testing.assert_array_equal(found, present)
        centre = _project(hand_keypoints_21(pose, side), seq).mean(axis=1)
        assert ((centre[found] > box[found, :2]) & (centre[found] < box[found, 2:])).all()


def test_hand_misses_come_in_bursts_at_the_requested_rate(body_model):
    mask = _miss_mask(rng_for(0, "test"), 40_000, 0.05, 3.0)
    assert mask.mean() == pytest.approx(0.05, abs=0.006)
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, mask.astype(int), 0])))[::2]
    assert 2.0 < runs.mean() < 4.5
    assert not _miss_mask(rng_for(0, "test"), 100, 0.0, 3.0).any()
    with pytest.raises(ValueError, match="hand_miss_rate"):
        _miss_mask(rng_for(0, "test"), 100, 1.0, 3.0)
    # End to end, over a small corpus: ~5% missing per hand, and a missing hand has score 0 and no keypoints.
    present = []
    for _, seq in generate_corpus(8, 6, (120, 150)):
        hands = observe(seq, body_model, 0)["hands"]
        for side in ("left", "right"):
            p = hands.column(f"{side}_present").to_numpy(zero_copy_only=False)
            present.append(p)
            score = hands.column(f"{side}_score").to_numpy()
            assert (score[~p] == 0).all() and (score[p] > 0.8).all()
            assert np.isnan(schemas.column_to_numpy(hands, f"{side}_keypoints_3d")[~p]).all()
            assert (schemas.column_to_numpy(hands, f"{side}_global_orient")[~p] == 0).all()
    assert 1 - np.concatenate(present).mean() == pytest.approx(0.05, abs=0.025)


def test_hand_estimator_gives_the_true_global_wrist_rotation_left_mirrored(case, body_model):
    seq, obs, pose = case
    hands = obs["hands"]
    for side in ("left", "right"):
        present = hands.column(f"{side}_present").to_numpy(zero_copy_only=False)
        orient = torch.from_numpy(schemas.column_to_numpy(hands, f"{side}_global_orient", np.float64))
        flat = torch.from_numpy(schemas.column_to_numpy(hands, f"{side}_hand_pose", np.float64))
        if side == "left":  # WiLoR's mirrored left hand back to the subject's left hand
            orient, flat = mirror_rotvec(orient), mirror_rotvec(flat)
        truth = torch.from_numpy(pose.glob_rotmats[:, WRISTS[side]])
        error = np.degrees(geodesic_distance(rotvec_to_rotmat(orient), truth).numpy())[present]
        # 3 degrees per component, and ~1% palm flips (180 deg about the hand's long axis).
        flipped = error > 90
        assert np.median(error) < 8 and error[~flipped].max() < 20, side
        assert flipped.mean() < 0.05 and (error[flipped] > 150).all(), side
        mirrored_error = np.degrees(geodesic_distance(rotvec_to_rotmat(mirror_rotvec(orient)), truth).numpy())
        if side == "left":
            assert np.median(mirrored_error[present]) > 30, "without un-mirroring the left wrist is wrong"
        mean = body_model.hands_mean_left if side == "left" else body_model.hands_mean_right
        stored = flat.reshape(-1, 45).numpy() - mean
        finger_error = np.abs(stored - getattr(seq, f"{side}_hand_pose"))[present]
        assert finger_error.mean() < np.radians(8)
        # Keypoints are wrist-relative, in the (mirrored) camera axes.
        kp3d = schemas.column_to_numpy(hands, f"{side}_keypoints_3d", np.float64)[present]
        truth3d = hand_keypoints_21(pose, side)[present]
        truth3d = truth3d - truth3d[:, :1]
        if side == "left":
            truth3d = truth3d * np.array([-1.0, 1.0, 1.0])
        np.testing.assert_allclose(kp3d, truth3d, atol=0.02)


def test_body_estimator_hand_error_is_about_18mm_and_the_hand_estimator_is_better(body_model):
    rows = np.arange(0, 90, 9)
    errors = {"good": [], "poor": [], "hand": []}
    for seed in range(2):
        seq = generate_sequence(seed, 90)
        truth = {k: getattr(seq, k)[rows] for k in PARAMS}
        true_vertices, _ = body_model.mesh_forward(truth, dtype=torch.float64)
        for quality in ("good", "poor"):
            obs = observe(seq, body_model, seed, body_quality=quality, hand_miss_rate=0.0)
            errors[quality].append(hand_errors_mm(body_model, params_of(obs["body"], rows), true_vertices))
        hands = obs["hands"]
        substituted = dict(truth)
        for side, mean in (("left", body_model.hands_mean_left), ("right", body_model.hands_mean_right)):
            flat = torch.from_numpy(schemas.column_to_numpy(hands, f"{side}_hand_pose", np.float64))
            flat = mirror_rotvec(flat) if side == "left" else flat
            substituted[f"{side}_hand_pose"] = (flat.reshape(-1, 45).numpy() - mean)[rows]
        errors["hand"].append(hand_errors_mm(body_model, substituted, true_vertices))
    mean = {k: np.mean([[e["left"], e["right"]] for e in v], axis=0) for k, v in errors.items()}
    assert ((mean["good"] > 14) & (mean["good"] < 22)).all(), mean
    assert (mean["poor"] > mean["good"]).all(), mean
    assert (mean["hand"] < 0.6 * mean["good"]).all(), mean


def test_body_estimator_misses_forearm_twist_and_biases_shoulders(case, body_model):
    seq, obs, pose = case
    body = obs["body"]
    estimated = pose_parameters(body_model, params_of(body))
    rest = torch.from_numpy(pose.rest_joints)
    noise = BODY_QUALITIES["good"]
    for k, (elbow, wrist) in enumerate(((L_ELBOW, L_WRIST), (R_ELBOW, R_WRIST))):
        axis = rest[:, wrist] - rest[:, elbow]
        true_twist = (twist_angle(torch.from_numpy(pose.rel_rotmats[:, elbow]), axis)
                      + twist_angle(torch.from_numpy(pose.rel_rotmats[:, wrist]), axis)).numpy()
        seen_twist = twist_angle(torch.from_numpy(estimated.rel_rotmats[:, elbow]), axis).numpy()
        slope = np.polyfit(true_twist, seen_twist, 1)[0]
        # Up to 0.1: the forearm-direction swing composed with the elbow's own rotation adds a twist that depends
        # on the arm's pose, so on one 240-frame motion the slope is not twist_gain exactly (0.18 and 0.28 here).
        assert slope == pytest.approx(noise.twist_gain, abs=0.1)
        # Its wrist twist is its own (noise), not the truth's; its forearm points a few degrees off.
        seen_wrist = twist_angle(torch.from_numpy(estimated.rel_rotmats[:, wrist]), axis).numpy()
        assert 0.5 * noise.wrist_twist_deg < np.degrees(seen_wrist).std() < 2.0 * noise.wrist_twist_deg
        direction = lambda rel: np.einsum("tij,tj->ti", rel, axis.numpy())   # noqa: E731
        cos = (direction(estimated.rel_rotmats[:, elbow]) * direction(pose.rel_rotmats[:, elbow])).sum(-1) / (
            np.linalg.norm(axis.numpy(), axis=-1) ** 2)
        off = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        assert 2 < off.mean() < 12
    for shoulder in (L_SHOULDER, R_SHOULDER):
        error = np.degrees(geodesic_distance(torch.from_numpy(estimated.rel_rotmats[:, shoulder]),
                                             torch.from_numpy(pose.rel_rotmats[:, shoulder])).numpy())
        other = np.degrees(geodesic_distance(torch.from_numpy(estimated.rel_rotmats[:, 3]),
                                             torch.from_numpy(pose.rel_rotmats[:, 3])).numpy())
        assert error.mean() > 2 * other.mean() and 4 < error.mean() < 15
    # Its weak-perspective camera puts its own torso on the image of the true torso.
    camera = torch.from_numpy(schemas.column_to_numpy(body, "camera_weak_perspective", np.float64))
    projected = project_weak_perspective(torch.from_numpy(estimated.joints), camera).numpy()
    truth = _project(pose.joints, seq)
    torso = [0, 3, 6, 9, 12]
    assert np.median(np.linalg.norm(projected[:, torso] - truth[:, torso], axis=-1)) < 8
    # The shape is noisy but constant-ish within a segment; depth jitters around a per-segment bias.
    betas = schemas.column_to_numpy(body, "betas", np.float64)
    assert 0.01 < np.abs(betas - seq.betas).mean() < 0.4


def test_body_quality_options():
    assert resolve_body_noise("poor") is BODY_QUALITIES["poor"]
    doubled = resolve_body_noise(2.0)
    assert doubled.joint_deg == 2 * BODY_QUALITIES["good"].joint_deg
    assert doubled.twist_gain == BODY_QUALITIES["good"].twist_gain
    with pytest.raises(ValueError, match="body_quality"):
        resolve_body_noise("excellent")
    with pytest.raises(TypeError):
        resolve_body_noise(None)


def test_ground_truth_table_holds_the_sequence(case, body_model):
    seq, _, _ = case
    gt = ground_truth_table(seq, body_model)
    schemas.validate(gt, "smoothed")
    for name in PARAMS:
        np.testing.assert_allclose(schemas.column_to_numpy(gt, name, np.float64).reshape(seq.num_frames, -1),
                                   getattr(seq, name), atol=1e-6, rtol=1e-6)
    np.testing.assert_array_equal(gt.column("segment_id").to_numpy(), seq.segment_ids)
    # A share (at most 0.4 of 80 deg) of the twist sits at the wrist in the ground truth: never "broken".
    for side in ("left", "right"):
        assert np.abs(gt.column(f"{side}_wrist_twist_rad").to_numpy()).max() < np.radians(40)
    assert gt.column("reproj_error_px").null_count == seq.num_frames
    schemas.validate(ground_truth_table(seq), "smoothed")  # without a body model: nominal forearm axes


@pytest.mark.parametrize("convention,mirrored", [("flat", True), ("mean_relative", False), ("mean_relative", True)])
def test_hand_conventions_follow_method_md(body_model, convention, mirrored):
    """flat: R = exp(stored + hands_mean); mirrored left: M R M^T with M = diag(-1, 1, 1), i.e. (x, -y, -z)."""
    seq = generate_sequence(3, 40)
    hands = observe(seq, body_model, 2, hand_miss_rate=0.0, hand_convention=convention,
                    left_hand_mirrored=mirrored, hand_noise=HandNoise(wrist_deg=0.0, finger_deg=0.0,
                                                                       flip_rate=0.0))["hands"]
    meta = hands.schema.metadata
    assert meta[b"hand_pose_convention"].decode() == convention
    assert meta[b"left_hand_mirrored"].decode() == ("true" if mirrored else "false")
    pose = pose_ground_truth(seq, body_model)
    got = schemas.column_to_numpy(hands, "left_hand_pose", np.float64).reshape(-1, 3)
    stored = seq.left_hand_pose.reshape(-1, 15, 3)
    expected = stored + (body_model.hands_mean_left.reshape(15, 3) if convention == "flat" else 0.0)
    expected = expected.reshape(-1, 3)
    if mirrored:
        expected = expected * np.array([1.0, -1.0, -1.0])
    close = Rotation.from_rotvec(got).inv() * Rotation.from_rotvec(expected)
    assert close.magnitude().max() < 1e-6
    orient = schemas.column_to_numpy(hands, "left_global_orient", np.float64)
    m = np.diag([-1.0, 1.0, 1.0])
    truth = pose.glob_rotmats[:, L_WRIST]
    truth = m @ truth @ m if mirrored else truth
    np.testing.assert_allclose(Rotation.from_rotvec(orient).as_matrix(), truth, atol=1e-6)
