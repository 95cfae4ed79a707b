"""Issue 9: the embedded hand's wrist rotation AND finger articulation fitted to its 2D landmarks
(operators/backends/hand_image_fit.py `fit_hand_pose_2d`), under a weak camera per hand and under the run's
pinhole: known hand -> projections -> fit from a perturbed lift -> the landmarks recovered."""
from __future__ import annotations

import pytest
import torch
from tamaththul3d.kinematics.rotations import geodesic_distance, rotmat_to_rotvec, rotvec_to_rotmat
from tamaththul3d.operators.backends import hand_ik as hk
from tamaththul3d.operators.backends import hand_image_fit as hf


def _hand(body_model, n=8, seed=0):
    skeleton = hk.hand_skeleton(body_model, "right")
    g = torch.Generator().manual_seed(seed)
    pose = torch.randn(n, 15, 3, generator=g, dtype=torch.float64) * 0.3
    orient = torch.randn(n, 3, generator=g, dtype=torch.float64) * 0.5
    return skeleton, pose, orient, hk.hand_keypoints_fk(orient, pose, skeleton), g


def _image(points, camera):
    n = len(points)
    if camera == "weak":
        return points[..., :2] * 2000.0 + 300.0, {}
    focal = torch.full((n,), 600.0, dtype=torch.float64)
    centre = torch.tensor([[320.0, 240.0]], dtype=torch.float64).expand(n, 2)
    q = points + torch.tensor([0.05, 0.02, 0.3], dtype=torch.float64)   # 0.3 m from the camera: a selfie hand
    return focal[:, None, None] * q[..., :2] / q[..., 2:] + centre[:, None], {"focal": focal, "principal": centre}


@pytest.mark.parametrize("camera", ["weak", "pinhole"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_hand_pose_fit_recovers_the_landmarks(body_model, camera, dtype):
    skeleton, pose, orient, points, g = _hand(body_model)
    uv, cam = _image(points, camera)
    start_pose = pose + torch.randn(pose.shape, generator=g, dtype=torch.float64) * 0.15
    start_rot = rotvec_to_rotmat(orient + torch.randn(orient.shape, generator=g, dtype=torch.float64) * 0.1)
    args = (uv.to(dtype), start_rot.to(dtype), start_pose.to(dtype), skeleton.rest_joints, hk.HAND21_PARENTS,
            hk.MEDIAPIPE_FROM_HAND21)
    _, _, before = hf.fit_hand_pose_2d(*args, iterations=0, **cam)
    rot, fitted, after = hf.fit_hand_pose_2d(*args, sigma_rot=1e3, sigma_finger=1e3, iterations=30, **cam)
    assert rot.dtype == dtype and fitted.dtype == dtype and fitted.shape == pose.shape
    assert float(after.max()) < (2e-3 if dtype == torch.float32 else 1e-3), (before, after)
    assert float(before.min()) > 0.03
    # The fitted hand, drawn again, is the seen one (rotations may differ where the image cannot tell).
    again, _ = _image(hk.hand_keypoints_fk(rotmat_to_rotvec(rot.double()), fitted.double(), skeleton), camera)
    assert float((again - uv).norm(dim=-1).max()) < 0.05 * float((uv[:, 9] - uv[:, 0]).norm(dim=-1).min())


def test_hand_pose_fit_keeps_the_lift_where_the_image_agrees(body_model):
    """Landmarks drawn from the lift itself: the fit leaves the lift as it is (no drift from the prior)."""
    skeleton, pose, orient, points, _ = _hand(body_model, seed=1)
    uv, _ = _image(points, "weak")
    rot, fitted, rms = hf.fit_hand_pose_2d(uv, rotvec_to_rotmat(orient), pose, skeleton.rest_joints,
                                           hk.HAND21_PARENTS, hk.MEDIAPIPE_FROM_HAND21)
    assert float(geodesic_distance(rot, rotvec_to_rotmat(orient)).max()) < 1e-6
    assert float(geodesic_distance(rotvec_to_rotmat(fitted), rotvec_to_rotmat(pose)).max()) < 1e-6
    assert float(rms.max()) < 1e-6


def test_hand_pose_fit_prior_holds_what_the_image_does_not_show(body_model):
    """Image noise of 0.1 hand sizes: with the default priors the fingers stay within a few degrees of a correct
    lift, while free fingers (a negligible prior) chase the noise."""
    skeleton, pose, orient, points, g = _hand(body_model, n=16, seed=2)
    uv, _ = _image(points, "weak")
    size = (uv[:, 9] - uv[:, 0]).norm(dim=-1)
    noisy = uv + torch.randn(uv.shape, generator=g, dtype=torch.float64) * 0.1 * size[:, None, None]
    args = (noisy, rotvec_to_rotmat(orient), pose, skeleton.rest_joints, hk.HAND21_PARENTS, hk.MEDIAPIPE_FROM_HAND21)
    _, held, _ = hf.fit_hand_pose_2d(*args)
    _, free, _ = hf.fit_hand_pose_2d(*args, sigma_finger=1e3, sigma_rot=1e3)
    err = lambda p: float(geodesic_distance(rotvec_to_rotmat(p), rotvec_to_rotmat(pose)).mean())
    assert err(held) < 0.5 * err(free), (err(held), err(free))
