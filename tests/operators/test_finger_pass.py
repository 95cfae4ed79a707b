"""operators.fit.finger_pass: the smoother's finger image pass (Jacobians, the banded Gauss-Newton solve, the
landmark noise estimate) against finite differences, the dense Whittaker solution and synthetic ground truth."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tamaththul3d.kinematics.rotations import (
    rotmat_to_rotvec,
    rotvec_to_rotmat,
    so3_right_jacobian,
)
from tamaththul3d.operators.fit import temporal as tp
from tamaththul3d.operators.fit import noise as fn
from tamaththul3d.operators.fit import finger_pass as sf
from tamaththul3d.operators.fit.camera import pixel_jacobian, project

CAMERAS = ("perspective", "weak_perspective")


def hand_rest(n: int) -> torch.Tensor:
    """(n, 21, 3) m: a flat hand along +x (16 MANO joints, then the five tips), wrist at the origin."""
    rest = np.zeros((21, 3))
    for f in range(5):
        base = np.array([0.09, (f - 2) * 0.02, 0.0])
        rest[1 + 3 * f], rest[2 + 3 * f], rest[3 + 3 * f] = base, base + [0.04, 0, 0], base + [0.065, 0, 0]
        rest[16 + f] = base + [0.085, 0, 0]
    return torch.from_numpy(np.broadcast_to(rest, (n, 21, 3)).copy())


def scene(n: int, seed: int = 0):
    """A moving hand seen by a 800 px pinhole 0.5 m away (or the weak camera of the same scale)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 30.0
    truth = torch.from_numpy(0.4 * np.sin(2 * np.pi * 1.2 * t)[:, None, None] * rng.normal(size=(1, 15, 3))
                             + 0.3 * rng.normal(size=(1, 15, 3)))
    wrist_glob = rotvec_to_rotmat(torch.from_numpy(np.stack([0.3 * np.sin(t), 0.2 * np.cos(t), 0.1 * t], -1)))
    wrist_pos = torch.from_numpy(np.stack([0.1 * np.sin(t), 0.05 * np.cos(t), 0.5 + 0.0 * t], -1))
    focal = torch.full((n, 2), 800.0, dtype=torch.float64)
    principal = torch.full((n, 2), 320.0, dtype=torch.float64)
    cam = torch.tensor([[1600.0, 320.0, 320.0]], dtype=torch.float64).expand(n, 3)
    return rng, truth, wrist_glob, wrist_pos, focal, principal, cam


def test_right_jacobian_against_finite_differences():
    rng = np.random.default_rng(1)
    v = torch.from_numpy(rng.normal(size=(6, 3)) * 1.1)
    v[0] = 0.0
    v[1] = 1e-5
    jac = so3_right_jacobian(v)
    eps = 1e-6
    for i in range(3):
        d = torch.zeros(3, dtype=torch.float64)
        d[i] = eps
        base = rotvec_to_rotmat(v).transpose(-1, -2)
        numeric = (rotmat_to_rotvec(base @ rotvec_to_rotmat(v + d)) - rotmat_to_rotvec(base @ rotvec_to_rotmat(v - d)))
        np.testing.assert_allclose((numeric / (2 * eps)).numpy(), jac[..., i].numpy(), atol=1e-8)
    np.testing.assert_allclose(jac[0].numpy(), np.eye(3), atol=1e-15)


@pytest.mark.parametrize("camera", CAMERAS)
def test_finger_jacobians_against_finite_differences(camera):
    n = 7
    rng, truth, wrist_glob, wrist_pos, focal, principal, cam = scene(n)
    theta = truth + torch.from_numpy(rng.normal(size=(n, 15, 3)) * 0.2)
    rest = hand_rest(n)
    glob, points = sf.hand_points(theta, wrist_glob, wrist_pos, rest)
    jac = sf.finger_jacobians(theta, glob, points, pixel_jacobian(points, cam, focal, camera))
    eps = 1e-6
    for f in range(5):
        for j in range(2):                                     # the fitted MCP and PIP joints
            for c in range(3):
                d = torch.zeros_like(theta)
                d[:, 3 * f + j, c] = eps
                up = project(sf.hand_points(theta + d, wrist_glob, wrist_pos, rest)[1], cam, focal, principal, camera)
                down = project(sf.hand_points(theta - d, wrist_glob, wrist_pos, rest)[1], cam, focal, principal,
                               camera)
                numeric = ((up - down) / (2 * eps))[:, list(sf.FINGER_POINTS[f])].reshape(n, 4)
                np.testing.assert_allclose(jac[:, f, :, 3 * j + c].numpy(), numeric.numpy(), rtol=1e-6, atol=1e-4)


@pytest.mark.parametrize("timed", (False, True))
def test_without_landmarks_the_pass_is_the_whittaker_smoother_of_the_estimates(timed):
    """No image term: the objective is quadratic, so Gauss-Newton must land on the exact banded Whittaker solution
    of the estimates (information weights, the same motion prior) in a few steps (the damping's bias shrinks
    geometrically). timed: the differences at real frame times as the smoother's (`smooth.difference_stencils`):
    the segments at 25 and 60 fps, with two dropped frames in the first."""
    n = 60
    rng, truth, wrist_glob, wrist_pos, focal, principal, cam = scene(n, seed=2)
    est = truth + torch.from_numpy(rng.normal(size=(n, 15, 3)) * math.radians(7))
    est_w = rng.uniform(0.2, 1.0, n)
    est_w[20:25] = 0.0                                         # a gap, filled from both sides
    noise = np.full(n, math.radians(5.0))
    seg = np.repeat([0, 1], [35, 25])
    mu = np.array([0.0, 4.0, 20.0]) / math.radians(7.0) ** 2
    times = np.r_[np.delete(np.arange(37), [10, 11]) / 25.0, 2.0 + np.arange(25) / 60.0]
    stencils = tp.difference_stencils(times) if timed else None
    landmarks = np.zeros((n, 21, 2))
    weights = np.zeros(n)
    weights[0] = 1e-300                                        # "has landmarks" but no information: pass runs
    landmarks[0] = project(sf.hand_points(est[:1], wrist_glob[:1], wrist_pos[:1], hand_rest(1))[1], cam[:1],
                           focal[:1], principal[:1], "perspective").numpy()[0]
    out = sf.finger_image_pass(est.clone(), est, est_w, noise, wrist_glob, wrist_pos, hand_rest(n), landmarks,
                               weights, np.full(n, 0.05), seg, mu, cam, focal, principal, iterations=8,
                               stencils=stencils)
    fitted = list(sf.FITTED)
    expected = tp.whittaker_smooth(est[:, fitted].reshape(n, 30).numpy(), est_w / noise ** 2 + sf.RIDGE, seg, mu,
                                   stencils=stencils)
    np.testing.assert_allclose(out[:, fitted].reshape(n, 30).numpy(), expected, atol=1e-9)
    # The DIP joints (they move only the fingertip, which the avatar does not have) keep their start.
    dip = [j for j in range(15) if j not in fitted]
    np.testing.assert_array_equal(out[:, dip].numpy(), est[:, dip].numpy())


@pytest.mark.parametrize("camera", CAMERAS)
def test_round_trip_the_pass_recovers_the_hand_the_image_shows(camera):
    """Known articulation -> landmarks (2 % of the hand's size of noise) and per-frame estimates (7 degrees of
    noise) -> pass from the estimates: the 2D error against the TRUE landmarks falls below the landmark noise and
    the rotation error below the estimates'; the objective falls."""
    n = 90
    rng, truth, wrist_glob, wrist_pos, focal, principal, cam = scene(n, seed=3)
    rest = hand_rest(n)
    clean = project(sf.hand_points(truth, wrist_glob, wrist_pos, rest)[1], cam, focal, principal, camera).numpy()
    size = np.linalg.norm(clean[:, 4] - clean[:, 0], axis=-1)
    landmarks = clean + rng.normal(size=clean.shape) * 0.02 * size[:, None, None]
    weights = np.ones(n)
    weights[40:46] = 0.0                                       # a hole in the landmarks
    est = truth + torch.from_numpy(rng.normal(size=(n, 15, 3)) * math.radians(7))
    est_w = np.ones(n)
    est_noise = np.full(n, math.radians(7))
    noise = fn.landmark_noise_hand_sizes(landmarks, weights > 0, np.zeros(n))
    seg = np.zeros(n, np.int64)
    mu = np.array([0.0, 4.0, 20.0]) / math.radians(7.0) ** 2
    args = (est, est_w, est_noise, wrist_glob, wrist_pos, rest, landmarks, weights, noise, seg, mu, cam, focal,
            principal, camera)
    out = sf.finger_image_pass(est.clone(), *args)

    def error_2d(theta):
        uv = project(sf.hand_points(theta, wrist_glob, wrist_pos, rest)[1], cam, focal, principal, camera).numpy()
        fingers = [p for f in sf.FINGER_POINTS for p in f]
        return (np.linalg.norm(uv - clean, axis=-1)[:, fingers] / size[:, None]).mean()

    assert error_2d(out) < 0.5 * error_2d(est)
    assert error_2d(out) < 0.02
    # The rotations that move a landmark (MCP and PIP joints) recover better than the estimates.
    seen = list(sf.FITTED)
    assert (out - truth)[:, seen].abs().mean() < 0.6 * (est - truth)[:, seen].abs().mean()
    assert sf.finger_pass_cost(out, *args) < 0.5 * sf.finger_pass_cost(est, *args)
    # float32 inputs give the same result.
    out32 = sf.finger_image_pass(est.float(), est.float(), est_w, est_noise, wrist_glob.float(), wrist_pos.float(),
                                 rest.float(), landmarks.astype(np.float32), weights, noise, seg, mu, cam.float(),
                                 focal.float(), principal.float(), camera)
    np.testing.assert_allclose(out32.numpy(), out.numpy(), atol=1e-4)


def test_landmark_noise_estimate_recovers_known_noise_and_clips():
    rng = np.random.default_rng(4)
    n = 200
    t = np.arange(n) / 30.0
    size = 80.0
    hand = rng.normal(size=(1, 21, 2)) * 0.5 * size + 0.1 * size * np.sin(2 * np.pi * 0.5 * t)[:, None, None]
    hand[:, 4] = hand[:, 0] + [size, 0.0]                      # hand size 80 px (wrist -> middle knuckle)
    sigma = 0.02
    noisy = hand + rng.normal(size=hand.shape) * sigma * size
    det = np.ones(n, bool)
    got = fn.landmark_noise_hand_sizes(noisy, det, np.zeros(n))
    # The landmarks' own noise per coordinate (their image positions: no wrist noise counted in).
    assert got[0] == pytest.approx(sigma, rel=0.15)
    assert fn.landmark_noise_hand_sizes(hand, det, np.zeros(n))[0] == fn.SIGMA_2D_FLOOR
    very_noisy = hand + rng.normal(size=hand.shape) * 0.5 * size
    assert fn.landmark_noise_hand_sizes(very_noisy, det, np.zeros(n))[0] == fn.SIGMA_2D
    few = np.zeros(n, bool)
    few[:6] = True                                             # 3 windows: too few to measure
    assert fn.landmark_noise_hand_sizes(noisy, few, np.zeros(n))[0] == fn.SIGMA_2D
    # One estimate per video.
    vids = np.repeat([0, 1], n // 2)
    mixed = np.concatenate([noisy[: n // 2], hand[n // 2:] + rng.normal(size=hand[n // 2:].shape) * 0.04 * size])
    per_video = fn.landmark_noise_hand_sizes(mixed, det, vids)
    assert per_video[0] == pytest.approx(0.02, rel=0.2)
    assert per_video[-1] == pytest.approx(0.04, rel=0.2)
