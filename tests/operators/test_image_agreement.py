"""Issue 9: the image-agreement metric, the hands' 2D orientation fit, the shoulders+elbows refinement with hand
targets, and the smoother's image-consistency pass, on exactly known synthetic inputs."""
from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pytest
import torch
from geometry_cases import (
    CAMERA,
    SIDES,
    aligned_wrist_glob,
    make_case,
    make_detections,
    make_keypoints,
    run_operator,
    set_column,
    table_arm_points,
    true_arm_points,
)
from tamaththul3d.kinematics.rotations import geodesic_distance, rotvec_to_rotmat
from tamaththul3d.operators.fit import indices as ix
from tamaththul3d.operators import align as al
from tamaththul3d.operators import image_agreement as ia
from tamaththul3d.operators import refine as rf
from tamaththul3d.operators.backends.hand_image_fit import fit_hand_rotation_2d

from tamaththul3d import schemas

# ---- the metric ---------------------------------------------------------------------------------------------------

def _truth_joints(truth, body_model) -> np.ndarray:
    """(N, 55, 3) camera-frame joints of the ground truth (hands: the stored truth finger poses)."""
    n = len(truth["transl"])
    rotmats = body_model.full_pose_rotmats(
        torch.from_numpy(truth["global_orient"]), torch.from_numpy(truth["body_pose"].reshape(n, 63)),
        None, torch.from_numpy(truth["gt_hands"]["left"].reshape(n, 45)),
        torch.from_numpy(truth["gt_hands"]["right"].reshape(n, 45)))
    _, joints = body_model.joints_forward(rotmats, body_model.rest_joints(torch.from_numpy(truth["betas"])),
                                          torch.from_numpy(truth["transl"]))
    return joints.numpy()


def _hand_landmarks(joints: np.ndarray, side: str) -> np.ndarray:
    """(N, 21, 2) px: MediaPipe-order hand landmarks at the projected SMPL-X hand joints (tips at the DIPs)."""
    uv = CAMERA[0] * joints[..., :2] + np.array(CAMERA[1:])
    out = np.zeros((len(joints), 21, 2))
    out[:, list(ix.MANO_FROM_MEDIAPIPE)] = uv[:, list(ix.HAND_JOINTS[side])]
    for tip, dip in ((4, 3), (8, 7), (12, 11), (16, 15), (20, 19)):
        out[:, tip] = out[:, dip]
    return out


def _truth_table(body_model, n=12, seed=0):
    body, hands, truth = make_case(body_model, n=n, seed=seed)
    table = set_column(body, "body_pose", truth["body_pose"].reshape(n, 63).astype(np.float32))
    for s in SIDES:
        table = set_column(table, f"{s}_hand_pose", truth["gt_hands"][s].reshape(n, 45).astype(np.float32))
    # No twist limit: the constructed case's random forearm twists must reach the avatar as they are; nor one shape
    # per segment: its random per-frame shapes are the truth's.
    aligned = run_operator(al.AlignOperator, body_model, {"body": table, "hands": hands},
                           align={"forearm_twist_limit_deg": 180.0, "shape": "frame"})
    return aligned, hands, truth


@pytest.mark.parametrize("offset", [0.0, 3.0])
def test_metric_measures_known_offsets(body_model, offset):
    aligned, hands, truth = _truth_table(body_model)
    n = aligned.num_rows
    # The table carries the truth's own hand poses, so its joints are the truth's.
    joints = ia.table_joints(aligned, body_model)
    np.testing.assert_allclose(joints, _truth_joints(truth, body_model), atol=2e-5)
    keypoints = make_keypoints(truth)
    kp = schemas.column_to_numpy(keypoints, "keypoints_2d", np.float64)
    kp[:, list(ix.SUPERVISED_MEDIAPIPE), 0] += offset                   # every arm keypoint `offset` px right
    keypoints = set_column(keypoints, "keypoints_2d", kp.reshape(n, 66).astype(np.float32))
    box_h = 430.0
    detections = make_detections(n)
    for k, s in enumerate(SIDES):
        lm = _hand_landmarks(joints, s)
        lm[..., 1] += offset                                             # the hands `offset` px down
        hands = set_column(hands, f"{s}_keypoints_2d", lm.reshape(n, 42).astype(np.float32))
    agreement = ia.image_agreement(aligned, keypoints, hands, detections, body_model)
    np.testing.assert_allclose(agreement.arm_px, offset, atol=2e-3)
    np.testing.assert_allclose(agreement.arm_share, offset / box_h, atol=1e-5)
    assert agreement.hand_used.all()
    np.testing.assert_allclose(agreement.hand_px, offset, atol=2e-3)
    np.testing.assert_allclose(agreement.hand_sizes, offset / agreement.hand_size_px, atol=1e-4)
    # A pure translation is no articulation error.
    np.testing.assert_allclose(agreement.hand_pa_sizes, 0.0, atol=1e-4)
    summary = ia.summarise(agreement)
    assert summary["left"]["arm"]["wrist"]["px"] == pytest.approx(offset, abs=2e-3)
    q = ia.quality_columns(agreement)
    assert q["right_hand_image_error_px"] == pytest.approx(offset, abs=2e-3)
    assert q["left_arm_image_error_box_share"] == pytest.approx(offset / box_h, abs=1e-5)


def test_elbow_circle_best_is_zero_on_the_own_elbow_and_never_above_the_elbow_error(body_model):
    """The avatar's own projected elbows as keypoints: the circle's best is 0; keypoints moved 6 px: the best is at
    most the elbow's own error, and NaN where the elbow keypoint is not seen."""
    aligned, hands, truth = _truth_table(body_model, n=8)
    n = aligned.num_rows
    joints = ia.table_joints(aligned, body_model)
    keypoints = make_keypoints(truth)
    best = ia.elbow_circle_best_px(aligned, keypoints, joints)
    np.testing.assert_allclose(best, 0.0, atol=1e-2)
    kp = schemas.column_to_numpy(keypoints, "keypoints_2d", np.float64)
    kp[:, list(ix.SUPERVISED_MEDIAPIPE)] += np.array([6.0, -2.0])
    conf = schemas.column_to_numpy(keypoints, "keypoints_conf", np.float64)
    conf[0, ia.ARM_LANDMARKS["left"][1]] = 0.0
    keypoints = set_column(set_column(keypoints, "keypoints_2d", kp.reshape(n, 66).astype(np.float32)),
                           "keypoints_conf", conf.astype(np.float32))
    moved = ia.elbow_circle_best_px(aligned, keypoints, joints)
    own = ia.image_agreement(aligned, keypoints, hands, make_detections(n), body_model).arm_px[:, :, 1]
    assert np.isnan(moved[0, 0]) and np.isnan(own[0, 0])
    assert np.all(moved[1:] <= own[1:] + 1e-6) and np.all(moved[1:] < own[1:])


def test_metric_ignores_unseen_keypoints_and_fallback_hands(body_model):
    aligned, hands, truth = _truth_table(body_model, n=6)
    keypoints = make_keypoints(truth, conf=0.3)                          # below the 0.5 threshold
    aligned = set_column(aligned, "left_hand_source", ["body_fallback"] * 6)
    joints = ia.table_joints(aligned, body_model)
    for s in SIDES:
        hands = set_column(hands, f"{s}_keypoints_2d", _hand_landmarks(joints, s).reshape(6, 42).astype(np.float32))
    agreement = ia.image_agreement(aligned, keypoints, hands, make_detections(6), body_model)
    assert np.isnan(agreement.arm_pose_px).all() and np.isnan(agreement.arm_px[..., :2]).all()
    # The wrist is scored against the hand estimator's wrist landmark, which these frames have.
    assert agreement.wrist_on_hand.all()
    np.testing.assert_allclose(agreement.arm_px[..., 2], 0.0, atol=2e-3)
    assert not agreement.hand_used[:, 0].any() and agreement.hand_used[:, 1].all()
    q = ia.quality_columns(agreement)
    assert q["left_hand_image_error_px"] is None
    assert q["left_arm_image_error_px"] == pytest.approx(0.0, abs=2e-3)
    assert q["right_hand_image_error_px"] == pytest.approx(0.0, abs=2e-3)


def test_metric_and_supervision_leave_out_keypoints_outside_the_frame(body_model):
    """A keypoint outside the frame (MediaPipe's guess for a joint the frame cuts off) is neither scored nor fitted
    by default, however confident; with in_image_only=False / refine.off_image_keypoints it is, as before."""
    aligned, hands, truth = _truth_table(body_model, n=6)
    keypoints = make_keypoints(truth)
    n = aligned.num_rows
    kp = schemas.column_to_numpy(keypoints, "keypoints_2d", np.float64)
    left_wrist = ix.SUPERVISED_MEDIAPIPE[4]
    width = keypoints.column("image_width").to_numpy()
    kp[:3, left_wrist, 0] = width[:3] + 30.0              # 3 frames: the left wrist guessed right of the frame
    keypoints = set_column(keypoints, "keypoints_2d", kp.reshape(n, 66).astype(np.float32))
    det = make_detections(n)
    inside = ia.image_agreement(aligned, keypoints, hands, det, body_model)
    assert np.isnan(inside.arm_pose_px[:3, 0, 2]).all() and np.isfinite(inside.arm_pose_px[3:, 0, 2]).all()
    assert np.isfinite(inside.arm_pose_px[:, 1]).all()   # the other side and joints are still scored
    scored = ia.image_agreement(aligned, keypoints, hands, det, body_model, in_image_only=False)
    assert (scored.arm_pose_px[:3, 0, 2] > 30.0).all()
    np.testing.assert_array_equal(scored.arm_pose_px[3:], inside.arm_pose_px[3:])
    # The hand landmark's wrist is in the frame: the wrist is scored against it either way.
    np.testing.assert_array_equal(scored.arm_px[:, 0, 2], inside.arm_px[:, 0, 2])

    cam = schemas.column_to_numpy(aligned, "camera_weak_perspective", np.float64)
    valid = np.ones(n, bool)
    _, conf = rf.supervision(keypoints, valid, cam, 0.3)
    assert (conf[:3, 4] == 0).all() and (conf[3:, 4] > 0).all() and (conf[:, [0, 1, 2, 3, 5]] > 0).all()
    _, conf_all = rf.supervision(keypoints, valid, cam, 0.3, off_image=True)
    assert (conf_all > 0).all()
    # The option reaches both fits that use these targets: refine's and the smoother's image pass.
    from tamaththul3d.operators.smooth import SmoothConfig, SmoothSettings
    config = rf.RefineConfig(off_image_keypoints=True)
    assert rf.RefineSettings.from_config(config).off_image_keypoints
    assert SmoothSettings.from_config(SmoothConfig(), refine=config).off_image_keypoints
    assert not rf.RefineSettings.from_config(rf.RefineConfig()).off_image_keypoints



@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_procrustes_2d_recovers_a_similarity(dtype):
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 16, 2)).astype(dtype)
    angle = rng.uniform(-math.pi, math.pi, 50)
    rot = np.stack([np.stack([np.cos(angle), -np.sin(angle)], -1), np.stack([np.sin(angle), np.cos(angle)], -1)], -2)
    dst = rng.uniform(0.5, 3, (50, 1, 1)) * np.einsum("nij,nkj->nki", rot, src) + rng.normal(size=(50, 1, 2))
    np.testing.assert_allclose(ia.procrustes_2d(src, dst.astype(dtype)), dst, atol=1e-4 if dtype == np.float32 else 1e-9)


def _moving_hand(n: int, rng: np.random.Generator, speed: float) -> np.ndarray:
    """(n, 21, 2) px: a 100 px hand drifting and turning slowly in the image (speed: turns per second at 30 fps)."""
    shape = rng.normal(size=(21, 2)) * 40.0
    shape[0], shape[9] = 0.0, (100.0, 0.0)                               # wrist -> middle knuckle: 100 px
    t = np.arange(n) / 30.0
    angle = 2 * np.pi * speed * t
    rot = np.stack([np.stack([np.cos(angle), -np.sin(angle)], -1), np.stack([np.sin(angle), np.cos(angle)], -1)], -2)
    drift = np.stack([300 + 40 * np.sin(2 * np.pi * 0.5 * t), 200 + 30 * t], -1)
    return np.einsum("nij,kj->nki", rot, shape) + drift[:, None]


def test_landmark_noise_recovers_white_noise_and_its_error_floor():
    rng = np.random.default_rng(4)
    n, sigma_px = 400, 3.0
    truth = _moving_hand(n, rng, speed=0.2)
    noisy = truth + rng.normal(size=truth.shape) * sigma_px
    detected = rng.uniform(size=n) > 0.1
    out = ia.landmark_noise(np.where(detected[:, None, None], noisy, np.nan), detected)
    # The median hand size is ~100 px: sigma in hand sizes ~0.03, at every difference order (white noise).
    for key in ("sigma_k2", "sigma", "sigma_k4"):
        assert out[key] == pytest.approx(sigma_px / 100.0, rel=0.12), (key, out)
    # A noise-free avatar (the truth) is noise_only_error from the landmarks on average.
    size = np.linalg.norm(noisy[detected, 9] - noisy[detected, 0], axis=-1)
    measured = np.linalg.norm(truth - noisy, axis=-1)[detected].mean() / np.median(size)
    assert out["noise_only_error"] == pytest.approx(measured, rel=0.12)


def test_landmark_noise_tells_fast_motion_from_noise():
    """Without noise, fast motion alone: the estimate falls with the difference order (motion cancels in higher
    differences); too few windows: None."""
    rng = np.random.default_rng(5)
    truth = _moving_hand(300, rng, speed=1.5)
    out = ia.landmark_noise(truth, np.ones(300, bool))
    assert out["sigma_k2"] > 1.5 * out["sigma"] > 2.0 * out["sigma_k4"] > 0
    assert ia.landmark_noise(truth[:10], np.ones(10, bool))["sigma"] is None
    assert ia.landmark_noise(truth, np.zeros(300, bool)) == {"sigma_k2": None, "sigma": None, "sigma_k4": None,
                                                             "noise_only_error": None}


@pytest.mark.parametrize("camera", ["perspective", "weak_perspective"])
def test_reach_deficit_is_the_joint_distance_from_the_ray_beyond_the_bone(camera, camera_table):
    """A bone's far end projected through the camera is always within reach (deficit <= 0); a joint put at a known
    distance D from a pixel's ray falls short of it by exactly D - L; a target that is not finite gives NaN."""
    rng = np.random.default_rng(11)
    n = 200
    focal = np.repeat(rng.uniform(400.0, 1500.0, (n, 1)), 2, axis=1)
    principal = rng.uniform(200.0, 800.0, (n, 2))
    weak = np.concatenate((rng.uniform(300.0, 900.0, (n, 1)), principal), axis=1)
    table = camera_table(weak, focal, principal, np.ones(n))

    def to_px(points):
        if camera == "perspective":
            return focal * points[:, :2] / points[:, 2:] + principal
        return weak[:, :1] * points[:, :2] + weak[:, 1:]

    anchors = np.concatenate((rng.uniform(-0.4, 0.4, (n, 2)), rng.uniform(0.6, 3.0, (n, 1))), axis=1)
    lengths = rng.uniform(0.1, 0.4, n)
    directions = rng.normal(size=(n, 3))
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    reached = ia.reach_deficit_m(anchors, lengths, to_px(anchors + lengths[:, None] * directions), table, camera)
    assert np.all(reached <= 1e-6)

    # A ray through a point P of the image, the joint at distance D from it, perpendicular to it.
    points = np.concatenate((rng.uniform(-0.5, 0.5, (n, 2)), rng.uniform(0.6, 3.0, (n, 1))), axis=1)
    ray = points / np.linalg.norm(points, axis=-1, keepdims=True) if camera == "perspective" \
        else np.tile([0.0, 0.0, 1.0], (n, 1))
    across = np.cross(ray, rng.normal(size=(n, 3)))
    across /= np.linalg.norm(across, axis=-1, keepdims=True)
    gaps = rng.uniform(0.0, 0.3, n)
    short = ia.reach_deficit_m(points + gaps[:, None] * across, lengths, to_px(points), table, camera)
    np.testing.assert_allclose(short, gaps - lengths, atol=2e-5)

    missing = to_px(points)
    missing[::3] = np.nan
    assert np.isnan(ia.reach_deficit_m(anchors, lengths, missing, table, camera)[::3]).all()
    with pytest.raises(ValueError, match="camera model"):
        ia.reach_deficit_m(anchors, lengths, to_px(points), table, "fisheye")


def test_reach_summary_splits_the_frames_out_of_reach():
    """Deficits of 0.1 and 0.05 m on a 0.3 m upper arm, two reachable frames and one not judged: the counts, the
    deficits' percentiles, and each error's mean over its own frames (scaled)."""
    deficit = np.array([0.1, -0.2, 0.05, -0.01, np.nan])
    upper_arm = np.full(5, 0.3)
    errors = {"avatar": np.array([50.0, 10.0, 30.0, np.nan, 99.0]), "detector": np.array([1.0, 2.0, 3.0, 4.0, 5.0])}
    out = ia.reach_summary(deficit, upper_arm, errors, scale=0.5)
    assert out["frames"] == 4 and out["short_frames"] == 2
    np.testing.assert_allclose(out["deficit_mm_p50_p90"], [75.0, 95.0])
    np.testing.assert_allclose(out["deficit_upper_arm_percent_p50_p90"], [25.0, 31.7], atol=0.05)
    assert out["avatar"] == {"short": 20.0, "reachable": 5.0}          # the NaN frame is not judged
    assert out["detector"] == {"short": 1.0, "reachable": 1.5}
    none = ia.reach_summary(np.full(3, -1.0), np.ones(3), {"avatar": np.ones(3)})
    assert none["short_frames"] == 0 and none["deficit_mm_p50_p90"] is None and none["avatar"]["short"] is None


def _random_arms(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    """n arms in front of a camera: shoulder (n, 3) m, upper arm and forearm lengths (n,) m, elbow and wrist (n, 3)."""
    shoulder = np.concatenate((rng.uniform(-0.3, 0.3, (n, 2)), rng.uniform(0.7, 2.5, (n, 1))), axis=1)
    upper, fore = rng.uniform(0.2, 0.35, n), rng.uniform(0.18, 0.3, n)
    d1, d2 = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    elbow = shoulder + upper[:, None] * d1 / np.linalg.norm(d1, axis=-1, keepdims=True)
    wrist = elbow + fore[:, None] * d2 / np.linalg.norm(d2, axis=-1, keepdims=True)
    return shoulder, upper, fore, elbow, wrist


def test_elbow_circle_keeps_both_bone_lengths_and_holds_the_elbow():
    """Every sample of the swivel circle is an upper arm from the shoulder and a forearm from the wrist; the arm's
    own elbow lies on it (within the samples' spacing); a wrist out of reach shrinks it to one axis point."""
    rng = np.random.default_rng(21)
    shoulder, upper, fore, elbow, wrist = _random_arms(rng, 300)
    samples = 720
    circle = ia.elbow_circle_m(shoulder, upper, wrist, fore, np.linspace(0.0, 2 * math.pi, samples, endpoint=False))
    assert circle.shape == (300, samples, 3)
    np.testing.assert_allclose(np.linalg.norm(circle - shoulder[:, None], axis=-1),
                               np.broadcast_to(upper[:, None], (300, samples)), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(circle - wrist[:, None], axis=-1),
                               np.broadcast_to(fore[:, None], (300, samples)), atol=1e-9)
    nearest = np.linalg.norm(circle - elbow[:, None], axis=-1).min(axis=1)
    assert np.all(nearest <= upper * math.pi / samples + 1e-9)

    far = shoulder + (upper + fore + 0.1)[:, None] * np.array([0.0, 1.0, 0.0])
    collapsed = ia.elbow_circle_m(shoulder, upper, far, fore, np.linspace(0.0, 6.0, 7))
    np.testing.assert_allclose(collapsed, np.broadcast_to(collapsed[:, :1], collapsed.shape), atol=1e-12)
    np.testing.assert_allclose(collapsed[:, 0], shoulder + upper[:, None] * np.array([0.0, 1.0, 0.0]), atol=1e-12)
    assert np.isnan(ia.elbow_circle_m(shoulder[:1], upper[:1], shoulder[:1], fore[:1], [0.0])).all()


@pytest.mark.parametrize("camera", ["perspective", "weak_perspective"])
def test_best_elbow_on_circle_matches_a_per_frame_search(camera, camera_table):
    """The least image distance of a swivelled elbow from a target, against a per-frame scipy search over the swivel
    angle (the elbow rotated about the shoulder -> wrist axis); 0 for the arm's own projected elbow; never more than
    the arm's own elbow's distance; NaN for a missing target."""
    from scipy.optimize import minimize_scalar
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(22)
    n = 40
    shoulder, upper, fore, elbow, wrist = _random_arms(rng, n)
    focal = np.repeat(rng.uniform(400.0, 1500.0, (n, 1)), 2, axis=1)
    principal = rng.uniform(200.0, 800.0, (n, 2))
    weak = np.concatenate((rng.uniform(300.0, 900.0, (n, 1)), principal), axis=1)
    table = camera_table(weak, focal, principal, np.ones(n))
    weak_t, focal_t, principal_t = (a.astype(np.float64) for a in ia.table_camera(table))

    def to_px(points, frames=slice(None)):
        if camera == "perspective":
            return focal_t[frames] * points[:, :2] / points[:, 2:] + principal_t[frames]
        return weak_t[frames, :1] * points[:, :2] + weak_t[frames, 1:]

    own = to_px(elbow)
    assert np.all(ia.best_elbow_on_circle_px(shoulder, upper, wrist, fore, own, table, camera) < 0.05)

    targets = own + rng.normal(0.0, 40.0, (n, 2))
    best = ia.best_elbow_on_circle_px(shoulder, upper, wrist, fore, targets, table, camera)
    assert np.all(best <= np.linalg.norm(own - targets, axis=-1) + 1e-9)
    for t in range(n):
        axis = (wrist[t] - shoulder[t]) / np.linalg.norm(wrist[t] - shoulder[t])

        def distance(angle, t=t, axis=axis):
            swivelled = shoulder[t] + Rotation.from_rotvec(angle * axis).apply(elbow[t] - shoulder[t])
            return float(np.linalg.norm(to_px(swivelled[None], [t])[0] - targets[t]))

        grid = np.linspace(-math.pi, math.pi, 73)
        start = grid[np.argmin([distance(a) for a in grid])]
        found = minimize_scalar(distance, bounds=(start - 0.1, start + 0.1), method="bounded",
                                options={"xatol": 1e-8}).fun
        assert found - 1e-6 <= best[t] <= found + 0.01, (t, best[t], found)

    targets[::4] = np.nan
    assert np.isnan(ia.best_elbow_on_circle_px(shoulder, upper, wrist, fore, targets, table, camera)[::4]).all()


# ---- the hands' rotation from their 2D landmarks ------------------------------------------------------------------

@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_hand_rotation_fit_round_trip(dtype):
    """Known hand shape, rotation and weak-perspective camera -> 2D landmarks -> fit from a rotation 20 deg off."""
    g = torch.Generator().manual_seed(0)
    n = 40
    x = torch.randn(n, 21, 3, generator=g, dtype=torch.float64) * 0.04
    x[:, 0] = 0
    truth = rotvec_to_rotmat(torch.randn(n, 3, generator=g, dtype=torch.float64))
    s = torch.rand(n, generator=g, dtype=torch.float64) * 2000 + 500
    t = torch.randn(n, 2, generator=g, dtype=torch.float64) * 100 + 300
    u = s[:, None, None] * (x @ truth.transpose(-1, -2))[..., :2] + t[:, None]
    init = rotvec_to_rotmat(torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
                            * math.radians(20)) @ truth
    rot, rms = fit_hand_rotation_2d(u.to(dtype), x.to(dtype), init.to(dtype), sigma_rot=1e6)
    assert rot.dtype == dtype
    err = geodesic_distance(rot.double(), truth)
    assert float(err.max()) < (1e-4 if dtype == torch.float32 else 1e-9)
    assert float(rms.max()) < 1e-4


def test_hand_rotation_fit_keeps_the_prior_where_the_image_cannot_tell():
    """A planar hand seen face-on: tilting it about the image x axis changes its projection only at second order,
    so the fitted rotation stays near the prior rotation instead of jumping to the mirrored (depth-flipped) one."""
    g = torch.Generator().manual_seed(1)
    n = 20
    x = torch.randn(n, 21, 3, generator=g, dtype=torch.float64) * 0.04
    x[..., 2] = 0.0
    truth = torch.eye(3, dtype=torch.float64).expand(n, 3, 3)
    u = 1000.0 * x[..., :2] + 200.0
    tilt = rotvec_to_rotmat(torch.tensor([[0.3, 0.0, 0.0]], dtype=torch.float64)).expand(n, 3, 3)
    rot, _ = fit_hand_rotation_2d(u, x, tilt @ truth)
    # The depth flip (tilt -0.3) projects the same; the fit stays on the prior's side.
    about_x = torch.atan2(rot[:, 2, 1], rot[:, 2, 2])
    assert bool((about_x > 0).all()), about_x


# ---- refinement over shoulders and elbows with hand targets ------------------------------------------------------

def _perturbed_case(body_model, n=40, seed=3, elbow_noise=0.25):
    body, hands, truth = make_case(body_model, n=n, seed=seed, shoulder_noise=0.15)
    rng = np.random.default_rng(seed + 100)
    bp = schemas.column_to_numpy(body, "body_pose", np.float64)
    bp[:, [17, 18]] += rng.normal(0, elbow_noise, (n, 2, 3))
    body = set_column(body, "body_pose", bp.reshape(n, 63).astype(np.float32))
    # The hand estimator's 2D wrist and knuckles: the true SMPL-X joints projected.
    joints = _truth_joints(truth, body_model)
    for s in SIDES:
        hands = set_column(hands, f"{s}_keypoints_2d", _hand_landmarks(joints, s).reshape(n, 42).astype(np.float32))
    aligned = run_operator(al.AlignOperator, body_model, {"body": body, "hands": hands},
                           align={"forearm_twist_limit_deg": 180.0})  # the case's forearms as they are
    return aligned, hands, truth


def _arm_error_mm(table, truth, dims=slice(0, 3)) -> float:
    """Mean elbow and wrist error, mm; dims=slice(0, 2): in the image plane only (x, y: what 2D targets see)."""
    diff = table_arm_points(table, truth)[:, 2:, dims] - true_arm_points(truth)[:, 2:, dims]
    return float(np.linalg.norm(diff, axis=-1).mean() * 1000)


@pytest.mark.parametrize("method", al.FOREARM_METHODS)
def test_shoulders_elbows_refinement_recovers_the_arm_and_keeps_the_wrist(body_model, method):
    aligned, hands, truth = _perturbed_case(body_model)
    keypoints = make_keypoints(truth, noise_px=0.5)
    out = {joints: run_operator(rf.RefineOperator, body_model,
                                {"aligned": aligned, "keypoints": keypoints, "hands": hands},
                                refine={"joints": joints, "iterations": 200, "weight_reg": 0.05},
                                align={"forearm": method, "forearm_twist_limit_deg": 180.0})
           for joints in rf.REFINE_JOINTS}
    before = _arm_error_mm(aligned, truth)
    after = {k: _arm_error_mm(v, truth) for k, v in out.items()}
    xy_before = _arm_error_mm(aligned, truth, slice(0, 2))
    xy_after = {k: _arm_error_mm(v, truth, slice(0, 2)) for k, v in out.items()}
    # Elbows are wrong too: only the option that frees them recovers the arm in the image plane; depth is not
    # observable in 2D, so in 3D the gain is smaller (the regulariser holds depth near the estimate). Both forearm
    # methods only turn the forearm about its axis in the re-solve, so the fitted elbows survive in both.
    assert xy_after["shoulders_elbows"] < 0.25 * xy_before, (xy_before, xy_after)
    assert xy_after["shoulders_elbows"] < 0.7 * xy_after["shoulders"], (xy_before, xy_after)
    assert after["shoulders_elbows"] < 0.75 * after["shoulders"] < 0.75 * before, (before, after)
    for joints, table in out.items():
        err = geodesic_distance(torch.from_numpy(aligned_wrist_glob(table)), torch.from_numpy(truth["target"]))
        assert float(err.max()) < 1e-5, joints
        twist = np.stack([table.column(f"{s}_wrist_twist_rad").to_numpy() for s in SIDES], 1)
        if method == "swing_twist":
            assert np.abs(twist).max() < 1e-4, joints
        # Hand poses are the hand estimator's, untouched.
        np.testing.assert_array_equal(schemas.column_to_numpy(table, "right_hand_pose"),
                                      schemas.column_to_numpy(aligned, "right_hand_pose"))
    changed = np.flatnonzero(np.abs(schemas.column_to_numpy(out["shoulders_elbows"], "body_pose")
                                    - schemas.column_to_numpy(aligned, "body_pose")).max(axis=(0, 2)) > 1e-6) + 1
    assert set(changed) <= {16, 17, 18, 19, 20, 21}


def test_hand_targets_alone_place_the_wrist(body_model):
    """No pose keypoints at all: the hand estimator's wrist and knuckles still pull the wrist onto the hand."""
    aligned, hands, truth = _perturbed_case(body_model, n=30, seed=5)
    keypoints = make_keypoints(truth, conf=0.0)
    out = run_operator(rf.RefineOperator, body_model, {"aligned": aligned, "keypoints": keypoints, "hands": hands},
                       refine={"joints": "shoulders_elbows", "iterations": 200})
    wrist_err = lambda t: np.linalg.norm(table_arm_points(t, truth)[:, 4:] - true_arm_points(truth)[:, 4:],
                                         axis=-1).mean() * 1000
    assert wrist_err(out) < 0.3 * wrist_err(aligned), (wrist_err(aligned), wrist_err(out))
    # Without the hand table the option has nothing to fit and keeps the pose.
    same = run_operator(rf.RefineOperator, body_model, {"aligned": aligned, "keypoints": keypoints},
                        refine={"joints": "shoulders_elbows"})
    # (up to the float32 rounding of the closed-form forearm re-solve, which runs in any case)
    np.testing.assert_allclose(schemas.column_to_numpy(same, "body_pose"),
                               schemas.column_to_numpy(aligned, "body_pose"), atol=1e-5)


# ---- the smoother's image-consistency pass ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def synthetic_chain(body_model):
    """A small synthetic shard (2 videos x 60 frames) through align and refine, with its 2D evidence."""
    import pyarrow as pa
    from tamaththul3d.synthetic import generate_corpus
    from tamaththul3d.synthetic.observations import observe

    corpus = generate_corpus(3, 2, (60, 60))
    obs = [observe(seq, body_model, 3) for _, seq in corpus]
    tables = {k: pa.concat_tables([o[k] for o in obs]) for k in obs[0]}
    aligned = run_operator(al.AlignOperator, body_model, {"body": tables["body"], "hands": tables["hands"]})
    refined = run_operator(rf.RefineOperator, body_model, {"aligned": aligned, "keypoints": tables["keypoints"],
                                                          "hands": tables["hands"]})
    return tables, refined


def test_image_pass_keeps_the_image_fit_and_the_wrists(body_model, synthetic_chain):
    from tamaththul3d.operators import metrics as m
    from tamaththul3d.operators import smooth as sm

    tables, refined = synthetic_chain
    # The image evidence is exactly where the refined arms project (what the refinement fitted), so whatever the
    # smoother moves away from the refined arms is image error the pass must take back.
    n = refined.num_rows
    uv = ia.project_points(ia.table_joints(refined, body_model), refined)
    kp2d = schemas.column_to_numpy(tables["keypoints"], "keypoints_2d", np.float64)
    conf = schemas.column_to_numpy(tables["keypoints"], "keypoints_conf", np.float64)
    for side in SIDES:
        kp2d[:, list(ia.ARM_LANDMARKS[side])] = uv[:, list(ia.ARM_JOINTS[side])]
        conf[:, list(ia.ARM_LANDMARKS[side])] = 0.9
    kp = set_column(set_column(tables["keypoints"], "keypoints_2d", kp2d.reshape(n, 66).astype(np.float32)),
                    "keypoints_conf", conf.astype(np.float32))
    hands, det = tables["hands"], tables["detections"]
    base = {"refined": refined, "detections": det}
    # The pose keypoints only (refine.joints = shoulders, the paper's): the pass keeps the smoothed wrists.
    knuckles = {"refine": {"joints": "shoulders"}}
    plain = run_operator(sm.SmoothOperator, body_model, base, **knuckles)
    # The arm pass alone (the finger pass, which also reads the hands, has a test of its own below).
    passed = run_operator(sm.SmoothOperator, body_model, {**base, "keypoints": kp, "hands": hands},
                          smooth={"finger_pass": False}, **knuckles)
    looser = run_operator(sm.SmoothOperator, body_model, {**base, "keypoints": kp, "hands": hands},
                          smooth={"image_pass_temporal_scale": 0.01, "finger_pass": False}, **knuckles)
    # Elbows and wrists: the shoulders' positions follow the smoothed spine and translation, which the pass keeps.
    err = {name: np.nanmean(ia.image_agreement(t, kp, hands, det, body_model).arm_pose_px[:, :, 1:])
           for name, t in (("refined", refined), ("plain", plain), ("passed", passed), ("looser", looser))}
    # The pass starts from the smoothed shoulders' positions (torso and translation stay the smoother's), so it
    # cannot take all of it back; the weaker its temporal terms, the closer it comes.
    assert err["refined"] < 1e-3 and err["passed"] < 0.99 * err["plain"] and err["looser"] < 0.9 * err["plain"], err
    # The wrists carry the same smoothed global rotations with and without the pass, with no twist.
    np.testing.assert_allclose(aligned_wrist_glob(passed), aligned_wrist_glob(plain), atol=1e-5)
    twist = np.stack([passed.column(f"{s}_wrist_twist_rad").to_numpy() for s in SIDES], 1)
    assert np.abs(twist).max() < 1e-4
    # Only the arm chain moves.
    changed = np.flatnonzero(np.abs(schemas.column_to_numpy(passed, "body_pose")
                                    - schemas.column_to_numpy(plain, "body_pose")).max(axis=(0, 2)) > 1e-6) + 1
    assert set(changed) <= {16, 17, 18, 19, 20, 21} and {16, 18} <= set(changed)
    for name in ("global_orient", "transl", "left_hand_pose", "betas"):
        np.testing.assert_array_equal(schemas.column_to_numpy(passed, name), schemas.column_to_numpy(plain, name))
    # Still smooth: third-difference jitter of all joints far below the refined table's.
    seq = m.sequence_ids(passed.column("video_id").to_numpy(zero_copy_only=False),
                         passed.column("segment_id").to_numpy())
    jit = {name: m.jitter(ia.table_joints(t, body_model), seq, 30.0)["mm_per_frame3"]
           for name, t in (("refined", refined), ("passed", passed))}
    assert jit["passed"] < 0.2 * jit["refined"], jit
    # Switched off, it is the plain smoother exactly.
    off = run_operator(sm.SmoothOperator, body_model, {**base, "keypoints": kp, "hands": hands},
                       smooth={"image_pass": False, "finger_pass": False}, **knuckles)
    np.testing.assert_array_equal(schemas.column_to_numpy(off, "body_pose"), schemas.column_to_numpy(plain, "body_pose"))

def test_image_pass_with_the_hand_landmarks_turns_the_wrists_onto_them(body_model, synthetic_chain):
    """refine.joints = arms (the default): the pass also turns each wrist's global rotation to the hand estimator's
    16 landmarks, so the smoothed hands land back where the refined ones were seen; the forearms carry the turned
    wrists exactly (zero twist) and the fingers stay the smoother's."""
    from tamaththul3d.operators import smooth as sm

    tables, refined = synthetic_chain
    n = refined.num_rows
    uv = ia.project_points(ia.table_joints(refined, body_model), refined)
    kp2d = schemas.column_to_numpy(tables["keypoints"], "keypoints_2d", np.float64)
    conf = schemas.column_to_numpy(tables["keypoints"], "keypoints_conf", np.float64)
    hands = tables["hands"]
    for side in SIDES:
        kp2d[:, list(ia.ARM_LANDMARKS[side])] = uv[:, list(ia.ARM_JOINTS[side])]
        conf[:, list(ia.ARM_LANDMARKS[side])] = 0.9
        lm = schemas.column_to_numpy(hands, f"{side}_keypoints_2d", np.float64).reshape(n, 21, 2)
        lm[:, list(ix.MANO_FROM_MEDIAPIPE)] = uv[:, list(ix.HAND_JOINTS[side])]
        hands = set_column(hands, f"{side}_keypoints_2d", lm.reshape(n, 42).astype(np.float32))
    kp = set_column(set_column(tables["keypoints"], "keypoints_2d", kp2d.reshape(n, 66).astype(np.float32)),
                    "keypoints_conf", conf.astype(np.float32))
    det = tables["detections"]
    base = {"refined": refined, "detections": det}
    plain = run_operator(sm.SmoothOperator, body_model, base)
    arms_only = {"finger_pass": False}
    passed = run_operator(sm.SmoothOperator, body_model, {**base, "keypoints": kp, "hands": hands}, smooth=arms_only)
    err = {name: np.nanmean(ia.image_agreement(t, kp, hands, det, body_model).hand_px)
           for name, t in (("refined", refined), ("plain", plain), ("passed", passed))}
    # The fingers stay the smoother's (their share of the error remains); the wrist turn takes back the rest.
    knuckles = run_operator(sm.SmoothOperator, body_model, {**base, "keypoints": kp, "hands": hands},
                            refine={"joints": "shoulders_elbows"}, smooth=arms_only)
    err["knuckles"] = np.nanmean(ia.image_agreement(knuckles, kp, hands, det, body_model).hand_px)
    assert err["refined"] < 1e-3 and err["passed"] < 0.8 * err["plain"], err
    assert err["passed"] < 0.9 * err["knuckles"], err
    # The wrists turned (the knuckle-target pass keeps them), the forearms carry them without twist.
    assert not np.allclose(aligned_wrist_glob(passed), aligned_wrist_glob(plain), atol=1e-3)
    twist = np.stack([passed.column(f"{s}_wrist_twist_rad").to_numpy() for s in SIDES], 1)
    assert np.abs(twist).max() < 1e-4
    for name in ("global_orient", "transl", "left_hand_pose", "right_hand_pose", "betas"):
        np.testing.assert_array_equal(schemas.column_to_numpy(passed, name), schemas.column_to_numpy(plain, name))
    # The finger pass (smooth.finger_pass, default on) then re-fits the fingers to the landmarks. With the synthetic
    # hand estimator's own landmarks (the true hand, projected, + 2 px; its rotations carry 7 degrees of noise)
    # the 2D Procrustes-aligned (articulation) error falls; only the finger rotations move, and the arms, wrists
    # and body are exactly the arm pass's.
    own = tables["hands"]
    passed = run_operator(sm.SmoothOperator, body_model, {**base, "keypoints": kp, "hands": own}, smooth=arms_only)
    fingers = run_operator(sm.SmoothOperator, body_model, {**base, "keypoints": kp, "hands": own})
    agree = {name: ia.image_agreement(t, kp, own, det, body_model) for name, t in (("passed", passed),
                                                                                    ("fingers", fingers))}
    procrustes = {name: np.nanmean(a.hand_pa_sizes) for name, a in agree.items()}
    assert procrustes["fingers"] < 0.985 * procrustes["passed"], procrustes            # measured: -3 %
    for name in ("global_orient", "body_pose", "transl", "betas"):
        np.testing.assert_array_equal(schemas.column_to_numpy(fingers, name), schemas.column_to_numpy(passed, name))
    assert not np.allclose(schemas.column_to_numpy(fingers, "right_hand_pose"),
                           schemas.column_to_numpy(passed, "right_hand_pose"), atol=1e-3)


# ---- unseen legs --------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("unseen_legs", ["keep", "rest"])
def test_lower_body_observed_flag_and_declared_rest_legs(body_model, unseen_legs):
    body, hands, truth = make_case(body_model, n=6, seed=7)
    keypoints = make_keypoints(truth)
    conf = schemas.column_to_numpy(keypoints, "keypoints_conf", np.float64)
    kp = schemas.column_to_numpy(keypoints, "keypoints_2d", np.float64)
    seen = np.array([True, True, False, True, False, False])
    kp[:, list(al.LEG_LANDMARKS)] = 100.0
    conf[:, list(al.LEG_LANDMARKS)] = 0.9
    conf[[2, 4], 27] = 0.2                                               # a left ankle not seen
    kp[5, 26, 1] = keypoints.column("image_height").to_numpy()[5] + 40.0  # a right knee below the frame
    keypoints = set_column(set_column(keypoints, "keypoints_conf", conf.astype(np.float32)), "keypoints_2d",
                           kp.reshape(6, 66).astype(np.float32))
    out = run_operator(al.AlignOperator, body_model, {"body": body, "hands": hands, "keypoints": keypoints},
                       align={"unseen_legs": unseen_legs})
    np.testing.assert_array_equal(out.column("lower_body_observed").to_numpy(zero_copy_only=False), seen)
    legs_in = schemas.column_to_numpy(body, "body_pose")[:, list(al.LEG_BODY_POSE_ROWS)]
    legs_out = schemas.column_to_numpy(out, "body_pose")[:, list(al.LEG_BODY_POSE_ROWS)]
    np.testing.assert_array_equal(legs_out[seen], legs_in[seen])
    if unseen_legs == "rest":
        assert (legs_out[~seen] == 0).all()
    else:
        np.testing.assert_array_equal(legs_out[~seen], legs_in[~seen])
    # Without keypoints nothing says the legs were seen.
    alone = run_operator(al.AlignOperator, body_model, {"body": body, "hands": hands})
    assert not alone.column("lower_body_observed").to_numpy(zero_copy_only=False).any()


def test_wrist_scored_on_the_hand_landmark_where_found_else_on_the_pose_wrist(body_model):
    aligned, hands, truth = _truth_table(body_model, n=6)
    n = aligned.num_rows
    joints = ia.table_joints(aligned, body_model)
    keypoints = make_keypoints(truth)
    kp = schemas.column_to_numpy(keypoints, "keypoints_2d", np.float64)
    kp[:, ia.ARM_LANDMARKS["left"][2], 0] += 7.0                        # the pose wrist 7 px right
    keypoints = set_column(keypoints, "keypoints_2d", kp.reshape(n, 66).astype(np.float32))
    lm = _hand_landmarks(joints, "left")
    lm[..., 1] += 2.0                                                   # the hand landmarks 2 px down
    lm[4:] = np.nan                                                     # the hand not found on 2 frames
    hands = set_column(hands, "left_keypoints_2d", lm.reshape(n, 42).astype(np.float32))
    hands = set_column(hands, "left_present", [True] * 4 + [False] * 2)
    agreement = ia.image_agreement(aligned, keypoints, hands, make_detections(n), body_model)
    np.testing.assert_array_equal(agreement.wrist_on_hand[:, 0], [True] * 4 + [False] * 2)
    np.testing.assert_allclose(agreement.arm_px[:4, 0, 2], 2.0, atol=2e-3)
    np.testing.assert_allclose(agreement.arm_px[4:, 0, 2], 7.0, atol=2e-3)
    np.testing.assert_allclose(agreement.arm_pose_px[:, 0, 2], 7.0, atol=2e-3)
    summary = ia.summarise(agreement)
    assert summary["left"]["wrist_on_hand_frames"] == 4
    assert summary["left"]["arm_pose"]["wrist"]["px"] == pytest.approx(7.0, abs=2e-3)


def test_smoothing_bound_takes_the_larger_allowance():
    assert ia.smoothing_bound(10.0, 4.0) == pytest.approx(15.0)            # refine + 1.25 sigma
    assert ia.smoothing_bound(10.0, 0.1) == pytest.approx(12.0)            # 1.1 refine + 1 px
    assert ia.smoothing_bound(10.0, None) == pytest.approx(12.0)
    assert ia.smoothing_bound(None, 3.0) is None
    summary = {s: {"arm": {j: {"px": 10.0} for j in ia.ARM_NAMES}, "hand_px": 5.0} for s in SIDES}
    moved = {s: {"arm": {j: {"px": 14.0} for j in ia.ARM_NAMES}, "hand_px": 5.0} for s in SIDES}
    noise = {s: {g: 4.0 for g in ia.BOUND_GROUPS} for s in SIDES}
    assert ia.smoothing_within_bound(summary, moved, noise)["all_within"]
    noise["right"]["elbow"] = 1.0
    verdict = ia.smoothing_within_bound(summary, moved, noise)
    assert not verdict["all_within"] and verdict["right"]["elbow"]["within"] is False


def test_detection_noise_recovers_white_noise_per_coordinate(body_model):
    """Seeded white noise of known sigma on smooth tracks: detection_noise_px measures it per joint group."""
    rng = np.random.default_rng(5)
    aligned, hands, truth = _truth_table(body_model, n=6)
    n = 200
    keypoints = make_keypoints(truth)
    keypoints = pa.concat_tables([keypoints] * 34).slice(0, n)
    keypoints = set_column(keypoints, "timestamp_s", np.arange(n) / 30.0)
    kp = schemas.column_to_numpy(keypoints, "keypoints_2d", np.float64)
    t = np.arange(n)[:, None, None] / 30.0
    sigma = {"pose": 1.5, "hand": 0.8}
    kp = 200.0 + 30.0 * np.sin(t + np.arange(33)[None, :, None]) + rng.normal(0, sigma["pose"], kp.shape)
    keypoints = set_column(keypoints, "keypoints_2d", kp.reshape(n, 66).astype(np.float64))
    hands = pa.concat_tables([hands] * 34).slice(0, n)
    for s in SIDES:
        lm = 300.0 + 40.0 * np.sin(2 * t + np.arange(21)[None, :, None]) + rng.normal(0, sigma["hand"], (n, 21, 2))
        hands = set_column(hands, f"{s}_keypoints_2d", lm.reshape(n, 42).astype(np.float64))
        hands = set_column(hands, f"{s}_present", [True] * n)
    noise = ia.detection_noise_px(keypoints, hands)
    for s in SIDES:
        for group in ("shoulder", "elbow"):
            assert noise[s][group] == pytest.approx(sigma["pose"], rel=0.15)
        for group in ("wrist", "hand"):
            assert noise[s][group] == pytest.approx(sigma["hand"], rel=0.15)
