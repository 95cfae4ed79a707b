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


def _plane_contact(params, wrist, behind_m, gap_std_m):
    """A flat surface behind_m behind the right wrist (moving with the root, facing the camera), classified as
    touched with the decision's gap std gap_std_m (tolerance: contact_z_score 2 x std + the finger radius)."""
    n = len(wrist)
    grid = np.stack(np.meshgrid(np.linspace(-0.1, 0.1, 11), np.linspace(-0.1, 0.1, 11)), -1).reshape(-1, 2)
    plane = np.concatenate([wrist[:, None, :2] + grid[None], np.repeat(wrist[:, None, 2:] + behind_m, len(grid), 1)],
                           -1)
    surface = np.full((n, 2, len(grid), 3), np.nan)
    surface[:, 1] = plane - params["transl"][:, None]
    hand_points = np.full((n, 2, 1, 3), np.nan)
    hand_points[:, 1] = 0.0
    gap_std = np.full((n, 2), np.nan)
    gap_std[:, 1] = gap_std_m
    return plane, dt.ContactSurfaces(hand_points, surface, np.zeros((n, 2), np.int64), gap_std, 0.008,
                                     tolerance_m=2.0 * gap_std + 0.008)


def test_contact_brings_the_hand_to_the_surface_it_touches(body_model):
    """The pose keypoints alone leave the wrist's depth open; a surface 6 cm behind the wrist, decided as touched
    (its gap within the decision's tolerance), pulls the wrist towards it, on the median more than a third of the way
    (here, 0.9 m from a 600 px camera, a finger radius is 5 px: against the arm's priors, 0.1 rad per centimetre of
    2D residual, the rest of the way costs more than it gains). Without the contact the wrist stays."""
    params, rest, joints = _scene(body_model, n=6, depth=0.9)
    focal = 600.0
    pose_uv, hand_uv = _targets(joints, "perspective", focal / params["transl"][:, 2], focal, CENTRE)
    wrist = joints[:, R_WRIST]
    plane, contact = _plane_contact(params, wrist, 0.06, 0.03)
    fit = _fit(params, rest, joints, pose_uv, hand_uv, focal, _depth(6, contact=contact), hand_weight=0.0)
    moved_plane = plane[:, 0, 2] + fit["transl"][:, 2] - params["transl"][:, 2]           # it moves with the root
    gap = moved_plane - _wrists(params, rest, fit)[:, 2]
    assert np.median(gap) < 0.04 and (gap < 0.055).all() and (gap > -0.01).all(), gap
    still = _fit(params, rest, joints, pose_uv, hand_uv, focal, _depth(6), hand_weight=0.0)
    assert (plane[:, 0, 2] + still["transl"][:, 2] - params["transl"][:, 2] - _wrists(params, rest, still)[:, 2]
            > 0.05).all()


def test_a_contact_far_beyond_its_tolerance_does_not_tear_the_arm_off_its_2d_evidence(body_model):
    """A surface 40 cm behind the wrist with a 2 cm tolerance (a wrong sample or class): the row pulls with a
    bounded force, so the 2D evidence keeps the wrist near its truth; the same row without its robust core (a
    tolerance covering the gap) drags the wrist much farther."""
    params, rest, joints = _scene(body_model, n=6, depth=0.9)
    focal = 600.0
    pose_uv, hand_uv = _targets(joints, "perspective", focal / params["transl"][:, 2], focal, CENTRE)
    wrist = joints[:, R_WRIST]
    moved = {}
    for name, gap_std in (("robust", 0.006), ("quadratic", 0.25)):
        _, contact = _plane_contact(params, wrist, 0.40, gap_std)
        fit = _fit(params, rest, joints, pose_uv, hand_uv, focal, _depth(6, contact=contact))
        moved[name] = np.linalg.norm(_wrists(params, rest, fit) - wrist, axis=-1)
    assert np.median(moved["robust"]) < 0.02, moved
    assert np.median(moved["quadratic"]) > 2 * np.median(moved["robust"]) + 0.01, moved


def test_charbonnier_is_quadratic_in_its_core_and_linear_beyond():
    r = torch.tensor([0.01, 0.1, 100.0, -1000.0], dtype=torch.float64)
    cost, w = dt.charbonnier(r, torch.tensor(2.0, dtype=torch.float64))
    np.testing.assert_allclose(cost[:2].numpy(), 0.5 * r[:2].numpy() ** 2, rtol=2e-3)
    np.testing.assert_allclose(cost[2:].numpy(), 2.0 * np.abs(r[2:].numpy()) - 4.0, rtol=2e-2)
    # The reweighting gives the cost's gradient: d cost / d r = w r.
    x = r.clone().requires_grad_(True)
    grad = torch.autograd.grad(dt.charbonnier(x, 2.0)[0].sum(), x)[0]
    np.testing.assert_allclose(grad.numpy(), (w * r).numpy(), rtol=1e-12)


def _penetration_twin(hand, surface, normals):
    """Slow, obvious: per point, the nearest surface sample by a loop; its offset along that sample's normal."""
    depth = np.zeros(hand.shape[:-1])
    for idx in np.ndindex(*hand.shape[:-1]):
        h = hand[idx]
        rows = idx[:-1]
        best, best_d = None, np.inf
        for k in range(surface.shape[-2]):
            v = surface[rows + (k,)]
            if not (np.isfinite(h).all() and np.isfinite(v).all()):
                continue
            d = np.linalg.norm(h - v)
            if d < best_d:
                best, best_d = k, d
        if best is not None:
            along = float(np.dot(h - surface[rows + (best,)], normals[rows + (best,)]))
            depth[idx] = max(-along, 0.0)
    return depth


def test_penetration_depths_match_their_obvious_twin():
    """A sphere's samples (outward normals) and hand points inside, outside and absent, batched (2, 3)."""
    rng = np.random.default_rng(4)
    dirs = rng.normal(size=(2, 3, 200, 3))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    surface, normals = 0.1 * dirs + [0.0, 0.0, 1.0], dirs
    hand = rng.normal(size=(2, 3, 40, 3)) * 0.08 + [0.0, 0.0, 1.0]
    hand[0, 1, :5] = np.nan
    surface[1, 2, :50] = np.nan
    surface[0, 0] = np.nan                                                                 # a row without surface
    depth, normal, _ = dt.penetration_depths(*(torch.from_numpy(a) for a in (hand, surface, normals)))
    np.testing.assert_allclose(depth.numpy(), _penetration_twin(hand, surface, normals), atol=1e-12)
    inside = np.linalg.norm(hand[1, 0] - [0.0, 0.0, 1.0], axis=-1) < 0.07
    assert inside.any() and (depth.numpy()[1, 0][inside] > 0).all() and (depth.numpy()[1, 0][~inside] < 0.04).all()
    assert (depth.numpy()[0, 0] == 0).all() and torch.equal(normal[0, 0], torch.zeros_like(normal[0, 0]))


def test_non_penetration_pushes_a_hand_out_of_a_surface(body_model):
    """A plane 3 cm in FRONT of the right wrist (the wrist 3 cm inside it, normals towards the camera), the
    pose keypoints leaving the depth open: the non-penetration rows push the wrist out by more than a quarter of
    its depth on the median (at this resolution, 0.9 m from a 600 px camera, one finger radius of depth costs
    what one pixel does, against the arm's priors); without them it stays inside."""
    params, rest, joints = _scene(body_model, n=6, depth=0.9)
    focal, n = 600.0, 6
    pose_uv, hand_uv = _targets(joints, "perspective", focal / params["transl"][:, 2], focal, CENTRE)
    wrist = joints[:, R_WRIST]
    grid = np.stack(np.meshgrid(np.linspace(-0.1, 0.1, 21), np.linspace(-0.1, 0.1, 21)), -1).reshape(-1, 2)
    plane = np.concatenate([wrist[:, None, :2] + grid[None], np.repeat(wrist[:, None, 2:] - 0.03, len(grid), 1)], -1)
    surface = np.full((n, 2, len(grid), 3), np.nan)
    surface[:, 1] = plane - params["transl"][:, None]
    normals = np.zeros_like(surface)
    normals[:, 1, :, 2] = -1.0
    hand_points = np.full((n, 2, 1, 3), np.nan)
    hand_points[:, 1] = 0.0
    samples = dt.PenetrationSamples(hand_points, surface, normals, np.zeros(surface.shape[:3], bool), 0.008)
    pushed = _fit(params, rest, joints, pose_uv, hand_uv, focal, replace_penetration(_depth(n), samples),
                  hand_weight=0.0)
    inside = _wrists(params, rest, pushed)[:, 2] - (plane[:, 0, 2] + pushed["transl"][:, 2] - params["transl"][:, 2])
    assert (inside < 0.027).all() and np.median(inside) < 0.0225 and (inside > -0.005).all(), inside
    still = _fit(params, rest, joints, pose_uv, hand_uv, focal, _depth(n), hand_weight=0.0)
    assert (_wrists(params, rest, still)[:, 2] - (plane[:, 0, 2] + still["transl"][:, 2] - params["transl"][:, 2])
            > 0.025).all()


def replace_penetration(depth, samples):
    from dataclasses import replace
    return replace(depth, penetration=samples)


def test_seen_over_gap_is_the_depth_behind_the_point_nearest_to_touching():
    """Two hand points on rays through two surface points: the gap is the smaller depth difference along the
    ray, negative where the point is behind the surface, and its derivative is autograd's (minus that point's
    ray, turned with it)."""
    surface = torch.tensor([[[0.0, 0.0, 1.0], [0.1, 0.0, 1.0]]], dtype=torch.float64)
    hand = torch.tensor([[[0.0, 0.0, 0.9], [0.103, 0.0, 1.03]]], dtype=torch.float64)
    gap, direction = dt.seen_over_gap(hand, surface, 0.008)
    u = hand[0, 1] / torch.linalg.vector_norm(hand[0, 1])
    np.testing.assert_allclose(gap.numpy(), [float(((surface[0, 1] - hand[0, 1]) * u).sum())], rtol=1e-6)
    assert gap.item() < 0
    point = hand.clone().requires_grad_(True)
    grad = torch.autograd.grad(dt.seen_over_gap(point, surface, 0.008)[0].sum(), point)[0]
    np.testing.assert_allclose(direction[0].numpy(), grad[0, 1].numpy(), atol=1e-12)
    assert float((direction[0] * u).sum()) == pytest.approx(-1.0, abs=1e-3)
    far = torch.tensor([[[0.5, 0.0, 0.9]]], dtype=torch.float64)   # seen over nothing: the nearest ray still
    assert torch.isfinite(dt.seen_over_gap(far, surface, 0.008)[0]).all()


def _seen_over_gap_by_differences(hand, surface, radius_m):
    """The obvious twin of `seen_over_gap`: every hand-surface difference formed, lateral distances by norms, and
    the choice made row by row in plain Python: each hand point's surface sample is the one nearest its ray; the
    points whose ray passes within radius_m of a sample compete (all points where none does), and the smallest
    gap along the ray wins."""
    rows_h, rows_s = hand.reshape(-1, *hand.shape[-2:]), surface.reshape(-1, *surface.shape[-2:])
    gaps = []
    for h, sf in zip(rows_h, rows_s):
        u = h / torch.linalg.vector_norm(h, dim=-1, keepdim=True).clamp_min(1e-9)
        found = []                                          # (lateral, gap) of each hand point's nearest sample
        for p in range(len(h)):
            rel = sf - h[p]
            along = rel @ u[p]
            lateral = torch.linalg.vector_norm(rel - along[:, None] * u[p], dim=-1)
            ok = torch.isfinite(lateral)
            if not bool(ok.any()):
                continue
            q = int(torch.where(ok, lateral, float("inf")).argmin())
            found.append((float(lateral[q].detach()), along[q]))
        seen = [g for lat, g in found if lat <= radius_m] or [g for _, g in found]
        seen = [g for g in seen if bool(torch.isfinite(g))]
        gaps.append(min(seen, key=lambda g: float(g.detach())) if seen else torch.tensor(float("nan"), dtype=hand.dtype))
    return torch.stack(gaps).reshape(hand.shape[:-2])


def test_seen_over_gap_matches_its_obvious_twin():
    """Random hands in front of, behind and beside random surfaces (some samples absent): the same gap and ray as
    the twin that forms every difference, and the twin's derivative by autograd."""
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
        point = hand.clone().requires_grad_(True)
        # Absent samples far away instead of NaN, so that autograd's zeros through them stay zeros (never nearest).
        gap_twin = _seen_over_gap_by_differences(point, torch.nan_to_num(surface, nan=1e3), radius)
        gap_twin = torch.where(torch.isfinite(surface).all(-1).any(-1), gap_twin, float("nan"))
        finite = torch.isfinite(gap_twin)
        grad = torch.autograd.grad(gap_twin[finite].sum(), point)[0].nan_to_num().sum(-2)   # the best point's
        np.testing.assert_allclose(gap.numpy(), gap_twin.detach().numpy(), atol=1e-12)
        np.testing.assert_allclose(direction[finite].numpy(), grad[finite].numpy(), atol=1e-12)
        assert not torch.isfinite(gap[2, 0])


def test_nearest_in_image_matches_the_full_distance_matrices():
    """Per frame, each counted surface point's distance to the nearest finite hand point and each hand point's to
    the nearest finite counted surface point, against the frame's full distance matrix: frames far apart and
    overlapping in the image, non-finite and uncounted points, a frame without a finite hand point and one
    without a counted surface point."""
    rng = np.random.default_rng(0)
    r = 6
    hand, surface = rng.uniform(0, 300, (r, 50, 2)), rng.uniform(0, 300, (r, 90, 2))
    hand[1] += 5000.0                                                       # far from the others in the image
    hand[0, :7] = np.nan
    surface[0, 3] = np.inf
    hand[2] = np.nan                                                        # no finite hand point
    on = rng.random((r, 90)) < 0.7
    on[3] = False                                                           # no counted surface point
    to_hand, to_surface = dt.nearest_in_image(hand, surface, on)
    for f in range(r):
        full = np.nan_to_num(np.linalg.norm(hand[f][:, None] - surface[f][None], axis=-1), nan=np.inf)
        full[:, ~on[f] | ~np.isfinite(surface[f]).all(-1)] = np.inf
        np.testing.assert_allclose(to_hand[f][on[f]], full.min(0)[on[f]], rtol=1e-12)
        assert np.isinf(to_hand[f][~on[f]]).all()
        np.testing.assert_allclose(to_surface[f], full.min(1), rtol=1e-12)
    assert np.isinf(to_hand[2]).all() and np.isinf(to_surface[3]).all() and np.isfinite(to_surface[4]).all()


def _contact_surfaces_per_frame(vertices, joints, transl, faces, part_ids, codes, gap_std_m, focal, principal,
                                wrist_joints, radius_m):
    """`contact_surfaces`' slow twin: frame by frame, a 2D KD-tree per frame, side and surface, stable sorts."""
    from scipy.spatial import cKDTree

    def nearest(points, queries):
        out = np.full(len(queries), np.inf)
        ok_p, ok_q = np.isfinite(points).all(-1), np.isfinite(queries).all(-1)
        if ok_p.any() and ok_q.any():
            out[ok_q] = cKDTree(points[ok_p]).query(queries[ok_q])[0]
        return out

    n, hp, sp = len(vertices), dt.CONTACT_HAND_POINTS, dt.CONTACT_SURFACE_POINTS
    out = dt.ContactSurfaces(np.full((n, 2, hp, 3), np.nan), np.full((n, 2, sp, 3), np.nan),
                             np.zeros((n, 2), np.int64), np.full((n, 2), np.nan), radius_m,
                             np.full((n, 2, sp, 3), np.nan))
    normals = dt.vertex_normals(torch.from_numpy(vertices), faces).numpy()
    with np.errstate(invalid="ignore", divide="ignore"):
        pixels = focal[:, None] * vertices[..., :2] / vertices[..., 2:] + principal[:, None]
    for k, side in enumerate(ix.SIDES):
        hand_ids = part_ids[f"{side}_hand"]
        for code, part in {1: "head", 2: None, 3: "torso"}.items():
            ids = part_ids[f"{ix.SIDES[1 - k]}_hand"] if part is None else part_ids[part]
            for row in np.flatnonzero((codes[:, k] == code) & np.isfinite(gap_std_m[:, k])):
                v, nrm = vertices[row], normals[row]
                facing = np.ones(len(ids), bool) if part is None else (nrm[ids] * v[ids]).sum(-1) < 0
                if not facing.any():
                    continue
                surf_ids = ids[facing]
                to_hand = nearest(pixels[row][hand_ids], pixels[row][surf_ids])
                to_surface = nearest(pixels[row][surf_ids], pixels[row][hand_ids])
                near_s = surf_ids[np.argsort(to_hand, kind="stable")[:sp]]
                near_h = hand_ids[np.argsort(to_surface, kind="stable")[:hp]]
                anchor = joints[row, wrist_joints[1 - k]] if part is None else transl[row]
                out.surface_points[row, k, :len(near_s)] = v[near_s] - anchor
                out.surface_normals[row, k, :len(near_s)] = nrm[near_s]
                out.hand_points[row, k, :len(near_h)] = v[near_h] - joints[row, wrist_joints[k]]
                out.anchor[row, k] = dt.ANCHOR_ROOT if part is not None else dt.ANCHOR_OTHER_WRIST
                out.gap_std_m[row, k] = gap_std_m[row, k]
    return out


def _contact_scene(seed, n=12):
    """Random contact inputs: a closed mesh (a sphere per part: head, torso and two hands, jittered), seen from a
    camera in front, each frame and side a random contact class; some vertices non-finite, one part small enough
    that a surface has fewer vertices than a sample, a frame whose head faces away entirely, frames without a finite
    right hand (every surface vertex equally far: ties)."""
    from scipy.spatial import ConvexHull

    rng = np.random.default_rng(seed)
    sizes = {"head": 200, "torso": 500, "left_hand": 200, "right_hand": 60}
    centres = {"head": (0.0, -0.5, 2.0), "torso": (0.0, 0.0, 2.2), "left_hand": (0.2, -0.1, 1.9),
               "right_hand": (-0.2, -0.1, 1.9)}
    vertices, faces, part_ids, start = [], [], {}, 0
    for part, m in sizes.items():
        unit = rng.normal(size=(m, 3))
        unit /= np.linalg.norm(unit, axis=-1, keepdims=True)
        f = ConvexHull(unit).simplices.copy()
        nrm = np.cross(unit[f[:, 1]] - unit[f[:, 0]], unit[f[:, 2]] - unit[f[:, 0]])
        flip = (nrm * unit[f].mean(1)).sum(-1) < 0
        f[flip] = f[flip][:, ::-1]
        vertices.append(0.1 * unit)
        faces.append(f + start)
        part_ids[part] = np.arange(start, start + m)
        start += m
    base, faces = np.concatenate(vertices), np.concatenate(faces)
    offsets = np.concatenate([np.repeat(np.asarray(centres[p])[None], m, 0) for p, m in sizes.items()])
    verts = base[None] + offsets[None] + rng.normal(0, 0.05, (n, 1, 3)) + rng.normal(0, 0.002, (n, len(base), 3))
    verts[2, part_ids["head"]] = 0.0                                  # degenerate: no normal faces the camera
    verts[3, part_ids["left_hand"][:5]] = np.nan
    verts[4:6, part_ids["right_hand"]] = np.nan                    # no hand point to be near: the first facing
    joints = rng.normal(0, 0.3, (n, 55, 3)) + np.array([0.0, 0.0, 2.0])
    transl = rng.normal(0, 0.3, (n, 3))
    codes = rng.integers(0, 4, (n, 2))
    codes[4:6, 1] = (1, 3)
    gap_std = np.where(rng.random((n, 2)) < 0.85, rng.uniform(0.005, 0.03, (n, 2)), np.nan)
    gap_std[4:6, 1] = 0.01
    focal = np.full((n, 2), 600.0) + rng.normal(0, 5, (n, 2))
    principal = np.full((n, 2), 320.0) + rng.normal(0, 5, (n, 2))
    return verts, joints, transl, faces, part_ids, codes, gap_std, focal, principal


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_contact_surfaces_pick_what_the_per_frame_twin_picks(seed):
    """All contact frames at once pick the same samples, in the same order, as the frame-by-frame twin."""
    args = _contact_scene(seed)
    fast = dt.contact_surfaces(*args, (20, 21), 0.008)
    slow = _contact_surfaces_per_frame(*args, (20, 21), 0.008)
    for name in ("hand_points", "surface_points", "surface_normals", "anchor", "gap_std_m"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name), err_msg=name)
    touched = np.isfinite(fast.surface_points).all(-1).any(-1)
    assert touched.sum() >= 6 and (fast.anchor[touched] == dt.ANCHOR_OTHER_WRIST).any()
    assert (np.isfinite(fast.surface_points).all(-1).sum(-1) == dt.CONTACT_SURFACE_POINTS).any()
    assert (np.isfinite(fast.surface_points).all(-1).sum(-1)[touched] < dt.CONTACT_SURFACE_POINTS).any()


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


def test_penetration_samples_are_the_parts_within_reach_of_the_hand(body_model):
    """Arms out (T-pose): no frame has a sample. Right arm down along the body: the right hand's samples are its
    mesh vertices (as offsets from its wrist) and the torso's and other parts' vertices within
    PENETRATION_REACH_M of them (offsets from the root), with the mesh's unit normals."""
    from tamaththul3d.kinematics.skeleton import R_SHOULDER
    from tamaththul3d.kinematics.surface import part_vertex_ids
    from tamaththul3d.operators.depth import surface_samples

    n = 2
    params = {"global_orient": np.zeros((n, 3)), "body_pose": np.zeros((n, 63)), "betas": np.zeros((n, 10)),
              "transl": np.tile([0.0, 0.2, 2.5], (n, 1))}
    vertices, joints = (a.numpy() for a in body_model.mesh_forward(params, dtype=torch.float64))
    assert surface_samples(body_model, params, joints, None, None, None, 0.008, 2.0) == (None, None)
    params["body_pose"][1, 3 * (R_SHOULDER - 1) + 2] = 1.65                          # the right arm down
    vertices, joints = (a.numpy() for a in body_model.mesh_forward(params, dtype=torch.float64))
    contact, samples = surface_samples(body_model, params, joints, None, None, None, 0.008, 2.0)
    assert contact is None
    assert samples is not None
    hand = samples.hand_points[1, 1][np.isfinite(samples.hand_points[1, 1]).all(-1)] + joints[1, R_WRIST]
    surface = samples.surface_points[1, 1][np.isfinite(samples.surface_points[1, 1]).all(-1)]
    assert len(hand) and len(surface)
    assert not samples.other[1, 1][:len(surface)].any()                             # the left hand is far
    surface = surface + params["transl"][1]
    ids = part_vertex_ids(body_model)
    hand_mesh, parts = vertices[1, ids["right_hand"]], vertices[1, np.concatenate([ids["head"], ids["torso"]])]
    # Every sample is a mesh vertex of its part, and within reach of the other side.
    assert np.linalg.norm(hand[:, None] - hand_mesh[None], axis=-1).min(1).max() < 1e-6
    assert np.linalg.norm(surface[:, None] - parts[None], axis=-1).min(1).max() < 1e-6
    assert np.linalg.norm(surface[:, None] - hand_mesh[None], axis=-1).min(1).max() <= dt.PENETRATION_REACH_M
    normals = samples.surface_normals[1, 1][:len(surface)]
    np.testing.assert_allclose(np.linalg.norm(normals, axis=-1), 1.0, atol=1e-9)
    assert not np.isfinite(samples.hand_points[1, 0]).any() and not np.isfinite(samples.hand_points[0]).any()


def test_the_contact_shift_closes_each_touching_hands_gap():
    """`contact_shift` moves each touching hand, rigidly, to where its contact's gap (`seen_over_gap`) is closed;
    a side that touches nothing does not move."""
    from tamaththul3d.operators.depth import contact_shift

    verts, joints, transl, *rest = _contact_scene(0)
    contact = dt.contact_surfaces(verts, joints, transl, *rest, (20, 21), 0.008)
    wrists = joints[:, (20, 21)]

    def gaps(w):
        anchor = np.where((contact.anchor == dt.ANCHOR_OTHER_WRIST)[..., None], w[:, ::-1], transl[:, None])
        return dt.seen_over_gap(torch.from_numpy(w[:, :, None] + contact.hand_points),
                                torch.from_numpy(anchor[:, :, None] + contact.surface_points), 0.008)[0].numpy()

    shift = contact_shift(contact, wrists, transl)
    before = gaps(wrists)
    own = np.isfinite(before) & np.isfinite(contact.gap_std_m) & (contact.anchor != dt.ANCHOR_OTHER_WRIST)
    assert own.sum() >= 3 and (np.abs(before[own]) > 0.02).any()
    # the hand alone moves (a surface on the other wrist would move with it: that pair is left out here)
    after = dt.seen_over_gap(torch.from_numpy((wrists + shift)[:, :, None] + contact.hand_points),
                             torch.from_numpy(transl[:, None, None] + contact.surface_points), 0.008)[0].numpy()
    assert (np.abs(after[own]) <= 0.1 * np.abs(before[own]) + 1e-4).all(), (before[own], after[own])
    np.testing.assert_array_equal(shift[~np.isfinite(contact.gap_std_m)], 0.0)


def test_a_touching_hand_gets_the_samples_of_where_its_contact_takes_it(body_model):
    """Arms out (T-pose), the right hand far from every part: no samples. Searched for moved onto the chest (a
    `hand_shift`, as `contact_shift` gives on a contact frame), it gets the torso's vertices within reach of the
    moved hand, with the same offsets (hand from its wrist, torso from the root) that a hand posed there has."""
    from tamaththul3d.kinematics.mesh_patch import parts_patch, pose_frames
    from tamaththul3d.kinematics.skeleton import SPINE3
    from tamaththul3d.kinematics.surface import PART_JOINTS, part_vertex_ids
    from tamaththul3d.operators.depth import penetration_surfaces

    params = {"global_orient": np.zeros((1, 3)), "body_pose": np.zeros((1, 63)), "betas": np.zeros((1, 10)),
              "transl": np.array([[0.0, 0.2, 2.5]])}
    vertices, joints = (a.numpy() for a in body_model.mesh_forward(params, dtype=torch.float64))
    parts = parts_patch(body_model)
    posed = pose_frames(body_model, parts.mesh, params, np.arange(1))
    near = dt.near_parts(joints, parts.radius_m, dt.PENETRATION_REACH_M)
    assert penetration_surfaces(parts, posed, near, params["transl"], 0.008) is None
    ids = part_vertex_ids(body_model)
    hand = vertices[0, ids["right_hand"]]
    chest = joints[0, SPINE3] + np.array([0.0, 0.0, 0.12])       # in front of the chest, the hand's centre there
    shift = np.zeros((1, 2, 3))
    shift[0, 1] = chest - hand.mean(0)
    moved = joints.copy()
    moved[:, list(PART_JOINTS["right_hand"])] += shift[:, 1, None]
    near = dt.near_parts(moved, parts.radius_m, dt.PENETRATION_REACH_M)
    samples = penetration_surfaces(parts, posed, dt.near_parts(joints, parts.radius_m, dt.PENETRATION_REACH_M),
                                   params["transl"], 0.008, moved=(shift, near))
    assert samples is not None
    ok_h = np.isfinite(samples.hand_points[0, 1]).all(-1)
    ok_s = np.isfinite(samples.surface_points[0, 1]).all(-1)
    assert ok_h.any() and ok_s.any() and not np.isfinite(samples.hand_points[0, 0]).any()
    # offsets as posed: each hand sample is a hand vertex minus the wrist, each surface sample a torso vertex minus
    # the root; and they are within reach of each other once the hand is moved
    h = samples.hand_points[0, 1][ok_h] + joints[0, R_WRIST]
    sfc = samples.surface_points[0, 1][ok_s] + params["transl"][0]
    assert np.linalg.norm(h[:, None] - hand[None], axis=-1).min(1).max() < 1e-6
    torso = vertices[0, ids["torso"]]
    assert np.linalg.norm(sfc[:, None] - torso[None], axis=-1).min(1).max() < 1e-6
    assert np.linalg.norm(sfc[:, None] - (hand + shift[0, 1])[None], axis=-1).min(1).max() <= dt.PENETRATION_REACH_M


def test_the_contact_samples_of_the_shared_posing_are_those_of_the_full_mesh(body_model):
    """The contact samples from the parts' mesh patch, posed once with the non-penetration samples
    (`surface_samples`), against the full mesh's (smplx's forward) through the per-frame twin: the same vertices
    in the same order (to the float32 rounding of the model arrays in smplx, < 1e-6 m)."""
    from tamaththul3d.kinematics.skeleton import L_WRIST, R_SHOULDER
    from tamaththul3d.kinematics.surface import part_vertex_ids
    from tamaththul3d.operators.depth import surface_samples

    rng = np.random.default_rng(4)
    n = 4
    params = {"global_orient": np.tile([np.pi, 0.0, 0.0], (n, 1)) + rng.normal(0, 0.1, (n, 3)),
              "body_pose": rng.normal(0, 0.2, (n, 63)), "betas": rng.normal(0, 1, (n, 10)),
              "left_hand_pose": rng.normal(0, 0.3, (n, 45)), "right_hand_pose": rng.normal(0, 0.3, (n, 45)),
              "jaw_pose": rng.normal(0, 0.1, (n, 3)), "leye_pose": rng.normal(0, 0.2, (n, 3)),
              "reye_pose": rng.normal(0, 0.2, (n, 3)), "expression": rng.normal(0, 1, (n, 10)),
              "transl": np.tile([0.0, 0.2, 2.5], (n, 1))}
    params["body_pose"][:, 3 * (R_SHOULDER - 1) + 2] = 1.65                          # the right arm down
    contact = {"left": ["face", "none", "hand", "body"], "right": ["body", "face", "none", "hand"]}
    hand_depth = pa.table({f"{s}_hand_contact": contact[s] for s in ix.SIDES}
                          | {f"{s}_contact_gap_std_m": np.full(n, 0.01) for s in ix.SIDES})
    focal, principal = np.full((n, 2), 600.0), np.full((n, 2), 320.0)
    vertices, joints = (a.numpy() for a in body_model.mesh_forward(params, dtype=torch.float64))
    shared, _ = surface_samples(body_model, params, joints, hand_depth, focal, principal, 0.008, 2.0)
    codes = dt.contact_codes(hand_depth)
    gap_std = np.full((n, 2), 0.01)
    full = _contact_surfaces_per_frame(vertices, joints, params["transl"], np.asarray(body_model.faces),
                                       part_vertex_ids(body_model), codes, gap_std, focal, principal,
                                       (L_WRIST, R_WRIST), 0.008)
    for name in ("hand_points", "surface_points", "surface_normals"):
        a, b = getattr(shared, name), getattr(full, name)
        np.testing.assert_array_equal(np.isfinite(a), np.isfinite(b), err_msg=name)
        np.testing.assert_allclose(a, b, atol=1e-5 if name == "surface_normals" else 1e-6, err_msg=name)
    np.testing.assert_array_equal(shared.anchor, full.anchor)
    np.testing.assert_array_equal(shared.gap_std_m, full.gap_std_m)
    np.testing.assert_allclose(shared.tolerance_m, 2.0 * full.gap_std_m + 0.008)
    assert np.isfinite(shared.surface_points).all(-1).any(-1).sum() == 6


def _head_targets_twin(head, std, focal, start, weight, groups):
    """Video by video, frame by frame: log(z / f) plus the weighted mean of (start - log(z / f)) over the video's
    frames with a head (weights weight z^2 / std^2), and z / std; 0 where a frame has no head."""
    target, inv = np.zeros(len(head)), np.zeros(len(head))
    for g in np.unique(groups):
        num = den = 0.0
        for i in np.flatnonzero(groups == g):
            z = head[i, 2]
            if np.isfinite(z) and z > 0 and np.isfinite(std[i]) and std[i] > 0 and weight[i] > 0:
                w = weight[i] * (z / std[i]) ** 2
                num, den = num + w * (start[i] - np.log(z / focal[i])), den + w
        for i in np.flatnonzero(groups == g):
            z = head[i, 2]
            if np.isfinite(z) and z > 0 and np.isfinite(std[i]) and std[i] > 0 and weight[i] > 0:
                target[i], inv[i] = np.log(z / focal[i]) + num / den, z / std[i]
    return target, inv


def test_head_depth_targets_match_their_obvious_twin():
    rng = np.random.default_rng(5)
    n = 40
    head = np.column_stack([rng.normal(0, 0.1, n), rng.normal(-0.2, 0.1, n), rng.uniform(0.5, 3.0, n)])
    head[[3, 17]] = np.nan                                                   # no face on two frames
    std = rng.uniform(0.002, 0.02, n)
    std[9] = np.nan
    focal, start = rng.uniform(400, 900, n), rng.normal(-7.0, 0.3, n)
    weight = rng.uniform(0.5, 3.0, n)
    weight[25] = 0.0                                                         # a frame that stands for none
    groups = np.sort(rng.integers(0, 4, n))
    t = lambda a: torch.from_numpy(np.asarray(a))                                          # noqa: E731
    target, inv = dt.head_depth_targets(t(head), t(std), t(focal), t(start), t(weight), t(groups))
    twin_target, twin_inv = _head_targets_twin(head, std, focal, start, weight, groups)
    np.testing.assert_allclose(target.numpy(), twin_target, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(inv.numpy(), twin_inv, rtol=1e-12)
    # Invariant to the face's metric size (one factor per video) and to the table's focal length.
    scaled, _ = dt.head_depth_targets(t(head * 1.3), t(std * 1.3), t(focal), t(start), t(weight), t(groups))
    np.testing.assert_allclose(scaled.numpy(), target.numpy(), atol=1e-12)
    refocused, _ = dt.head_depth_targets(t(head), t(std), t(focal * 2.0), t(start), t(weight), t(groups))
    np.testing.assert_allclose(refocused.numpy(), target.numpy(), atol=1e-12)


def test_the_head_follows_the_faces_depth_from_frame_to_frame_at_the_torsos_level(body_model):
    """The arms' 2D evidence is drawn up to 5 % larger or smaller about the image centre on each frame (as the pose
    model's shoulders widen and narrow with the arms' pose), and the fit starts from a camera scale off by up to 8 %
    (a body estimator's per-frame depth); the face's table has the true head depths times 1.1 (its metric size off
    by 10 %). With the head row the avatar's head depth follows the face from frame to frame, and the 10 % does not
    move the video's level: that stays where the 2D evidence puts it (the same level as without the row)."""
    from tamaththul3d.kinematics.skeleton import HEAD

    params, rest, joints = _scene(body_model, n=16, depth=1.2, seed=2)
    n, focal = len(rest), 600.0
    pose_uv, hand_uv = _targets(joints, "perspective", focal / params["transl"][:, 2], focal, CENTRE)
    rng = np.random.default_rng(11)
    drawn = rng.uniform(0.95, 1.05, n)[:, None, None]
    pose_uv, hand_uv = CENTRE + (pose_uv - CENTRE) * drawn, CENTRE + (hand_uv - CENTRE) * drawn[..., None]
    start = {**params, "transl": params["transl"] * np.column_stack([np.ones((n, 2)), rng.uniform(0.92, 1.08, n)])}
    head = joints[:, HEAD]
    depth = _depth(n, head=head * 1.1, head_off=head - params["transl"], std=0.002)

    def head_log_ratio(fit):
        fitted = head - params["transl"] + fit["transl"]
        return np.log(fitted[:, 2] / head[:, 2])

    with_row = head_log_ratio(_fit(start, rest, joints, pose_uv, hand_uv, focal, depth))
    without = head_log_ratio(_fit(start, rest, joints, pose_uv, hand_uv, focal, depth, head_depth=False))
    assert with_row.std() < 0.004 < without.std(), (with_row.std(), without.std())
    assert abs(with_row.mean() - without.mean()) < 0.02 < np.log(1.1) - 0.02, (with_row.mean(), without.mean())
