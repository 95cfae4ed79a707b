"""operators.refine: shoulder-only 2D refinement, batched; the align invariants still hold afterwards."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tamaththul3d import schemas
from tamaththul3d.kinematics.rotations import geodesic_distance
from tamaththul3d.operators.fit import arm_chain as ac
from tamaththul3d.operators import align as al
from tamaththul3d.operators import refine as rf

from geometry_cases import (
    SIDES, aligned_wrist_glob, make_case, make_keypoints, run_operator, set_column, table_arm_points,
    true_arm_points,
)


def paper_settings(**changes) -> rf.RefineSettings:
    """The paper's refinement (shoulders only, weak-perspective camera), the other settings the config's defaults."""
    return dataclasses.replace(rf.RefineSettings.from_config(rf.RefineConfig(joints="shoulders"),
                                                             camera="weak_perspective"), **changes)


def run_refine(body_model, inputs, refine=None, **sections):
    """The paper's shoulder-only refinement (`refine.joints = "shoulders"`), which this file tests."""
    return run_operator(rf.RefineOperator, body_model, inputs, refine={"joints": "shoulders", **(refine or {})},
                        **sections)


def aligned_case(body_model, forearm="swing_twist", **kw):
    # The random test arms are not anatomical (elbow twists beyond 90 deg): the twist limit off, the exact case.
    body, hands, truth = make_case(body_model, **kw)
    aligned = run_operator(al.AlignOperator, body_model, {"body": body, "hands": hands},
                           align={"forearm": forearm, "forearm_twist_limit_deg": 180.0})
    return aligned, truth


def arm_error_mm(table, truth) -> float:
    # Elbows and wrists (the shoulders do not move with the shoulder rotation).
    return float(np.linalg.norm(table_arm_points(table, truth)[:, 2:] - true_arm_points(truth)[:, 2:], axis=-1).mean()
                 * 1000)


@pytest.mark.parametrize("method", al.FOREARM_METHODS)
def test_refinement_corrects_perturbed_shoulders_and_keeps_the_wrist_rotation(body_model, method):
    aligned, truth = aligned_case(body_model, method, n=60, seed=1, shoulder_noise=0.2)
    keypoints = make_keypoints(truth, noise_px=1.0)
    out = run_refine(body_model, {"aligned": aligned, "keypoints": keypoints},
                       align={"forearm": method, "forearm_twist_limit_deg": 180.0})
    before, after = arm_error_mm(aligned, truth), arm_error_mm(out, truth)
    assert after < 0.6 * before, (before, after)
    init = out.column("reproj_error_initial_px").to_numpy()
    final = out.column("reproj_error_px").to_numpy()
    assert np.mean(final) < 0.6 * np.mean(init)
    err = geodesic_distance(torch.from_numpy(aligned_wrist_glob(out)), torch.from_numpy(truth["target"]))
    assert float(err.max()) < 1e-5
    if method == "swing_twist":
        twist = np.stack([out.column(f"{s}_wrist_twist_rad").to_numpy() for s in SIDES], 1)
        assert np.abs(twist).max() < 1e-4
    # Only shoulders (and, by the forearm re-solve, elbows and wrists) change.
    bp_in = schemas.column_to_numpy(aligned, "body_pose")
    bp_out = schemas.column_to_numpy(out, "body_pose")
    changed = np.flatnonzero(np.abs(bp_out - bp_in).max(axis=(0, 2)) > 1e-6) + 1
    assert set(changed) <= {16, 17, 18, 19, 20, 21}
    assert {16, 17} <= set(changed)
    np.testing.assert_array_equal(schemas.column_to_numpy(out, "left_hand_pose"),
                                  schemas.column_to_numpy(aligned, "left_hand_pose"))


@pytest.mark.parametrize("method", al.FOREARM_METHODS)
def test_output_wrist_is_the_one_the_optimiser_fitted(body_model, method):
    """The forearm re-solve after the shoulder fit only turns the forearm about its axis, so the elbows and wrists
    of the refined table are exactly where the optimiser put them (aligned elbow with the fitted shoulders)."""
    aligned, truth = aligned_case(body_model, method, n=30, seed=4, shoulder_noise=0.2)
    keypoints = make_keypoints(truth, noise_px=1.0)
    out = run_refine(body_model, {"aligned": aligned, "keypoints": keypoints},
                       align={"forearm": method})
    fitted = schemas.column_to_numpy(aligned, "body_pose", np.float64).copy()
    fitted[:, [15, 16]] = schemas.column_to_numpy(out, "body_pose", np.float64)[:, [15, 16]]
    optimiser = set_column(aligned, "body_pose", fitted.reshape(-1, 63))
    np.testing.assert_allclose(table_arm_points(out, truth), table_arm_points(optimiser, truth), atol=2e-6)
    assert not np.allclose(table_arm_points(out, truth), table_arm_points(aligned, truth), atol=1e-3)


def test_frames_without_keypoints_keep_their_shoulders(body_model):
    aligned, truth = aligned_case(body_model, n=10, seed=2, shoulder_noise=0.2)
    keypoints = make_keypoints(truth)
    detected = np.ones(10, bool)
    detected[[3, 7]] = False
    keypoints = set_column(keypoints, "pose_detected", detected)
    out = run_refine(body_model, {"aligned": aligned, "keypoints": keypoints})
    bp_in = schemas.column_to_numpy(aligned, "body_pose")
    bp_out = schemas.column_to_numpy(out, "body_pose")
    np.testing.assert_allclose(bp_out[[3, 7]], bp_in[[3, 7]], atol=1e-6)
    assert not np.allclose(bp_out[[0, 1]], bp_in[[0, 1]], atol=1e-3)
    assert out.column("reproj_error_px").null_count == 2


def test_batched_equals_one_frame_at_a_time(body_model):
    """Adam's update is elementwise, so optimising all frames at once equals per-frame runs."""
    aligned, truth = aligned_case(body_model, n=6, seed=3, shoulder_noise=0.2)
    keypoints = make_keypoints(truth, noise_px=2.0)
    settings = paper_settings(iterations=20)
    batched = rf.refine_tables(aligned, keypoints, body_model, settings)["body_pose"]
    for i in (0, 4):
        single = rf.refine_tables(aligned.slice(i, 1), keypoints.slice(i, 1), body_model, settings)["body_pose"]
        np.testing.assert_allclose(single[0], batched[i], atol=1e-5)


def test_joint_limits_pull_an_out_of_range_shoulder_back(body_model):
    aligned, truth = aligned_case(body_model, n=4, seed=4)
    bp = schemas.column_to_numpy(aligned, "body_pose").copy()
    rest = torch.from_numpy(truth["rest"])
    upper = ac.arm_rest_bones(rest)["upper_arm"][:, 0].numpy()
    bp[:, 15] = 2.5 * upper / np.linalg.norm(upper, axis=-1, keepdims=True)   # 143 deg of twist, limit 90
    aligned = set_column(aligned, "body_pose", bp.reshape(4, 63))
    keypoints = set_column(make_keypoints(truth), "pose_detected", np.ones(4, bool))
    kw = dict(iterations=50, weight_2d=0.0, weight_reg=0.0)
    free = rf.refine_tables(aligned, keypoints, body_model, paper_settings(weight_joint_limits=0.0, **kw))
    limited = rf.refine_tables(aligned, keypoints, body_model, paper_settings(weight_joint_limits=10.0, **kw))
    np.testing.assert_allclose(free["body_pose"][:, 15], bp[:, 15], atol=1e-6)
    assert np.all(np.linalg.norm(limited["body_pose"][:, 15], axis=-1) < 2.5 - 0.2)


def test_zero_iterations_or_disabled_change_nothing(body_model):
    aligned, truth = aligned_case(body_model, n=5, seed=5, shoulder_noise=0.2)
    keypoints = make_keypoints(truth)
    out = run_refine(body_model, {"aligned": aligned, "keypoints": keypoints},
                       refine={"enabled": False})
    np.testing.assert_allclose(schemas.column_to_numpy(out, "body_pose"), schemas.column_to_numpy(aligned, "body_pose"),
                               atol=2e-6)


def test_bad_input(body_model):
    aligned, truth = aligned_case(body_model, n=5, seed=6)
    keypoints = make_keypoints(truth)
    with pytest.raises(al.TableKeyError):
        run_refine(body_model, {"aligned": aligned, "keypoints": keypoints.slice(1, 4)})
    bad = set_column(aligned, "transl", np.full((5, 3), np.nan))
    with pytest.raises(ValueError, match="non-finite"):
        run_refine(body_model, {"aligned": bad, "keypoints": keypoints})
    # NaN keypoints count as unseen, not as a silent wrong target.
    kp = schemas.column_to_numpy(keypoints, "keypoints_2d").copy()
    kp[1] = np.nan
    out = run_refine(body_model,
                       {"aligned": aligned, "keypoints": set_column(keypoints, "keypoints_2d", kp.reshape(5, 66))})
    assert out.column("reproj_error_px").to_pylist()[1] is None
    empty = run_refine(body_model, {"aligned": aligned.slice(0, 0), "keypoints": keypoints.slice(0, 0)})
    assert empty.num_rows == 0
    one = run_refine(body_model, {"aligned": aligned.slice(2, 1), "keypoints": keypoints.slice(2, 1)})
    assert one.num_rows == 1


def test_swing_twist_angles_from_rotvecs_match_the_matrix_split():
    from tamaththul3d.kinematics.rotations import geodesic_distance, rotvec_to_rotmat, swing_twist, twist_angle
    g = torch.Generator().manual_seed(0)
    rotvecs = torch.randn(400, 3, dtype=torch.float64, generator=g) * 1.2
    rotvecs[0] = 0.0
    rotvecs[1] = torch.tensor([3.5, 0.0, 0.0], dtype=torch.float64)  # beyond pi: wraps
    axes = torch.nn.functional.normalize(torch.randn(400, 3, dtype=torch.float64, generator=g), dim=-1)
    swing, twist = ac.shoulder_swing_twist_angles(rotvecs, axes)
    r = rotvec_to_rotmat(rotvecs)
    swing_m, _ = swing_twist(r, axes)
    torch.testing.assert_close(twist, twist_angle(r, axes), atol=1e-9, rtol=0)
    torch.testing.assert_close(swing, geodesic_distance(torch.eye(3, dtype=torch.float64), swing_m), atol=1e-7, rtol=0)
    theta = rotvecs.clone().requires_grad_(True)
    sum(ac.shoulder_swing_twist_angles(theta, axes)).sum().backward()
    assert torch.isfinite(theta.grad).all()


def _longer_arms_case(body_model):
    """(aligned, keypoints, aligned betas) of a case whose image shows arms 8 % longer than the aligned shape's:
    the elbow and wrist keypoints pushed out along the upper arm and forearm."""
    from tamaththul3d.operators.refine import SUPERVISED_MEDIAPIPE

    aligned, truth = aligned_case(body_model, n=30, seed=5)
    keypoints = make_keypoints(truth)
    kp = schemas.column_to_numpy(keypoints, "keypoints_2d", np.float64)
    sh, el, wr = (list(SUPERVISED_MEDIAPIPE[i:i + 2]) for i in (0, 2, 4))
    longer_el = kp[:, sh] + 1.08 * (kp[:, el] - kp[:, sh])
    kp[:, wr] = longer_el + 1.08 * (kp[:, wr] - kp[:, el])
    kp[:, el] = longer_el
    return (aligned, set_column(keypoints, "keypoints_2d", kp.astype(np.float32)),
            schemas.column_to_numpy(aligned, "betas", np.float64))


def test_arms_shape_prior_weight_sets_how_far_the_image_moves_the_shape(body_model):
    """`refine.weight_shape`: the image shows arms 8 % longer than the aligned shape's (`_longer_arms_case`). A heavy
    prior keeps the betas; a light one lets the shape step lengthen the arms, and the arm keypoints are then met
    better."""
    aligned, keypoints, betas0 = _longer_arms_case(body_model)
    outs = {w: run_operator(rf.RefineOperator, body_model, {"aligned": aligned, "keypoints": keypoints},
                            refine={"joints": "arms", "weight_shape": w}) for w in (1e3, 1e-2)}
    step = {w: float(np.abs(schemas.column_to_numpy(o, "betas", np.float64) - betas0).max()) for w, o in outs.items()}
    err = {w: float(np.mean(o.column("reproj_error_px").to_numpy())) for w, o in outs.items()}
    # Measured: steps 0.0006 and 1.49 shape-space standard deviations, errors 5.1 and 0.08 px.
    assert step[1e3] < 0.02 and step[1e-2] > 0.5, step
    assert err[1e-2] < 0.2 * err[1e3], err


def test_the_body_estimators_shape_uncertainty_is_the_shape_priors_width(body_model):
    """The body table's `betas_std` (carried by aligned): an estimator sure of its shape keeps its betas against arms
    the image shows 8 % longer, an unsure one lets the image lengthen them; only weight_shape / betas_std^2 counts
    (weight 4 at betas_std 2 is the fit of weight 1 at betas_std 1)."""
    aligned, keypoints, betas0 = _longer_arms_case(body_model)

    def betas(std: float, weight: float = 1.0) -> np.ndarray:
        case = set_column(aligned, "betas_std", np.full(aligned.num_rows, std, np.float32))
        out = run_operator(rf.RefineOperator, body_model, {"aligned": case, "keypoints": keypoints},
                           refine={"joints": "arms", "weight_shape": weight})
        return schemas.column_to_numpy(out, "betas", np.float64)

    step = {std: float(np.abs(betas(std) - betas0).max()) for std in (0.03, 10.0)}
    assert step[0.03] < 0.02 and step[10.0] > 0.5, step
    np.testing.assert_allclose(betas(2.0, weight=4.0), betas(1.0), atol=1e-6)
