"""Embedded body backend (closed-form IK): properties on synthetic landmarks made by the body model's own FK."""
from __future__ import annotations

import math
import pickle

import numpy as np
import pyarrow as pa
import pytest
import torch

from tamaththul3d import schemas
from tamaththul3d.kinematics.rotations import frame_from, geodesic_distance, rotvec_between, rotvec_to_rotmat
from tamaththul3d.operators.backends.body_ik import image_consistent_landmarks, lift_world_landmarks
from tamaththul3d.operators.backends.body_shape import (SHAPE_BETA_LIMIT, SHAPE_BONES, fit_betas_to_bone_lengths,
                                                        observed_bone_lengths)
from tamaththul3d.operators.backends.pose_landmarks import MP
from tamaththul3d.operators.fit.camera import fit_weak_perspective
from tamaththul3d.operators.base import FrameBatch
from tamaththul3d.operators.body import EMBEDDED_BETAS_STD, BodyOperator
from tamaththul3d.operators.keypoints import frame_key_columns
from tamaththul3d.workflow.config import Config

#: MediaPipe landmark -> the SMPL-X joint that plays its part in the synthetic data.
LANDMARK_JOINTS = dict(l_shoulder=16, r_shoulder=17, l_elbow=18, r_elbow=19, l_wrist=20, r_wrist=21, l_index=25,
                       r_index=40, l_pinky=31, r_pinky=46, l_hip=1, r_hip=2, l_knee=4, r_knee=5, l_ankle=7, r_ankle=8,
                       l_eye=23, r_eye=24)
BONES = ((16, 18), (18, 20), (17, 19), (19, 21), (1, 4), (4, 7), (2, 5), (5, 8))


def unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True)


def angle_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.rad2deg(torch.atan2(torch.linalg.cross(unit(a), unit(b)).norm(dim=-1), (unit(a) * unit(b)).sum(-1)))


def synthetic_pose(T: int, seed: int, dtype=torch.float64, torso_at_rest: bool = False):
    """Random SMPL-X poses around 'facing the camera, upright', with large arm motion. torso_at_rest: spine and
    collars at rest (then hips + shoulders determine the pelvis and the whole torso exactly)."""
    g = torch.Generator().manual_seed(seed)
    global_orient = torch.tensor([math.pi, 0.0, 0.0], dtype=dtype) + 0.4 * torch.randn(T, 3, generator=g, dtype=dtype)
    body_pose = 0.25 * torch.randn(T, 21, 3, generator=g, dtype=dtype)
    if torso_at_rest:
        body_pose[:, [2, 5, 8, 12, 13]] = 0.0  # joints 3, 6, 9 (spine) and 13, 14 (collars)
    for j in (16, 17, 18, 19):
        body_pose[:, j - 1] = 0.9 * torch.randn(T, 3, generator=g, dtype=dtype)
    return global_orient, body_pose.reshape(T, 63)


def landmarks_from_fk(body_model, global_orient, body_pose, transl=None):
    """MediaPipe-like world landmarks (T, 33, 3) from the model's own FK (ears on the head frame)."""
    rest = body_model.rest_joints(torch.zeros(10, dtype=global_orient.dtype))
    full = body_model.full_pose_rotmats(global_orient, body_pose)
    glob, joints = body_model.joints_forward(full, rest, transl)
    T = joints.shape[0]
    world = torch.zeros(T, 33, 3, dtype=joints.dtype)
    for name, j in LANDMARK_JOINTS.items():
        world[:, MP[name]] = joints[:, j]
    for name, x in (("l_ear", 0.07), ("r_ear", -0.07)):
        world[:, MP[name]] = joints[:, 15] + (glob[:, 15] @ torch.tensor([x, 0.05, 0.0], dtype=joints.dtype))
    world[:, 0] = joints[:, 15] + (glob[:, 15] @ torch.tensor([0.0, 0.0, 0.1], dtype=joints.dtype))
    return world, glob, joints, rest


def forward_lifted(body_model, rel_rotmats, rest):
    full = body_model.full_pose_rotmats(torch.zeros(rel_rotmats.shape[0], 3, dtype=rest.dtype),
                                        torch.zeros(rel_rotmats.shape[0], 63, dtype=rest.dtype)).clone()
    full[:, :22] = rel_rotmats
    return body_model.joints_forward(full, rest)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_ik_recovers_bone_directions_wrist_and_head_exactly(body_model, dtype):
    global_orient, body_pose = synthetic_pose(300, seed=0, dtype=dtype)
    world, glob, joints, rest = landmarks_from_fk(body_model, global_orient, body_pose)
    lifted = lift_world_landmarks(world, torch.ones(300, 33, dtype=dtype), rest)
    glob2, joints2 = forward_lifted(body_model, lifted["rel_rotmats"], rest)
    tol = 1e-4 if dtype == torch.float64 else 0.05
    for a, b in BONES:  # every bone the IK aligns points where the landmarks say, whatever its length
        assert angle_deg(joints[:, b] - joints[:, a], joints2[:, b] - joints2[:, a]).max() < tol, (a, b)
    # Hands seen: the wrist's GLOBAL rotation equals the target exactly (forearm alignment), and the head's.
    for j in (20, 21, 15):
        assert torch.rad2deg(geodesic_distance(glob[:, j], glob2[:, j])).max() < (1e-6 if dtype == torch.float64
                                                                                   else 0.05), j
    assert lifted["hand_seen"].all()
    # The lifted global rotations agree with FK of the lifted local rotations.
    torch.testing.assert_close(lifted["glob_rotmats"][:, :22], glob2[:, :22], atol=1e-4, rtol=0)


def test_ik_unseen_parts_fall_back_to_rest_and_minimal_twist(body_model):
    global_orient, body_pose = synthetic_pose(50, seed=1)
    world, glob, joints, rest = landmarks_from_fk(body_model, global_orient, body_pose)
    vis = torch.ones(50, 33, dtype=torch.float64)
    vis[:, [MP["l_hip"], MP["r_hip"], MP["l_knee"], MP["r_knee"], MP["l_ankle"], MP["r_ankle"]]] = 0.1
    vis[:, [MP["r_index"], MP["r_pinky"]]] = 0.2   # right hand points unseen
    vis[:, MP["l_ear"]] = 0.0                      # head unseen
    lifted = lift_world_landmarks(world, vis, rest)
    rel = lifted["rel_rotmats"]
    eye = torch.eye(3, dtype=torch.float64)
    for j in (1, 2, 4, 5, 7, 8, 10, 11, 12, 15, 13, 14, 21):  # legs, neck/head, collars, right wrist at rest
        torch.testing.assert_close(rel[:, j], eye.expand(50, 3, 3), atol=1e-9, rtol=0)
    assert lifted["hand_seen"][:, 0].all() and not lifted["hand_seen"][:, 1].any()
    _, joints2 = forward_lifted(body_model, rel, rest)
    for a, b in ((16, 18), (18, 20), (17, 19), (19, 21)):  # the arm directions are still exact
        assert angle_deg(joints[:, b] - joints[:, a], joints2[:, b] - joints2[:, a]).max() < 1e-4
    # Without hips the pelvis's left-right axis is the shoulder line.
    shoulder_line = joints2[:, 16] - joints2[:, 17]
    observed = world[:, MP["l_shoulder"]] - world[:, MP["r_shoulder"]]
    assert angle_deg(shoulder_line, observed).max() < 1e-4


def test_facing_the_camera_is_180_degrees_about_x(body_model):
    rest = body_model.rest_joints(torch.zeros(10, dtype=torch.float64))
    facing = torch.tensor([[math.pi, 0.0, 0.0]], dtype=torch.float64)
    world, *_ = landmarks_from_fk(body_model, facing, torch.zeros(1, 63, dtype=torch.float64))
    # In camera axes: the subject's left is +x (image right), up is -y, forward (towards the camera) is -z.
    assert world[0, MP["l_shoulder"], 0] > world[0, MP["r_shoulder"], 0]
    assert world[0, MP["l_shoulder"], 1] < world[0, MP["l_hip"], 1]
    lifted = lift_world_landmarks(world, torch.ones(1, 33, dtype=torch.float64), rest)
    expected = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    assert torch.rad2deg(geodesic_distance(lifted["glob_rotmats"][0, 0], expected)) < 1e-6
    # A rest pose observed gives a rest pose back (no spurious twists).
    torch.testing.assert_close(lifted["rel_rotmats"][0, 1:], torch.eye(3, dtype=torch.float64).expand(21, 3, 3),
                               atol=1e-7, rtol=0)


def test_kernels():
    g = torch.Generator().manual_seed(3)
    a, b = torch.randn(100, 3, generator=g, dtype=torch.float64), torch.randn(100, 3, generator=g, dtype=torch.float64)
    b[0] = -a[0]  # antiparallel
    b[1] = 2 * a[1]  # parallel
    R = rotvec_to_rotmat(rotvec_between(a, b))
    torch.testing.assert_close((R @ unit(a)[..., None])[..., 0], unit(b), atol=1e-9, rtol=0)
    F = frame_from(a[2:], b[2:])  # (not parallel)
    torch.testing.assert_close(F.transpose(-1, -2) @ F, torch.eye(3, dtype=torch.float64).expand(98, 3, 3),
                               atol=1e-9, rtol=0)
    assert torch.allclose(torch.linalg.det(F), torch.ones(98, dtype=torch.float64))
    torch.testing.assert_close(F[..., 0], unit(a[2:]))


def test_weak_perspective_fit_is_exact_on_projected_points():
    g = torch.Generator().manual_seed(4)
    points = torch.randn(20, 8, 3, generator=g, dtype=torch.float64) * 0.3
    s = torch.rand(20, generator=g, dtype=torch.float64) * 400 + 100
    t = torch.randn(20, 2, generator=g, dtype=torch.float64) * 100 + 300
    pixels = s[:, None, None] * points[..., :2] + t[:, None]
    weights = torch.rand(20, 8, generator=g, dtype=torch.float64)
    weights[:, 0] = 0.0
    pixels[:, 0] = float("nan")  # unweighted NaN pixels are ignored
    s2, tx, ty = fit_weak_perspective(points, pixels, weights)
    torch.testing.assert_close(s2, s)
    torch.testing.assert_close(torch.stack([tx, ty], -1), t)
    s3, *_ = fit_weak_perspective(points, pixels, torch.zeros(20, 8, dtype=torch.float64))
    assert torch.isnan(s3).all()


def keypoints_table(frames: FrameBatch, kp2d, conf, world, detected) -> pa.Table:
    return schemas.build_table("keypoints", {**frame_key_columns(frames), "pose_detected": detected,
                                             "keypoints_2d": kp2d, "keypoints_conf": conf, "world_landmarks": world})


def detections_table(frames: FrameBatch) -> pa.Table:
    n = len(frames)
    nan4 = np.full((n, 4), np.nan, np.float32)
    return schemas.build_table("detections", {
        **frame_key_columns(frames), "person_box": nan4, "person_score": np.zeros(n, np.float32),
        "track_id": np.full(n, -1, np.int32), "left_hand_box": nan4, "left_hand_score": np.zeros(n, np.float32),
        "right_hand_box": nan4, "right_hand_score": np.zeros(n, np.float32)})


def test_operator_end_to_end_camera_and_invalid_frames(body_model, standin_model_dir):
    """Synthetic signer 2.5 m in front of a 640x480 camera (torso at rest, so the IK reproduces every joint): the
    operator's camera reprojects the lifted joints onto the 2D landmarks, its transl puts the subject at the nominal
    depth, undetected frames get the rest pose."""
    T, W, H = 12, 640, 480
    global_orient, body_pose = synthetic_pose(T, seed=5, torso_at_rest=True)
    transl = torch.tensor([0.1, -0.05, 2.5], dtype=torch.float64).expand(T, 3)
    world_cam, glob, joints, rest = landmarks_from_fk(body_model, global_orient, body_pose, transl)
    from tamaththul3d.operators.fit.camera import focal_from_fov
    # The nominal pinhole of the run: focal from [body] fov_deg (a phone camera by default).
    f, cx, cy = focal_from_fov(W, H, Config().body.fov_deg), W / 2, H / 2
    s_true = f / 2.5
    kp2d = s_true * world_cam[..., :2] + torch.tensor([cx, cy], dtype=torch.float64)  # weak perspective at 2.5 m
    world = world_cam - (world_cam[:, MP["l_hip"]] + world_cam[:, MP["r_hip"]])[:, None] / 2  # hip-centred
    detected = np.ones(T, bool)
    detected[[3, 7]] = False
    idx = np.arange(T, dtype=np.int32)
    frames = FrameBatch("synthetic_signer", idx, idx / 30.0, np.zeros((T, 1, 1, 3), np.uint8), W, H)
    kp = keypoints_table(frames, kp2d.numpy(), np.ones((T, 33)), world.numpy(), detected)
    # The landmarks are a weak-perspective image: the test names that camera (the default is the pinhole).
    cfg = Config().replace(body_model={"path": str(standin_model_dir), "allow_standin": False},
                           body={"camera": "weak_perspective"})
    op = BodyOperator.from_run_config(cfg)
    table = op({"keypoints": kp, "detections": detections_table(frames)}, frames)
    assert table.num_rows == T
    valid = table.column("body_valid").to_numpy(zero_copy_only=False)
    np.testing.assert_array_equal(valid, detected)
    go = schemas.column_to_numpy(table, "global_orient", np.float64)
    bp = schemas.column_to_numpy(table, "body_pose", np.float64).reshape(T, 63)
    assert (go[~detected] == 0).all() and (bp[~detected] == 0).all()
    assert (table.column("body_score").to_numpy()[~detected] == 0).all()
    # The lifted body, with the table's camera, projects onto the landmarks (weak perspective is exact here).
    cam = schemas.column_to_numpy(table, "camera_weak_perspective", np.float64)
    tr = schemas.column_to_numpy(table, "transl", np.float64)
    full = body_model.full_pose_rotmats(torch.from_numpy(go), torch.from_numpy(bp))
    _, lifted_joints = body_model.joints_forward(full, rest, torch.from_numpy(tr))
    u = cam[:, None, :1] * lifted_joints[..., :2].numpy() + cam[:, None, 1:]
    for j, m in ((16, "l_shoulder"), (17, "r_shoulder"), (20, "l_wrist"), (21, "r_wrist")):
        err = np.linalg.norm(u[detected, j] - kp2d[detected, MP[m]].numpy(), axis=-1)
        assert err.max() < 0.01, (j, err.max())  # px
    np.testing.assert_allclose(cam[detected, 0], s_true, rtol=0.02)
    np.testing.assert_allclose(tr[detected, 2], 2.5, rtol=0.02)
    np.testing.assert_allclose(cam[:, 1:], [[cx, cy]] * T)
    np.testing.assert_allclose(schemas.column_to_numpy(table, "camera_focal_px"), f)
    assert (schemas.column_to_numpy(table, "left_hand_pose") == 0).all()  # zeros = the model's mean hand
    assert schemas.provenance(table)["body"]["body_model"].startswith("standin")
    assert pickle.loads(pickle.dumps(op)).backend._heavy_model is None
    # The embedded backend declares its shape uncertainty; `[body] betas_std` overrides it.
    np.testing.assert_array_equal(table.column("betas_std").to_numpy(), EMBEDDED_BETAS_STD)
    override = BodyOperator.from_run_config(cfg.replace(body={"camera": "weak_perspective", "betas_std": 0.3}))
    np.testing.assert_allclose(override({"keypoints": kp, "detections": detections_table(frames)}, frames)
                               .column("betas_std").to_numpy(), 0.3)


def test_allow_standin_false_without_model_is_an_error(tmp_path):
    cfg = Config().replace(body_model={"path": str(tmp_path / "nothing_here"), "allow_standin": False})
    op = BodyOperator.from_run_config(cfg)
    with pytest.raises(FileNotFoundError):
        op.ensure_setup()


def _bone_lengths(rest: torch.Tensor) -> torch.Tensor:
    """(..., K) lengths of the SHAPE_BONES of rest joints (..., 55, 3)."""
    return torch.stack([(rest[..., a, :] - rest[..., b, :]).norm(dim=-1) for a, b, _, _ in SHAPE_BONES], dim=-1)


def test_shape_fit_reproduces_observed_bone_lengths(body_model):
    """Bone lengths of a shaped model -> betas whose skeleton has those lengths (betas themselves are not
    identifiable from 5 lengths: several directions lengthen an arm); unobserved bones are left out; the prior
    keeps the unobservable directions at 0; the clamp holds for impossible lengths; any batch shape."""
    jt = torch.tensor(body_model.J_template)
    jsd = torch.tensor(body_model.J_shapedirs[..., :10])
    g = torch.Generator().manual_seed(3)
    true_betas = 1.2 * torch.randn(6, 10, generator=g, dtype=torch.float64)
    true_betas[:, 5:] = 0.0  # a shape within the span of the first five directions
    target = _bone_lengths(body_model.rest_joints(true_betas))
    betas = fit_betas_to_bone_lengths(target, jt, jsd)
    assert betas.shape == (6, 10)
    fitted = _bone_lengths(body_model.rest_joints(betas))
    assert (fitted - target).abs().max() < 3e-3, (fitted - target).abs().max()  # m; the prior costs < 3 mm
    # Unobserved bones (NaN) do not count; a whole NaN row gives the mean shape.
    partial = target.clone()
    partial[:, 3:] = float("nan")
    betas_partial = fit_betas_to_bone_lengths(partial, jt, jsd)
    assert (_bone_lengths(body_model.rest_joints(betas_partial))[:, :3] - target[:, :3]).abs().max() < 3e-3
    np.testing.assert_array_equal(fit_betas_to_bone_lengths(torch.full((5,), float("nan"), dtype=torch.float64),
                                                            jt, jsd).numpy(), 0.0)
    # The mean shape observed is the mean shape; absurd lengths (a 2 m upper arm) stay within the clamp.
    np.testing.assert_allclose(fit_betas_to_bone_lengths(_bone_lengths(jt), jt, jsd).numpy(), 0.0, atol=1e-12)
    absurd = fit_betas_to_bone_lengths(torch.tensor([0.37, 2.0, 2.0, 0.25, 0.25], dtype=torch.float64), jt, jsd)
    assert absurd.abs().max() <= SHAPE_BETA_LIMIT + 1e-12 and absurd.abs().max() == SHAPE_BETA_LIMIT


def test_observed_bone_lengths_mask_unseen_landmarks():
    world = torch.randn(4, 33, 3, dtype=torch.float64)
    vis = torch.ones(4, 33, dtype=torch.float64)
    vis[1, MP["l_wrist"]] = 0.2
    lengths = observed_bone_lengths(world, vis)
    assert lengths.shape == (4, len(SHAPE_BONES))
    unseen = [k for k, (_, _, a, b) in enumerate(SHAPE_BONES) if MP["l_wrist"] in (a, b)]
    assert torch.isnan(lengths[1, unseen]).all() and torch.isfinite(lengths[0]).all()
    torch.testing.assert_close(lengths[0, 0], (world[0, MP["l_shoulder"]] - world[0, MP["r_shoulder"]]).norm())


def test_operator_estimates_one_shape_per_video_from_its_frames(body_model, standin_model_dir):
    """A signer whose arms are shorter and shoulders narrower than the mean shape: the body table's betas give
    the model that signer's bone lengths, so the lifted joints reproduce the landmarks without any rescaling; the
    shape is one per video (running over its batches), and a new video starts from its own frames."""
    T, W, H = 16, 640, 480
    true_betas = torch.zeros(10, dtype=torch.float64)
    true_betas[[0, 3, 4]] = torch.tensor([-1.0, -1.5, -0.6], dtype=torch.float64)
    rest_true = body_model.rest_joints(true_betas)
    global_orient, body_pose = synthetic_pose(T, seed=11, torso_at_rest=True)
    glob, joints = body_model.joints_forward(body_model.full_pose_rotmats(global_orient, body_pose), rest_true)
    world = torch.zeros(T, 33, 3, dtype=torch.float64)
    for name, j in LANDMARK_JOINTS.items():
        world[:, MP[name]] = joints[:, j]
    world = world - (world[:, MP["l_hip"]] + world[:, MP["r_hip"]])[:, None] / 2
    kp2d = 256.0 * world[..., :2] + torch.tensor([W / 2, H / 2], dtype=torch.float64)
    conf = np.ones((T, 33))
    conf[:, [MP["l_ear"], MP["r_ear"], 0]] = 0.0  # no head points here: head at rest, not part of this test
    op = BodyOperator.from_run_config(Config().replace(
        body_model={"path": str(standin_model_dir), "allow_standin": False}, body={"camera": "weak_perspective"}))
    tables = []
    for video, half in (("a", slice(0, 8)), ("a", slice(8, 16)), ("b", slice(0, 8))):
        idx = np.arange(T, dtype=np.int32)[half]
        frames = FrameBatch(video, idx, idx / 30.0, np.zeros((len(idx), 1, 1, 3), np.uint8), W, H)
        kp = keypoints_table(frames, kp2d[half].numpy(), conf[half], world[half].numpy(), np.ones(len(idx), bool))
        tables.append(op({"keypoints": kp, "detections": detections_table(frames)}, frames))
    betas = [schemas.column_to_numpy(t, "betas", np.float64) for t in tables]
    for b in betas:
        assert (b == b[:1]).all()  # one shape per batch
    np.testing.assert_allclose(betas[2], betas[0], atol=1e-6)  # video b saw the same frames as a's first batch
    target = _bone_lengths(rest_true)
    for b in betas:
        assert (_bone_lengths(body_model.rest_joints(torch.from_numpy(b[0]))) - target).abs().max() < 3e-3
    # The lifted pose on the estimated shape puts the arm joints onto the landmarks (no scale, no rescaling).
    table = tables[1]
    rest = body_model.rest_joints(torch.from_numpy(betas[1][0]))
    go = torch.from_numpy(schemas.column_to_numpy(table, "global_orient", np.float64))
    bp = torch.from_numpy(schemas.column_to_numpy(table, "body_pose", np.float64).reshape(-1, 63))
    _, lifted = body_model.joints_forward(body_model.full_pose_rotmats(go, bp), rest)
    arms, marks = [16, 17, 18, 19, 20, 21], [MP[n] for n in ("l_shoulder", "r_shoulder", "l_elbow", "r_elbow",
                                                              "l_wrist", "r_wrist")]
    src, dst = lifted[:, arms] - lifted[:, arms[:2]].mean(1, keepdim=True), world[8:, marks]
    dst = dst - dst[:, :2].mean(1, keepdim=True)
    assert (src - dst).norm(dim=-1).mean() < 5e-3  # m


def test_image_consistent_landmarks_interpolate_towards_the_2d_landmarks():
    """Weight 0 keeps the world landmarks; weight 1 puts x, y where the 2D landmarks are, through the camera fitted
    from the world landmarks to them; depth never changes; exactly projected landmarks do not move at all."""
    g = torch.Generator().manual_seed(2)
    world = 0.3 * torch.randn(5, 33, 3, generator=g, dtype=torch.float64)
    vis = torch.ones(5, 33, dtype=torch.float64)
    exact = 400.0 * world[..., :2] + torch.tensor([320.0, 240.0], dtype=torch.float64)
    torch.testing.assert_close(image_consistent_landmarks(world, exact, vis, 1.0), world)
    noisy = exact + 8.0 * torch.randn(5, 33, 2, generator=g, dtype=torch.float64)
    noisy[0, 3] = float("nan")  # no 2D position: stays where it is
    torch.testing.assert_close(image_consistent_landmarks(world, noisy, vis, 0.0), world)
    moved = image_consistent_landmarks(world, noisy, vis, 1.0)
    torch.testing.assert_close(moved[..., 2], world[..., 2])
    torch.testing.assert_close(moved[0, 3], world[0, 3])
    marks = [11, 12, 13, 14, 15, 16, 23, 24]  # the CAMERA_PAIRS landmarks
    s, tx, ty = fit_weak_perspective(world[:, marks], noisy[:, marks], vis[:, marks])
    reprojected = s[:, None, None] * moved[..., :2] + torch.stack([tx, ty], -1)[:, None]
    ok = torch.isfinite(noisy).all(-1)
    torch.testing.assert_close(reprojected[ok], noisy[ok])
    half = image_consistent_landmarks(world, noisy, vis, 0.5)
    torch.testing.assert_close(half[ok], (world[ok] + moved[ok]) / 2)
