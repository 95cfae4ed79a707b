"""The arm's depth flips (operators/fit/arm_chain.py `depth_flipped_arm`, the arm fit's `refine.depth_flips`): the
other configurations keep every joint's pixel and every bone's length, and a touch that a local fit cannot reach
from the configuration it starts in is reached from the flipped one."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from test_arm_fit import _scene, _targets
from test_depth_terms import CENTRE, _depth, _fit, _wrists

from tamaththul3d.kinematics.skeleton import R_ELBOW, R_SHOULDER, R_WRIST
from tamaththul3d.operators.fit import arm_chain as ac
from tamaththul3d.operators.fit import depth_terms as dt


def _random_arms(n, seed):
    """Shoulders 1-2 m in front of the camera, random unit-ish bones: (shoulder, elbow, wrist) (n, 3) each."""
    rng = np.random.default_rng(seed)
    shoulder = np.column_stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n), rng.uniform(1.0, 2.0, n)])
    unit = lambda v: v / np.linalg.norm(v, axis=-1, keepdims=True)                        # noqa: E731
    elbow = shoulder + 0.28 * unit(rng.normal(size=(n, 3)))
    wrist = elbow + 0.25 * unit(rng.normal(size=(n, 3)))
    return shoulder, elbow, wrist


def _ray_points_twin(centre, point, length):
    """Row by row with numpy's polynomial roots: the depths t of the points t u on point's ray at `length` from
    centre (u the ray's unit vector), as a sorted pair; NaN where the ray misses."""
    out = np.full((len(point), 2), np.nan)
    for i, (c, p, r) in enumerate(zip(centre, point, length)):
        u = p / np.linalg.norm(p)
        roots = np.roots([1.0, -2.0 * u @ c, c @ c - r * r])
        if np.isreal(roots).all():
            out[i] = np.sort(roots.real)
    return out


@pytest.mark.parametrize("flip_upper", [False, True])
@pytest.mark.parametrize("flip_forearm", [False, True])
def test_depth_flips_keep_the_pixels_and_the_bone_lengths(flip_upper, flip_forearm):
    shoulder, elbow, wrist = _random_arms(200, seed=3)
    t = lambda a: torch.from_numpy(a)                                                     # noqa: E731
    n = len(shoulder)
    e_new, w_new = (x.numpy() for x in ac.depth_flipped_arm(t(shoulder), t(elbow), t(wrist),
                                                             torch.full((n,), flip_upper),
                                                             torch.full((n,), flip_forearm)))
    pixel = lambda p: p[:, :2] / p[:, 2:]                                                  # noqa: E731
    np.testing.assert_allclose(pixel(e_new), pixel(elbow), atol=1e-12)
    np.testing.assert_allclose(pixel(w_new), pixel(wrist), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(e_new - shoulder, axis=-1), np.linalg.norm(elbow - shoulder, axis=-1))
    # The elbow's depth is one of its ray's two points at the upper arm's length (the twin's roots).
    up = _ray_points_twin(shoulder, elbow, np.linalg.norm(elbow - shoulder, axis=-1))
    depth_e = np.linalg.norm(e_new, axis=-1)
    current = np.argmin(np.abs(up - np.linalg.norm(elbow, axis=-1)[:, None]), axis=1)
    pick = 1 - current if flip_upper else current
    np.testing.assert_allclose(depth_e, up[np.arange(n), pick], rtol=1e-9)
    fore = _ray_points_twin(e_new, wrist, np.linalg.norm(wrist - elbow, axis=-1))
    reach = np.isfinite(fore).all(-1)
    assert reach.mean() > 0.5
    np.testing.assert_allclose(np.linalg.norm(w_new - e_new, axis=-1)[reach],
                               np.linalg.norm(wrist - elbow, axis=-1)[reach], rtol=1e-9)
    if not flip_upper:
        # Without the elbow moved the wrist's ray always reaches (the wrist is on it); flipping twice is the start.
        assert reach.all()
        e2, w2 = ac.depth_flipped_arm(t(shoulder), t(e_new), t(w_new), torch.full((n,), False),
                                      torch.full((n,), flip_forearm))
        np.testing.assert_allclose(w2.numpy(), wrist, atol=1e-9)
        if not flip_forearm:
            np.testing.assert_allclose(w_new, wrist, atol=1e-12)




def test_a_touch_the_start_cannot_reach_is_reached_from_the_flipped_forearm(body_model):
    """The truth's arms reach towards the camera; a surface at the depth the right wrist would have with its forearm
    flipped (the same image), decided as touched. A local fit from the truth keeps the forearm where it is; with the
    depth flips the right wrist reaches the surface while the image stays put and the left arm (no contact) stays
    where the local fit puts it."""
    params, rest, joints = _scene(body_model, n=24, depth=0.9)
    t = lambda a: torch.from_numpy(a)                                                     # noqa: E731
    n = len(rest)
    _, flipped_wrist = ac.depth_flipped_arm(t(joints[:, R_SHOULDER]), t(joints[:, R_ELBOW]), t(joints[:, R_WRIST]),
                                            torch.zeros(n, dtype=torch.bool), torch.ones(n, dtype=torch.bool))
    # The frames whose flipped wrist is more than 12 cm from the truth's (a forearm near the image plane's parallel
    # has its two configurations close together, and a local fit may slide between them).
    keep = np.flatnonzero(np.abs(flipped_wrist.numpy()[:, 2] - joints[:, R_WRIST, 2]) > 0.12)
    assert len(keep) >= 6
    params = {k: v[keep] for k, v in params.items()}
    rest, joints, flipped_wrist, n = rest[keep], joints[keep], flipped_wrist.numpy()[keep], len(keep)
    focal = 600.0
    pose_uv, hand_uv = _targets(joints, "perspective", focal / params["transl"][:, 2], focal, CENTRE)
    grid = np.stack(np.meshgrid(np.linspace(-0.15, 0.15, 13), np.linspace(-0.15, 0.15, 13)), -1).reshape(-1, 2)
    plane = np.concatenate([flipped_wrist[:, None, :2] + grid[None],
                            np.repeat(flipped_wrist[:, None, 2:], len(grid), 1)], -1)
    surface = np.full((n, 2, len(grid), 3), np.nan)
    surface[:, 1] = plane - params["transl"][:, None]
    hand_points = np.full((n, 2, 1, 3), np.nan)
    hand_points[:, 1] = 0.0
    gap_std = np.full((n, 2), np.nan)
    gap_std[:, 1] = 0.15
    contact = dt.ContactSurfaces(hand_points, surface, np.zeros((n, 2), np.int64), gap_std, 0.008,
                                 tolerance_m=2.0 * gap_std + 0.008)
    gaps = {}
    for flips in (False, True):
        fit = _fit(params, rest, joints, pose_uv, hand_uv, focal, _depth(n, contact=contact), hand_weight=0.0,
                   depth_flips=flips)
        plane_z = flipped_wrist[:, 2] + fit["transl"][:, 2] - params["transl"][:, 2]        # it moves with the root
        gaps[flips] = plane_z - _wrists(params, rest, fit)[:, 2]
        if flips:
            with_flips = fit
        else:
            without = fit
    px = {}
    for flips, fit in ((False, without), (True, with_flips)):
        pts = ac.arm_points(t(params["global_orient"]), t(fit["body_pose"]), t(rest), t(fit["transl"])).numpy()
        uv = focal * pts[..., :2] / pts[..., 2:] + CENTRE
        px[flips] = np.median(np.linalg.norm(uv - pose_uv, axis=-1))
    # Without the flips the contact is bought by moving the arm off its keypoints, and still not reached; with them
    # it is reached and the image stays.
    assert np.median(np.abs(gaps[False])) > 0.03 and px[False] > 2.0, (gaps, px)
    assert (np.abs(gaps[True]) < 0.01).all() and px[True] < 0.5, (gaps, px)


def _episodes_twin(touching, groups):
    """touch_episodes frame by frame: a new episode wherever a touching frame does not follow one of its video."""
    out, episode = [], -1
    for k in range(len(groups)):
        if not touching[k].any():
            out.append(-1)
            continue
        if k == 0 or not touching[k - 1].any() or groups[k - 1] != groups[k]:
            episode += 1
        out.append(episode)
    return out


def test_touch_episodes_match_their_obvious_twin():
    rng = np.random.default_rng(5)
    for _ in range(50):
        m = int(rng.integers(1, 60))
        touching = rng.random((m, 2)) < 0.3
        groups = np.sort(rng.integers(0, 3, m))
        got = dt.touch_episodes(torch.from_numpy(touching), torch.from_numpy(groups))
        assert got.tolist() == _episodes_twin(touching, groups)
