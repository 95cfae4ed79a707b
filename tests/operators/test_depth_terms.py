"""The fits' 3D evidence (operators/fit/depth_terms.py): ray targets under a changed focal length, the arm fit's
wrist, head and contact rows on synthetic ground truth, and the per-landmark in-frame weights of the hand
targets (operators/fit/evidence.py)."""
from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
import torch
from test_arm_fit import _scene, _targets, arm_weights

from tamaththul3d.kinematics.skeleton import R_WRIST
from tamaththul3d.operators.fit import arm_chain as ac
from tamaththul3d.operators.fit import arm_fit as af
from tamaththul3d.operators.fit import depth_terms as dt
from tamaththul3d.operators.fit import evidence as ev
from tamaththul3d.operators.fit import indices as ix
from tamaththul3d.operators.fit.finger_pass import finger_pass_cost

CENTRE = np.array([320.0, 240.0])


def test_ray_targets_follow_the_focal_length():
    """Under a focal k times the table's the point seen at the same pixel is (x, y, k z), and the row is the unit
    ray over s, s^2 = (k ray_std)^2 + (size_std z')^2."""
    p = torch.tensor([[0.1, -0.2, 0.8]], dtype=torch.float64)
    std = torch.tensor([0.01], dtype=torch.float64)
    target, row = dt.ray_targets(p, std, torch.tensor([500.0]), torch.tensor([750.0]), 0.05)
    k = 1.5
    np.testing.assert_allclose(target.numpy(), [[0.1, -0.2, 1.2]])
    s = np.sqrt((k * 0.01) ** 2 + (0.05 * 1.2) ** 2)
    np.testing.assert_allclose(row.numpy(), target.numpy() / np.linalg.norm(target.numpy()) / s)
    # The pixel of the target is the table's pixel at the new focal length.
    np.testing.assert_allclose(750.0 * target[0, :2] / target[0, 2], 500.0 * p[0, :2] / p[0, 2])
    missing, row_missing = dt.ray_targets(torch.full((1, 3), float("nan"), dtype=torch.float64), std,
                                          torch.tensor([500.0]), torch.tensor([500.0]), 0.05)
    assert torch.equal(row_missing, torch.zeros_like(row_missing)) and torch.isfinite(missing).all()


def _depth(n, hand=None, head=None, head_off=None, focal=600.0, std=0.005, contact=None):
    nan3 = np.full((n, 3), np.nan)
    return dt.DepthTargets(np.stack([nan3, nan3], 1) if hand is None else hand, np.full((n, 2), std),
                           nan3 if head is None else head, np.full(n, std),
                           np.zeros((n, 3)) if head_off is None else head_off, np.full(n, focal), 0.0, contact)


def _fit(params, rest, joints, pose_uv, hand_uv, focal, depth, hand_weight=0.9, **weights):
    n = len(rest)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a, np.float64))                 # noqa: E731
    z = params["transl"][:, 2]
    return af.fit_arm_chains(
        t(params["global_orient"]), t(params["body_pose"]), t(rest), t(params["transl"]), t(focal / z),
        t(np.tile(CENTRE, (n, 1))), t(np.full(n, focal)), "perspective", pose_uv, np.full((n, 6), 0.9), hand_uv,
        np.full((n, 2), hand_weight), ac.hand_offsets(joints), np.zeros(n, np.int64), np.array([focal]),
        arm_weights(**{"iterations": 30, "estimate_focal": False, **weights}), depth=depth)


def _wrists(params, rest, fit):
    pts = ac.arm_points(torch.from_numpy(params["global_orient"]), torch.from_numpy(fit["body_pose"]),
                        torch.from_numpy(rest), torch.from_numpy(fit["transl"])).numpy()
    return pts[:, list(ix.SUPERVISED_SMPLX).index(R_WRIST)]


def test_a_wrist_depth_target_moves_the_wrist_along_its_ray(body_model):
    """The pose keypoints alone leave the wrist's depth open (the truth's 2D evidence keeps it where it is); a
    target 8 cm farther along the wrist's ray, tight (1 mm: 80 standard deviations, at one pixel's worth each against
    the priors), brings it most of the way there on most frames (on
    some the bones and the elbow's keypoint do not reach)."""
    params, rest, joints = _scene(body_model, n=8, depth=0.9)
    focal = 600.0
    pose_uv, hand_uv = _targets(joints, "perspective", focal / params["transl"][:, 2], focal, CENTRE)
    wrist = joints[:, R_WRIST]
    ray = wrist / np.linalg.norm(wrist, axis=-1, keepdims=True)
    hand = np.full((len(rest), 2, 3), np.nan)
    hand[:, 1] = wrist + 0.08 * ray
    without = _wrists(params, rest, _fit(params, rest, joints, pose_uv, hand_uv, focal, None, hand_weight=0.0))
    with_depth = _wrists(params, rest, _fit(params, rest, joints, pose_uv, hand_uv, focal,
                                            _depth(len(rest), hand, std=0.001), hand_weight=0.0))
    along = lambda w: ((w - wrist) * ray).sum(-1)                                         # noqa: E731
    assert np.abs(along(without)).max() < 0.01, along(without)
    moved = along(with_depth)
    assert np.median(moved) > 0.05 and (moved > -0.01).all(), moved


def test_wrist_targets_are_relative_to_the_head_where_there_is_one():
    """With a head estimate the target is the table's hand scaled about the camera centre by the avatar's head
    depth over the table's (same pixel, same depth ratio to the head); without one it is the focal-scaled one."""
    hand = torch.tensor([[0.1, 0.05, 0.6], [0.1, 0.05, 0.6]], dtype=torch.float64)
    head = torch.tensor([[0.0, -0.2, 0.8], [float("nan")] * 3], dtype=torch.float64)
    std = torch.full((2,), 0.01, dtype=torch.float64)
    target, row = dt.wrist_targets(hand, std, head, std, torch.tensor([1.0, 1.0], dtype=torch.float64),
                                          torch.tensor([500.0, 500.0]), torch.tensor([600.0, 600.0]), 0.05)
    np.testing.assert_allclose(target[0].numpy(), hand[0].numpy() * 1.0 / 0.8)
    np.testing.assert_allclose(target[0, 2] / 1.0, hand[0, 2] / head[0, 2])
    z = float(target[0, 2])
    s = np.sqrt((1.25 * 0.01) ** 2 + (z * 0.01 / 0.8) ** 2 + 2 * (0.05 * z) ** 2)
    np.testing.assert_allclose(torch.linalg.vector_norm(row[0]).item(), 1.0 / s)
    absolute, _ = dt.ray_targets(hand[1], std[1], torch.tensor(500.0), torch.tensor(600.0), 0.05)
    np.testing.assert_allclose(target[1].numpy(), absolute.numpy())


def test_contact_brings_the_hand_to_the_surface_it_touches(body_model):
    """A flat surface 6 cm behind the right wrist (moving with the root, facing the camera), classified as
    touched at a gap std of 2 mm: the contact row brings the wrist to it; without the contact the wrist stays."""
    params, rest, joints = _scene(body_model, n=6, depth=0.9)
    focal, n = 600.0, 6
    pose_uv, hand_uv = _targets(joints, "perspective", focal / params["transl"][:, 2], focal, CENTRE)
    wrist = joints[:, R_WRIST]
    grid = np.stack(np.meshgrid(np.linspace(-0.1, 0.1, 11), np.linspace(-0.1, 0.1, 11)), -1).reshape(-1, 2)
    plane = np.concatenate([wrist[:, None, :2] + grid[None], np.repeat(wrist[:, None, 2:] + 0.06, len(grid), 1)], -1)
    surface = np.full((n, 2, len(grid), 3), np.nan)
    surface[:, 1] = plane - params["transl"][:, None]
    hand_points = np.full((n, 2, 1, 3), np.nan)
    hand_points[:, 1] = 0.0
    gap_std = np.full((n, 2), np.nan)
    gap_std[:, 1] = 0.002
    contact = dt.ContactSurfaces(hand_points, surface, np.zeros((n, 2), np.int64), gap_std, 0.008)
    fit = _fit(params, rest, joints, pose_uv, hand_uv, focal, _depth(n, contact=contact))
    moved_plane = plane[:, 0, 2] + fit["transl"][:, 2] - params["transl"][:, 2]           # it moves with the root
    gap = moved_plane - _wrists(params, rest, fit)[:, 2]
    assert (np.abs(gap) < 0.02).all(), gap
    still = _fit(params, rest, joints, pose_uv, hand_uv, focal, _depth(n))
    assert (plane[:, 0, 2] + still["transl"][:, 2] - params["transl"][:, 2] - _wrists(params, rest, still)[:, 2]
            > 0.05).all()


def test_seen_over_gap_is_the_depth_behind_the_point_nearest_to_touching():
    """Two hand points on rays through two surface points: the gap is the smaller depth difference along the
    ray, negative where the point is behind the surface, and its derivative is minus that point's ray."""
    surface = torch.tensor([[[0.0, 0.0, 1.0], [0.1, 0.0, 1.0]]], dtype=torch.float64)
    hand = torch.tensor([[[0.0, 0.0, 0.9], [0.103, 0.0, 1.03]]], dtype=torch.float64)
    gap, direction = dt.seen_over_gap(hand, surface, 0.008)
    u = hand[0, 1] / torch.linalg.vector_norm(hand[0, 1])
    np.testing.assert_allclose(gap.numpy(), [float(((surface[0, 1] - hand[0, 1]) * u).sum())], rtol=1e-6)
    assert gap.item() < 0
    np.testing.assert_allclose(direction[0].numpy(), -u.numpy())
    far = torch.tensor([[[0.5, 0.0, 0.9]]], dtype=torch.float64)   # seen over nothing: the nearest ray still
    assert torch.isfinite(dt.seen_over_gap(far, surface, 0.008)[0]).all()


def _seen_over_gap_by_differences(hand, surface, radius_m):
    """The obvious twin of `seen_over_gap`: every hand-surface difference formed, lateral distances by norms."""
    u = hand / torch.linalg.vector_norm(hand, dim=-1, keepdim=True).clamp_min(1e-9)
    rel = surface[..., None, :, :] - hand[..., :, None, :]
    along = (rel * u[..., :, None, :]).sum(-1)
    lateral = torch.linalg.vector_norm(rel - along[..., None] * u[..., :, None, :], dim=-1)
    inf = torch.full((), float("inf"), dtype=hand.dtype)
    lateral = torch.where(torch.isfinite(lateral), lateral, inf)
    near = lateral.argmin(-1, keepdim=True)
    lat = torch.take_along_dim(lateral, near, -1)[..., 0]
    gap = torch.take_along_dim(along, near, -1)[..., 0]
    seen = lat <= radius_m
    candidates = torch.where(seen.any(-1, keepdim=True), seen, torch.isfinite(lat))
    score = torch.where(candidates & torch.isfinite(gap), gap, inf)
    best = score.argmin(-1, keepdim=True)
    out = torch.take_along_dim(score, best, -1)[..., 0]
    direction = -torch.take_along_dim(u, best[..., None], -2)[..., 0, :]
    return torch.where(torch.isfinite(out), out, torch.full((), float("nan"), dtype=out.dtype)), direction


def test_seen_over_gap_matches_its_obvious_twin():
    """Random hands in front of, behind and beside random surfaces (some samples absent): the same gap and ray as
    the twin that forms every difference."""
    g = torch.Generator().manual_seed(0)
    surface = torch.rand((6, 2, 40, 3), generator=g, dtype=torch.float64) * 0.2 + torch.tensor([0.0, 0.0, 1.0],
                                                                                                dtype=torch.float64)
    hand = torch.rand((6, 2, 16, 3), generator=g, dtype=torch.float64) * 0.3 + torch.tensor([0.0, 0.0, 0.9],
                                                                                             dtype=torch.float64)
    surface[0, 1, 5:] = float("nan")
    hand[1, 0, :3] = float("nan")
    surface[2, 0] = float("nan")                     # a frame with no surface: NaN gap
    for radius in (0.002, 0.008, 0.05):
        gap, direction = dt.seen_over_gap(hand, surface, radius)
        gap_twin, dir_twin = _seen_over_gap_by_differences(hand, surface, radius)
        np.testing.assert_allclose(gap.numpy(), gap_twin.numpy(), atol=1e-12)
        finite = torch.isfinite(gap_twin)
        np.testing.assert_allclose(direction[finite].numpy(), dir_twin[finite].numpy(), atol=1e-12)
        assert not torch.isfinite(gap[2, 0])


def test_nearest_pixel_distances_match_the_full_distance_matrix():
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0, 300, (200, 2)), rng.uniform(0, 300, (90, 2))
    a[:7] = np.nan
    b[3] = np.nan
    full = np.nan_to_num(np.linalg.norm(a[:, None] - b[None], axis=-1), nan=np.inf)
    b_to_a, a_to_b = dt.nearest_pixel_distances(a, b)
    np.testing.assert_allclose(b_to_a, full.min(0))
    np.testing.assert_allclose(a_to_b, full.min(1))
    none = dt.nearest_pixel_distances(np.full((4, 2), np.nan), b)
    assert np.isinf(none[0]).all() and np.isinf(none[1]).all()


def _hand_tables(points, width=100, height=80, score=0.9):
    """A hands table and an aligned table of one frame per row, both sides' landmarks `points` (N, 21, 2)."""
    n = len(points)
    flat = pa.FixedSizeListArray.from_arrays(pa.array(points.reshape(-1).astype(np.float32)), 42)
    fields = [pa.field(f"{s}_keypoints_2d", flat.type, metadata={"shape": "21,2"}) for s in ix.SIDES]
    hands = pa.Table.from_arrays([flat, flat] + [pa.array(np.full(n, score, np.float32))] * 2,
                                 schema=pa.schema(fields + [pa.field(f"{s}_score", pa.float32()) for s in ix.SIDES]))
    aligned = pa.table({f"{s}_hand_source": pa.array(["hand_estimator"] * n) for s in ix.SIDES}
                       | {"image_width": pa.array(np.full(n, width, np.int32)),
                          "image_height": pa.array(np.full(n, height, np.int32))})
    return hands, aligned


def test_hand_landmarks_outside_the_frame_get_weight_zero_each():
    rng = np.random.default_rng(0)
    points = rng.uniform(10, 70, (3, 21, 2))
    points[1, 8] = [120.0, 40.0]          # the index tip beyond the right edge
    points[2, :, 1] += 50.0               # the hand half below the frame
    hands, aligned = _hand_tables(points)
    targets, weights = ev.landmark_targets(hands, aligned, 0.5, tuple(range(21)))
    assert weights.shape == (3, 2, 21)
    np.testing.assert_allclose(weights[0], 0.9, rtol=1e-6)
    assert weights[1, 0, 8] == 0.0 and (np.delete(weights[1, 0], 8) > 0).all()
    np.testing.assert_array_equal(weights[2, 0] > 0, points[2, :, 1] < 80)
    np.testing.assert_allclose(targets[1, 0], points[1], rtol=1e-6)   # targets kept: the hand's size needs them


def test_per_landmark_weights_equal_to_the_hands_change_nothing():
    """Per-frame weights and the same weight on each landmark give the same finger-pass objective, and a landmark
    at weight 0 does not count."""
    rng = np.random.default_rng(1)
    n = 5
    theta = torch.from_numpy(rng.normal(0, 0.2, (n, 15, 3)))
    wrist_glob = torch.eye(3, dtype=torch.float64).expand(n, 3, 3)
    wrist_pos = torch.tensor([0.0, 0.0, 0.6], dtype=torch.float64).expand(n, 3)
    rest = torch.from_numpy(rng.normal(0, 0.05, (n, 21, 3)))
    lm = rng.uniform(200, 400, (n, 21, 2))
    cam = torch.tensor([[600.0, 320.0, 240.0]], dtype=torch.float64).expand(n, 3)
    focal = torch.full((n, 2), 600.0, dtype=torch.float64)
    principal = torch.tensor([[320.0, 240.0]], dtype=torch.float64).expand(n, 2)
    args = (theta, theta, np.ones(n), np.ones(n), wrist_glob, wrist_pos, rest, lm)
    tail = (np.full(n, 0.02), np.zeros(n, np.int64), np.zeros(3), cam, focal, principal)
    per_frame = finger_pass_cost(*args, np.full(n, 0.8), *tail)
    per_landmark = finger_pass_cost(*args, np.full((n, 21), 0.8), *tail)
    assert per_frame == pytest.approx(per_landmark, rel=1e-12)
    moved = lm.copy()
    moved[:, 8] += 100.0
    w = np.full((n, 21), 0.8)
    w[:, 8] = 0.0
    assert finger_pass_cost(*args[:-1], moved, w, *tail) == pytest.approx(finger_pass_cost(*args, w, *tail))


def test_the_arm_fit_with_per_landmark_weights_equal_to_the_hands_is_the_same_fit(body_model):
    params, rest, joints = _scene(body_model, n=4, depth=0.9)
    focal, n = 600.0, 4
    pose_uv, hand_uv = _targets(joints, "perspective", focal / params["transl"][:, 2], focal, CENTRE)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a, np.float64))                 # noqa: E731
    fits = [af.fit_arm_chains(
        t(params["global_orient"]), t(params["body_pose"]), t(rest), t(params["transl"]),
        t(focal / params["transl"][:, 2]), t(np.tile(CENTRE, (n, 1))), t(np.full(n, focal)), "perspective", pose_uv,
        np.full((n, 6), 0.9), hand_uv, w, ac.hand_offsets(joints), np.zeros(n, np.int64), np.array([focal]),
        arm_weights(iterations=5)) for w in (np.full((n, 2), 0.7), np.full((n, 2, 16), 0.7))]
    for key in ("body_pose", "transl", "focal"):
        np.testing.assert_array_equal(fits[0][key], fits[1][key])
