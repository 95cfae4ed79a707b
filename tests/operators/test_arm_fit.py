"""Issue 9: the arm-chain fit of `refine.joints = "arms"` (operators/fit/arm_fit.py) on exactly known synthetic inputs:
known pose and camera -> projections -> fit -> recovered, under both cameras, float32 and float64 inputs."""
from __future__ import annotations

import dataclasses

import math

import numpy as np
import pytest
import torch
from geometry_cases import (
    SIDES,
    aligned_wrist_glob,
    make_keypoints,
    run_operator,
    table_arm_points,
    true_arm_points,
)
from tamaththul3d.kinematics.rotations import geodesic_distance
from tamaththul3d.operators.fit import indices as ix
from tamaththul3d.operators.fit import evidence as ev
from tamaththul3d.operators.fit import arm_chain as ac
from tamaththul3d.operators import align as al
from tamaththul3d.operators.fit import arm_fit as af
from tamaththul3d.operators import refine as rf
from tamaththul3d.operators.fit.camera import project
from test_image_agreement import _hand_landmarks, _perturbed_case, _truth_joints


def arm_weights(**changes):
    """The fit's weights of a default run (the [refine] section's defaults), with `changes`."""
    return dataclasses.replace(rf.arm_fit_weights(rf.RefineSettings.from_config()), **changes)

from tamaththul3d import schemas


def _scene(body_model, n=30, seed=0, depth=0.9):
    """A signer at `depth` m with random arm poses; (params, rest, truth joints (N, 55, 3) camera frame)."""
    rng = np.random.default_rng(seed)
    go = np.array([math.pi, 0.0, 0.0]) + rng.normal(0, 0.05, (n, 3))
    bp = rng.normal(0, 0.1, (n, 21, 3))
    bp[:, [15, 16]] += rng.normal(0, 0.5, (n, 2, 3))
    bp[:, [17, 18]] += rng.normal(0, 0.5, (n, 2, 3))
    # Arms reaching towards the camera (flexed at the shoulder about x): hands nearer than the torso.
    bp[:, 15, 0] -= 0.8
    bp[:, 16, 0] -= 0.8
    betas = np.zeros((n, 10))
    transl = np.array([0.0, 0.3, depth]) + rng.normal(0, 0.01, (n, 3))
    rest = al.rest_joints_of(body_model, betas)
    rotmats = body_model.full_pose_rotmats(torch.from_numpy(go), torch.from_numpy(bp.reshape(n, 63)))
    _, joints = body_model.joints_forward(rotmats, torch.from_numpy(rest), torch.from_numpy(transl))
    return {"global_orient": go, "body_pose": bp, "transl": transl}, rest, joints.numpy()


def _targets(joints, camera, scale, focal, centre):
    """Pose (N, 6, 2) and hand (N, 2, 16, 2) px of the true joints through a known camera."""
    n = len(joints)
    cam = torch.from_numpy(np.column_stack([scale, np.tile(centre, (n, 1))]))
    f = torch.from_numpy(np.tile([focal, focal], (n, 1)).astype(np.float64))
    c = torch.from_numpy(np.tile(centre, (n, 1)).astype(np.float64))
    uv = project(torch.from_numpy(joints), cam, f, c, camera).numpy()
    pose = uv[:, list(ix.SUPERVISED_SMPLX)]
    hand = np.stack([uv[:, list(ix.HAND_JOINTS[s])] for s in SIDES], axis=1)
    return pose, hand


def _fit(params, rest, joints, camera, scale, focal0, pose_uv, hand_uv, dtype, **weights):
    n = len(rest)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).to(dtype)
    transl = params["transl"].copy()
    transl[:, 2] = focal0 / scale
    return af.fit_arm_chains(
        t(params["global_orient"]), t(params["body_pose"]), t(rest), t(transl), t(scale),
        t(np.tile([320.0, 240.0], (n, 1))), t(np.full(n, focal0)), camera, pose_uv, np.full((n, 6), 0.9), hand_uv,
        np.full((n, 2), 0.9), ac.hand_offsets(joints), np.zeros(n, np.int64), np.array([focal0]),
        arm_weights(**{"iterations": 200, **weights}))


def _perturb(params, seed, collar=0.1, shoulder=0.2, elbow=0.25):
    rng = np.random.default_rng(seed)
    out = {k: v.copy() for k, v in params.items()}
    n = len(out["body_pose"])
    out["body_pose"][:, list(ix.COLLAR_BODY_ROWS)] += rng.normal(0, collar, (n, 2, 3))
    out["body_pose"][:, list(ix.SHOULDER_BODY_ROWS)] += rng.normal(0, shoulder, (n, 2, 3))
    out["body_pose"][:, list(ix.ELBOW_BODY_ROWS)] += rng.normal(0, elbow, (n, 2, 3))
    return out


def _reprojection(body_model, body_pose, params, rest, transl, camera, scale, focal, pose_uv, hand_uv):
    """Mean px error of the fitted chain against the targets (the hand hung from the fitted wrist)."""
    n = len(rest)
    rotmats = body_model.full_pose_rotmats(torch.from_numpy(params["global_orient"]),
                                           torch.from_numpy(np.asarray(body_pose, np.float64).reshape(n, 63)))
    _, joints = body_model.joints_forward(rotmats, torch.from_numpy(rest), torch.from_numpy(transl))
    pose, hand = _targets(joints.numpy(), camera, scale, focal, np.array([320.0, 240.0]))
    return (float(np.linalg.norm(pose - pose_uv, axis=-1).mean()),
            float(np.linalg.norm(hand[..., :1, :] - hand_uv[..., :1, :], axis=-1).mean()))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_weak_perspective_fit_recovers_the_arms_in_the_image(body_model, dtype):
    params, rest, joints = _scene(body_model)
    scale, focal = np.full(len(rest), 600.0), 540.0
    pose_uv, hand_uv = _targets(joints, "weak_perspective", scale, focal, np.array([320.0, 240.0]))
    start = _perturb(params, seed=1)
    before = _reprojection(body_model, start["body_pose"], params, rest, params["transl"], "weak_perspective",
                           scale, focal, pose_uv, hand_uv)
    fit = _fit(start, rest, joints, "weak_perspective", scale, focal, pose_uv, hand_uv, dtype, reg=0.01,
               collar=0.04)
    after = _reprojection(body_model, fit["body_pose"], params, rest, fit["transl"], "weak_perspective",
                          fit["scale"], focal, pose_uv, hand_uv)
    assert after[0] < 0.15 * before[0] and after[0] < 2.0, (before, after)
    assert after[1] < 0.15 * before[1] and after[1] < 2.0, (before, after)
    # Weak perspective: the camera keeps the torso's scale and the root does not move.
    np.testing.assert_allclose(fit["scale"], scale, rtol=1e-6)
    np.testing.assert_allclose(fit["transl"][:, :2], params["transl"][:, :2], atol=1e-6)
    # Only collars, shoulders and elbows change.
    changed = np.flatnonzero(np.abs(fit["body_pose"] - start["body_pose"]).max(axis=(0, 2)) > 1e-7)
    assert set(changed) <= set(ix.COLLAR_BODY_ROWS + ix.SHOULDER_BODY_ROWS + ix.ELBOW_BODY_ROWS), changed


def test_perspective_fit_estimates_the_focal_length_from_the_hands(body_model):
    """Hands 0.3-0.5 m nearer than the torso, seen through a 420 px pinhole; the fit starts at 700 px (the torso
    alone cannot tell: at fixed s px/m the root's image does not depend on f) and the hands' 2D sizes pull it
    back to the truth."""
    params, rest, joints = _scene(body_model, n=40, depth=0.8)
    f_true, f0 = 420.0, 700.0
    z = params["transl"][:, 2]
    scale = f_true / z
    pose_uv, hand_uv = _targets(joints, "perspective", scale, f_true, np.array([320.0, 240.0]))
    fit = _fit(params, rest, joints, "perspective", scale, f0, pose_uv, hand_uv, torch.float64, focal=0.01)
    err_before, err_after = abs(math.log(f0 / f_true)), abs(math.log(float(fit["focal"][0]) / f_true))
    assert err_after < 0.25 * err_before, (fit["focal"][0], f_true)
    np.testing.assert_allclose(fit["transl"][:, 2], fit["focal"] / fit["scale"], rtol=1e-6)
    assert np.ptp(fit["focal"]) == 0.0  # one focal length per video


def test_frames_without_targets_keep_their_pose_and_camera(body_model):
    params, rest, joints = _scene(body_model, n=6)
    n, scale = len(rest), np.full(6, 600.0)
    pose_uv, hand_uv = _targets(joints, "weak_perspective", scale, 540.0, np.array([320.0, 240.0]))
    start = _perturb(params, seed=2)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a))
    pose_w = np.full((n, 6), 0.9)
    hand_w = np.full((n, 2), 0.9)
    pose_w[:3] = 0.0
    hand_w[:3] = 0.0
    transl = start["transl"].copy()
    transl[:, 2] = 540.0 / scale
    fit = af.fit_arm_chains(t(start["global_orient"]), t(start["body_pose"]), t(rest), t(transl), t(scale),
                            t(np.tile([320.0, 240.0], (n, 1))), t(np.full(n, 540.0)), "weak_perspective", pose_uv,
                            pose_w, hand_uv, hand_w, ac.hand_offsets(joints), np.zeros(n, np.int64),
                            np.array([540.0]), arm_weights(iterations=20))
    np.testing.assert_array_equal(fit["body_pose"][:3], start["body_pose"][:3])
    np.testing.assert_array_equal(fit["transl"][:3], transl[:3])
    assert np.abs(fit["body_pose"][3:] - start["body_pose"][3:]).max() > 1e-4


def test_hand_targets_at_scale_undo_a_nearer_hand():
    """Landmarks of the avatar's own hand drawn 2.3x larger about its wrist (a hand nearer the camera) are scaled
    back exactly onto the avatar's projection."""
    g = torch.Generator().manual_seed(0)
    off = torch.randn(5, 2, 16, 3, generator=g, dtype=torch.float64) * 0.04
    off[..., 0, :] = 0.0
    scale = torch.full((5,), 700.0, dtype=torch.float64)
    wrist_uv = torch.randn(5, 2, 1, 2, generator=g, dtype=torch.float64) * 50 + 300
    avatar = wrist_uv + off[..., :2] * 700.0
    seen = wrist_uv + 2.3 * off[..., :2] * 700.0
    torch.testing.assert_close(ev.hand_targets_at_scale(seen, off, scale), avatar)


@pytest.mark.parametrize("method", al.FOREARM_METHODS)
def test_arms_refinement_keeps_the_wrist_and_puts_the_hand_on_the_hand(body_model, method):
    """Through the operator: the hand estimator's landmarks pull the hand onto the image, the wrists keep the
    hand estimator's global rotation exactly (< 1e-5 rad) and the wrist twist stays zero (swing_twist)."""
    aligned, hands, truth = _perturbed_case(body_model)
    keypoints = make_keypoints(truth, noise_px=0.5)
    joints = _truth_joints(truth, body_model)
    inputs = {"aligned": aligned, "keypoints": keypoints, "hands": hands}
    out = {j: run_operator(rf.RefineOperator, body_model, inputs,
                           refine={"joints": j, "iterations": 200, "weight_reg": 0.05},
                           align={"forearm": method, "forearm_twist_limit_deg": 180.0})
           for j in ("shoulders", "arms")}
    from tamaththul3d.operators import image_agreement as ia

    def hand_px(table):
        uv = ia.project_points(ia.table_joints(table, body_model), table)
        return float(np.mean([np.linalg.norm(uv[:, list(ix.HAND_JOINTS[s])]
                                             - _hand_landmarks(joints, s)[:, list(ix.MANO_FROM_MEDIAPIPE)],
                                             axis=-1).mean() for s in SIDES]))

    assert hand_px(out["arms"]) < 0.3 * hand_px(aligned), (hand_px(aligned), hand_px(out["arms"]))
    assert hand_px(out["arms"]) < 0.6 * hand_px(out["shoulders"])
    err = geodesic_distance(torch.from_numpy(aligned_wrist_glob(out["arms"])), torch.from_numpy(truth["target"]))
    assert float(err.max()) < 1e-5
    if method == "swing_twist":
        twist = np.stack([out["arms"].column(f"{s}_wrist_twist_rad").to_numpy() for s in SIDES], 1)
        assert np.abs(twist).max() < 1e-4
    xy = lambda t: np.linalg.norm(table_arm_points(t, truth)[:, 2:, :2] - true_arm_points(truth)[:, 2:, :2],
                                  axis=-1).mean()
    assert xy(out["arms"]) < 0.5 * xy(aligned), (xy(aligned), xy(out["arms"]))
    np.testing.assert_array_equal(schemas.column_to_numpy(out["arms"], "right_hand_pose"),
                                  schemas.column_to_numpy(aligned, "right_hand_pose"))


def test_arms_refinement_without_hands_uses_the_pose_keypoints_only(body_model):
    aligned, _, truth = _perturbed_case(body_model, n=20, seed=7)
    keypoints = make_keypoints(truth, noise_px=0.5)
    out = run_operator(rf.RefineOperator, body_model, {"aligned": aligned, "keypoints": keypoints},
                       refine={"joints": "arms", "iterations": 200})
    assert np.isfinite(schemas.column_to_numpy(out, "body_pose")).all()
    before = schemas.column_to_numpy(out, "reproj_error_initial_px").mean()
    after = schemas.column_to_numpy(out, "reproj_error_px").mean()
    assert after < 0.5 * before, (before, after)


def _posed(body_model, params, betas, body_pose=None, transl=None):
    """(glob (N, 55, 3, 3), joints (N, 55, 3)) of a scene's rotations on the rest skeleton of `betas` (N, 10)."""
    n = len(betas)
    pose = params["body_pose"] if body_pose is None else np.asarray(body_pose, np.float64)
    rotmats = body_model.full_pose_rotmats(torch.from_numpy(params["global_orient"]),
                                           torch.from_numpy(pose.reshape(n, 63)))
    glob, joints = body_model.joints_forward(rotmats, torch.from_numpy(al.rest_joints_of(body_model, betas)),
                                             None if transl is None else torch.from_numpy(transl))
    return glob, joints.numpy()


def test_hand_offsets_shape_jacobian_is_exact(body_model):
    """The hand offsets at betas + d minus those at betas equal the shape Jacobian times d (the rest skeleton is
    linear in the betas, FK linear in the rest skeleton at fixed rotations), against the slow route: two full
    forward passes."""
    params, _, _ = _scene(body_model, n=5, seed=4)
    rng = np.random.default_rng(0)
    betas = rng.normal(0, 0.5, (5, 10))
    d = rng.normal(0, 0.7, 10)
    glob, joints = _posed(body_model, params, betas)
    jac = ac.hand_offsets_shape_jacobian(glob, np.asarray(body_model.J_shapedirs[..., :10]))
    assert jac.shape == (5, 2, 16, 3, 10)
    slow = ac.hand_offsets(_posed(body_model, params, betas + d)[1]) - ac.hand_offsets(joints)
    np.testing.assert_allclose(jac @ d, slow, atol=1e-9)


def test_spread_frames_picks_evenly_within_each_video():
    groups = np.repeat([0, 1, 2], [40, 5, 30])
    active = np.ones(75, bool)
    active[45:60] = False                                  # video 2: 15 active frames
    sel = af.spread_frames(active, groups, 8)
    assert sel[:40].sum() == 8 and sel[40:45].all() and sel[45:].sum() == 8
    assert not (sel & ~active).any()
    picked = np.flatnonzero(sel[:40])
    assert picked[0] == 0 and np.diff(picked).min() >= 4   # spread, not clustered


def _shaped_scene(body_model, n: int, camera: str):
    """A signer whose arms are 5 % longer and hands 4 % smaller than the estimator's shape (betas 0) says (the
    stand-in's betas 3 and 8): (params, true betas, camera scale, focal, pose and hand targets of the true shape,
    betas0, the estimator's global rotations and joints, the shape directions (55, 3, 10))."""
    params, _, _ = _scene(body_model, n=n, depth=0.9)
    true_betas = np.zeros((n, 10))
    true_betas[:, 3], true_betas[:, 8] = 1.0, -0.7
    joints = _posed(body_model, params, true_betas, transl=params["transl"])[1]
    focal = 540.0
    scale = focal / params["transl"][:, 2] if camera == "perspective" else np.full(n, 600.0)
    pose_uv, hand_uv = _targets(joints, camera, scale, focal, np.array([320.0, 240.0]))
    betas0 = np.zeros((n, 10))
    glob0, joints0 = _posed(body_model, params, betas0)
    return (params, true_betas, scale, focal, pose_uv, hand_uv, betas0, glob0, joints0,
            np.array(body_model.J_shapedirs[..., :10], np.float64))


@pytest.mark.parametrize("camera", ["perspective", "weak_perspective"])
def test_shape_step_gives_the_arms_the_lengths_the_image_shows(body_model, camera):
    """The signer's arms 5 % longer and hands 4 % smaller than the estimator's shape says (the stand-in's betas 3
    and 8), everything else known: without the shape step no rotation can reach the elbows and the hands; with it
    (and a weak prior, as the other round trips weaken theirs) the arms land on the image and the fitted rest
    skeleton has the true bone lengths (shape from 16 of the 40 frames)."""
    n = 40
    params, true_betas, scale, focal, pose_uv, hand_uv, betas0, glob0, joints0, dirs = _shaped_scene(
        body_model, n, camera)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a))
    transl = params["transl"].copy()
    transl[:, 2] = focal / scale

    def fit(shape: bool):
        return af.fit_arm_chains(
            t(params["global_orient"]), t(params["body_pose"]), t(al.rest_joints_of(body_model, betas0)), t(transl),
            t(scale), t(np.tile([320.0, 240.0], (n, 1))), t(np.full(n, focal)), camera, pose_uv,
            np.full((n, 6), 0.9), hand_uv, np.full((n, 2), 0.9), ac.hand_offsets(joints0), np.zeros(n, np.int64),
            np.array([focal]), arm_weights(iterations=60, reg=0.01, collar=0.04, shape=1e-3,
                                        estimate_focal=False, estimate_shape=shape),
            torch.from_numpy(dirs), ac.hand_offsets_shape_jacobian(glob0, dirs), betas0, betas_std=np.ones(n))

    def reprojection(out):
        betas = betas0 + out["betas_delta"] if out["betas_delta"].size else betas0
        posed = _posed(body_model, params, betas, out["body_pose"], out["transl"])[1]
        pose, hand = _targets(posed, camera, out["scale"], focal, np.array([320.0, 240.0]))
        return (float(np.linalg.norm(pose - pose_uv, axis=-1).mean()),
                float(np.linalg.norm(hand - hand_uv, axis=-1).mean()), al.rest_joints_of(body_model, betas))

    without, with_shape = fit(False), fit(True)
    assert without["betas_delta"].shape == (n, 0)
    pose_without, hand_without, _ = reprojection(without)
    pose_with, hand_with, rest = reprojection(with_shape)
    assert pose_with < 0.3 * pose_without and pose_with < 1.0, (pose_without, pose_with)
    assert np.ptp(with_shape["betas_delta"], axis=0).max() == 0.0   # one shape per video
    # Upper arms and forearms; under the pinhole the hands too (wrist -> middle1). A weak camera cannot tell a
    # bigger hand from a nearer one, so there the hand landmarks are scaled to the avatar's hand (hand_targets_at_
    # scale) and carry no size.
    pairs = ((16, 18), (18, 20), (17, 19), (19, 21)) + (((20, 28), (21, 43)) if camera == "perspective" else ())
    bones = lambda r: np.stack([np.linalg.norm(r[:, b] - r[:, a], axis=-1) for a, b in pairs], -1)
    np.testing.assert_allclose(bones(rest), bones(al.rest_joints_of(body_model, true_betas)), atol=4e-3)
    if camera == "perspective":
        assert hand_with < 0.3 * hand_without and hand_with < 1.0, (hand_without, hand_with)
    else:
        assert hand_with < hand_without, (hand_without, hand_with)


def test_each_video_gets_the_shape_prior_of_its_own_estimators_uncertainty(body_model):
    """Two videos of the same signer, arms and hands longer than the estimator's shape says, fitted together: the
    one whose body table says its shape is sure (betas_std 0.02) keeps its betas, the unsure one (10) moves them,
    and each is the fit it gets alone (the prior is per video)."""
    n = 20
    params, _, scale, focal, pose_uv, hand_uv, betas0, glob0, joints0, dirs = _shaped_scene(body_model, n,
                                                                                           "perspective")
    rest0 = al.rest_joints_of(body_model, betas0)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a))                               # noqa: E731
    twice = lambda a: np.concatenate([a, a])                                              # noqa: E731

    def fit(videos: int, betas_std: np.ndarray):
        k = videos
        rep = (lambda a: twice(a)) if k == 2 else (lambda a: a)
        transl = params["transl"].copy()
        transl[:, 2] = focal / scale
        return af.fit_arm_chains(
            t(rep(params["global_orient"])), t(rep(params["body_pose"])), t(rep(rest0)), t(rep(transl)),
            t(rep(scale)), t(np.tile([320.0, 240.0], (k * n, 1))), t(np.full(k * n, focal)), "perspective",
            rep(pose_uv), np.full((k * n, 6), 0.9), rep(hand_uv), np.full((k * n, 2), 0.9),
            rep(ac.hand_offsets(joints0)), np.repeat(np.arange(k), n), np.full(k, focal),
            arm_weights(iterations=40, estimate_focal=False, shape=1.0),
            torch.from_numpy(dirs), rep(ac.hand_offsets_shape_jacobian(glob0, dirs)), rep(betas0),
            betas_std=betas_std)

    both = fit(2, np.repeat([0.02, 10.0], n))
    sure, unsure = both["betas_delta"][0], both["betas_delta"][n]
    assert np.abs(sure).max() < 0.01 and np.abs(unsure).max() > 0.3, (sure, unsure)
    for rows, std in ((slice(0, n), 0.02), (slice(n, 2 * n), 10.0)):
        alone = fit(1, np.full(n, std))
        np.testing.assert_allclose(both["betas_delta"][rows], alone["betas_delta"], atol=2e-4)
        np.testing.assert_allclose(both["body_pose"][rows], alone["body_pose"], atol=2e-4)
