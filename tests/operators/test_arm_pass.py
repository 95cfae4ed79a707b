"""operators.fit.arm_pass: the smoother's arm image pass (its Gauss-Newton normal equations against autograd on the
directly evaluated objective, the banded layout, and a synthetic round trip under both cameras and dtypes)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from tamaththul3d.kinematics.rotations import rotvec_to_rotmat
from tamaththul3d.operators.fit import temporal as tp
from tamaththul3d.operators.fit import arm_pass as si
from tamaththul3d.operators.fit import depth_terms as dt

CAMERAS = ("perspective", "weak_perspective")


def make_problem(n: int, camera: str, fit_wrists: bool, k_hand: int = 16, seed: int = 0,
                 lambdas=(0.0, 2.0, 10.0), segments: int = 2, noise_px: float = 0.0, stencils=None,
                 depth: bool = False, surfaces: bool = False):
    """A signer 2.5 m from an 800 px pinhole (or the weak camera of the same scale, 320 px/m), both arms moving;
    the targets are the truth's projections (+ noise), each hand landmark with its own weight; with `depth`, each
    wrist also a ray target 5 cm off its truth (ray std 2 cm; frame 0 without); with `surfaces`, a contact and
    non-penetration samples (below). Returns (problem at the start, truth (sh, el, turn))."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 30.0
    f64 = torch.float64
    collar = rotvec_to_rotmat(torch.from_numpy(rng.normal(size=(1, 2, 3)) * 0.1).expand(n, 2, 3).contiguous())
    shoulder = torch.from_numpy(np.broadcast_to([[[0.18, 0.25, 2.5], [-0.18, 0.25, 2.5]]], (n, 2, 3)).copy())
    upper = torch.from_numpy(np.broadcast_to([[[0.28, 0, 0], [-0.28, 0, 0]]], (n, 2, 3)).copy())
    fore = torch.from_numpy(np.broadcast_to([[[0.25, 0, 0], [-0.25, 0, 0]]], (n, 2, 3)).copy())
    hand_off = torch.from_numpy(rng.normal(size=(1, 2, k_hand, 3)) * 0.04).expand(n, 2, k_hand, 3).contiguous()
    hand_off[:, :, 0] = 0.0                                           # the wrist itself
    wave = np.sin(2 * np.pi * 0.8 * t)[:, None, None]
    truth_sh = torch.from_numpy(0.5 * wave * rng.normal(size=(1, 2, 3)) + 0.3 * rng.normal(size=(1, 2, 3)))
    truth_el = torch.from_numpy(0.6 * wave * rng.normal(size=(1, 2, 3)) + 0.3 * rng.normal(size=(1, 2, 3)))
    truth_turn = torch.from_numpy(0.3 * wave * rng.normal(size=(1, 2, 3))) if fit_wrists else torch.zeros(n, 2, 3,
                                                                                                          dtype=f64)
    cam = torch.tensor([[320.0, 320.0, 240.0]], dtype=f64).expand(n, 3).contiguous()
    focal = torch.full((n, 2), 800.0, dtype=f64)
    principal = torch.tensor([[320.0, 240.0]], dtype=f64).expand(n, 2).contiguous()
    segment = np.repeat(np.arange(segments), -(-n // segments))[:n]
    base = dict(collar_glob=collar, shoulder_pos=shoulder, upper_arm=upper, forearm=fore, hand_off=hand_off,
                cam=cam, focal=focal, principal=principal, camera=camera, segment=segment,
                lambdas=tuple(lambdas), temporal_hand=si.TEMPORAL_HAND if k_hand > 5 else tuple(range(k_hand)),
                fit_wrists=fit_wrists, stencils=stencils)
    zeros2, zeros3 = torch.zeros(n, 2, 2, dtype=f64), torch.zeros(n, 2, 3, dtype=f64)
    probe = si.ArmPassProblem(shoulder_uv=zeros2, elbow_uv=zeros2, wrist_uv=zeros2, pose_w=zeros3,
                              hand_uv=torch.zeros(n, 2, k_hand, 2, dtype=f64),
                              hand_w=torch.zeros(n, 2, k_hand, dtype=f64),
                              theta_sh0=truth_sh, theta_el0=truth_el, **base)
    chain = si.arm_chain(probe, truth_sh, truth_el, truth_turn)
    uv = si._project(probe, torch.cat((shoulder[:, :, None], chain["elbow"][:, :, None], chain["wrist"][:, :, None],
                                       chain["hand"]), dim=2))
    uv = uv + torch.from_numpy(rng.normal(size=uv.shape) * noise_px)
    start_sh = truth_sh + torch.from_numpy(rng.normal(size=(n, 2, 3)) * 0.15)
    start_el = truth_el + torch.from_numpy(rng.normal(size=(n, 2, 3)) * 0.15)
    # Weights as the pass gives them: confidence (and score) / s^2, i.e. metres at the signer.
    inv_s2 = 1.0 / 320.0 ** 2
    problem = si.ArmPassProblem(shoulder_uv=uv[:, :, 0], elbow_uv=uv[:, :, 1], wrist_uv=uv[:, :, 2],
                                pose_w=torch.from_numpy(rng.uniform(0.5, 1.0, size=(n, 2, 3)) * inv_s2),
                                hand_uv=uv[:, :, 3:],
                                hand_w=torch.from_numpy(rng.uniform(0.5, 1.0, (n, 2, k_hand)) * inv_s2),
                                theta_sh0=start_sh, theta_el0=start_el, **base)
    if depth:
        from dataclasses import replace

        from tamaththul3d.operators.fit.depth_terms import ray_targets
        position = chain["wrist"] + torch.from_numpy(rng.normal(size=(n, 2, 3)) * 0.05)
        position[0] = float("nan")
        target, row = ray_targets(position, torch.full((n, 2), 0.02, dtype=f64), focal[:, :1], focal[:, :1], 0.05)
        problem = replace(problem, depth_target=target, depth_row=row)
    if surfaces:
        from dataclasses import replace

        # A touched surface 3 cm behind each wrist's truth (frames 1 on, both sides) and a surface 1 cm in front
        # of it that the hand's points enter (normals towards the camera), both fixed in the camera frame.
        grid = torch.from_numpy(np.stack(np.meshgrid(np.linspace(-0.05, 0.05, 6), np.linspace(-0.05, 0.05, 6)),
                                         -1).reshape(-1, 2))
        def plane(dz):
            w = chain["wrist"][:, :, None]
            return torch.cat((w[..., :2] + grid, w[..., 2:] + dz + 0.0 * grid[..., :1]), -1)  # (N, 2, 36, 3)
        hand_pts = torch.from_numpy(rng.normal(size=(n, 2, 8, 3)) * 0.02)
        contact = {"hand": hand_pts, "surface": plane(0.03), "other": torch.zeros(n, 2, dtype=torch.bool),
                   "inv_std": torch.full((n, 2), 1.0 / 0.008, dtype=f64), "core": torch.full((n, 2), 3.0, dtype=f64),
                   "radius": torch.tensor(0.008, dtype=f64)}
        contact["inv_std"][0] = 0.0
        normals = torch.zeros(n, 2, 36, 3, dtype=f64)
        normals[..., 2] = -1.0
        penetration = {"hand": hand_pts, "surface": plane(-0.01), "other": torch.zeros(n, 2, 36, dtype=torch.bool),
                       "normals": normals, "std": torch.tensor(0.008, dtype=f64)}
        problem = replace(problem, contact=contact, penetration=penetration)
    return problem, (truth_sh, truth_el, truth_turn)


def dense_from_blocks(blocks: np.ndarray) -> np.ndarray:
    """The full symmetric H (2 N q, 2 N q), side-major then frame-major, from `normal_equations`' blocks."""
    _, n, _, q, _ = blocks.shape
    h = np.zeros((2, n, q, 2, n, q))
    for d in range(4):
        for t in range(n - d):
            for s in range(2):
                h[s, t + d, :, s, t, :] = blocks[d, t, s]
                h[s, t, :, s, t + d, :] = blocks[d, t, s].T
    return h.reshape(2 * n * q, 2 * n * q)


def stacked_residuals(problem, x: torch.Tensor) -> torch.Tensor:
    """The objective as one residual vector (cost = |r|^2) at the additive step x (N, 2, q) from the start: the
    direct definition the normal equations must match (J^T J and J^T r)."""
    n = x.shape[0]
    sh, el = problem.theta_sh0 + x[..., 0:3], problem.theta_el0 + x[..., 3:6]
    turn = x[..., 6:9] if problem.fit_wrists else torch.zeros(n, 2, 3, dtype=x.dtype)
    chain = si.arm_chain(problem, sh, el, turn)
    pose = torch.stack((chain["elbow"], chain["wrist"]), dim=2)
    r_pose = (si._project(problem, pose) - torch.stack((problem.elbow_uv, problem.wrist_uv), 2)) \
        * problem.pose_w[..., 1:, None].sqrt()
    r_hand = (si._project(problem, chain["hand"]) - problem.hand_uv) * problem.hand_w[..., None].sqrt()
    moving = torch.cat((chain["elbow"][:, :, None], chain["hand"][:, :, list(problem.temporal_hand)]), dim=2)
    seg = torch.from_numpy(problem.segment)
    parts = [r_pose.reshape(-1), r_hand.reshape(-1)]
    if problem.depth_row is not None:
        # whitened, then over s: one standard deviation costs what one pixel does
        parts.append((((chain["wrist"] - problem.depth_target) * problem.depth_row).sum(-1)
                      / problem.cam[:, :1]).reshape(-1))
    unit = 1.0 / problem.cam[:, :1]
    if problem.contact is not None:
        # Robust: the Gauss-Newton residual is the whitened gap times the square root of the Charbonnier's
        # reweighting, held fixed (iteratively reweighted least squares), so J^T J and J^T r are its surrogate's.
        c = problem.contact
        gap = dt.seen_over_gap(chain["wrist"][:, :, None] + c["hand"], c["surface"], float(c["radius"]))[0]
        whitened = torch.nan_to_num(gap) * c["inv_std"]
        irls = dt.charbonnier(whitened.detach(), c["core"])[1]
        parts.append((whitened * irls.sqrt() * unit).reshape(-1))
    if problem.penetration is not None:
        p = problem.penetration
        depth = dt.penetration_depths(chain["wrist"][:, :, None] + p["hand"], p["surface"], p["normals"])[0]
        parts.append((depth / p["std"] * unit[..., None]).reshape(-1))
    stencils = problem.stencils or {}
    for k, lam in enumerate(problem.lambdas):
        if lam > 0:
            parts.append((tp.point_differences(moving, seg, k + 1, stencils.get(k + 1)) * lam ** 0.5).reshape(-1))
    parts.append(((sh - problem.theta_sh0) * si.IMAGE_PASS_REG ** 0.5).reshape(-1))
    parts.append(((el - problem.theta_el0) * si.IMAGE_PASS_REG ** 0.5).reshape(-1))
    if problem.fit_wrists:
        parts.append((turn * si.WRIST_TURN_REG ** 0.5).reshape(-1))
    return torch.cat(parts)


def robust_contact_correction(problem, x: torch.Tensor) -> torch.Tensor:
    """The contact's Charbonnier cost (2 rho(r) over s^2) minus its reweighted square in `stacked_residuals`:
    their sum is the pass's objective."""
    if problem.contact is None:
        return torch.zeros((), dtype=x.dtype)
    n = x.shape[0]
    sh, el = problem.theta_sh0 + x[..., 0:3], problem.theta_el0 + x[..., 3:6]
    turn = x[..., 6:9] if problem.fit_wrists else torch.zeros(n, 2, 3, dtype=x.dtype)
    chain = si.arm_chain(problem, sh, el, turn)
    c = problem.contact
    gap = dt.seen_over_gap(chain["wrist"][:, :, None] + c["hand"], c["surface"], float(c["radius"]))[0]
    whitened = torch.nan_to_num(gap) * c["inv_std"]
    robust, irls = dt.charbonnier(whitened, c["core"])
    unit2 = 1.0 / problem.cam[:, :1] ** 2
    return ((2.0 * robust - irls.detach() * whitened ** 2) * unit2).sum()


@pytest.mark.parametrize("camera", CAMERAS)
@pytest.mark.parametrize("fit_wrists", (False, True))
@pytest.mark.parametrize("timed", (False, True))
def test_normal_equations_match_autograd_of_the_objective(camera, fit_wrists, timed):
    """timed: the differences at real frame times (smooth.difference_stencils): the first segment at 15 fps, the
    second at 60 fps with a dropped frame; timed runs also carry the wrists' depth rows, a contact (robust: the
    gradient is the Charbonnier cost's, the Hessian its reweighted surrogate's) and non-penetration rows."""
    from tamaththul3d.operators.smooth import difference_stencils

    n = 9
    times = np.r_[np.arange(5) / 15.0, 1.0 + np.array([0, 1, 3, 4]) / 60.0]
    problem, _ = make_problem(n, camera, fit_wrists, k_hand=16 if fit_wrists else 5, lambdas=(0.5, 2.0, 10.0),
                              stencils=difference_stencils(times) if timed else None, depth=timed,
                              surfaces=timed)
    q = problem.unknowns
    # A state away from the start, so that the priors and every rotation-vector Jacobian are exercised.
    x0 = torch.from_numpy(np.random.default_rng(3).normal(size=(n, 2, q)) * 0.1)
    sh, el = problem.theta_sh0 + x0[..., 0:3], problem.theta_el0 + x0[..., 3:6]
    turn = x0[..., 6:9] if fit_wrists else torch.zeros(n, 2, 3, dtype=torch.float64)
    blocks, g = si.normal_equations(problem, sh, el, turn)
    r = stacked_residuals(problem, x0)
    # The cost twin and the objective agree (the robust contact enters the objective as its Charbonnier), and
    # the normal equations' gradient is the objective's (halved).
    x = x0.clone().requires_grad_(True)
    objective = (stacked_residuals(problem, x) ** 2).sum() + robust_contact_correction(problem, x)
    assert si.image_pass_cost(problem, sh, el, turn) == pytest.approx(float(objective.detach()) + float(
        (problem.pose_w[..., 0] * ((si._project(problem, problem.shoulder_pos[:, :, None])[:, :, 0]
                                    - problem.shoulder_uv) ** 2).sum(-1)).sum()), rel=1e-10)
    grad = torch.autograd.grad(objective, x)[0].permute(1, 0, 2).reshape(-1).numpy()
    np.testing.assert_allclose(g.transpose(1, 0, 2).reshape(-1), 0.5 * grad, rtol=1e-7, atol=1e-12)
    jac = torch.autograd.functional.jacobian(lambda x: stacked_residuals(problem, x), x0)   # (R, N, 2, q)
    jac = jac.permute(0, 2, 1, 3).reshape(r.shape[0], 2 * n * q).numpy()                # side-major columns
    np.testing.assert_allclose(dense_from_blocks(blocks), jac.T @ jac, rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(g.transpose(1, 0, 2).reshape(-1), jac.T @ r.numpy(), rtol=1e-7, atol=1e-12)
    # LAPACK's lower layout holds the same matrix.
    lower = si._lower_band(blocks)
    dense = np.zeros((2 * n * q,) * 2)
    for e in range(lower.shape[0]):
        idx = np.arange(2 * n * q - e)
        dense[idx + e, idx] = lower[e, :2 * n * q - e]
    np.testing.assert_allclose(np.tril(dense), np.tril(dense_from_blocks(blocks)), atol=1e-14)


@pytest.mark.parametrize("camera", CAMERAS)
def test_pass_recovers_the_arms_from_exact_targets(camera):
    """Exact 2D targets, a start 0.15 rad off per component, weak temporal terms: the solve lands on the image, up
    to the pull of the prior towards the start (IMAGE_PASS_REG: 0.1 rad weighs as much as ~1 px here)."""
    n = 40
    problem, truth = make_problem(n, camera, fit_wrists=True, lambdas=(0.0, 2e-3, 1e-2), seed=5)
    start = si.arm_chain(problem, problem.theta_sh0, problem.theta_el0, torch.zeros(n, 2, 3, dtype=torch.float64))
    sh, el, turn = si.solve_arm_pass(problem, problem.theta_sh0, problem.theta_el0,
                                     torch.zeros(n, 2, 3, dtype=torch.float64), iterations=20)
    chain = si.arm_chain(problem, sh, el, turn)
    truth_chain = si.arm_chain(problem, *truth)
    before = (si._project(problem, start["hand"]) - problem.hand_uv).norm(dim=-1).mean()
    after = (si._project(problem, chain["hand"]) - problem.hand_uv).norm(dim=-1).mean()
    wrist_px = (si._project(problem, chain["wrist"][:, :, None])[:, :, 0] - problem.wrist_uv).norm(dim=-1)
    assert before > 10.0
    assert after < 1.0 and float(wrist_px.mean()) < 1.0
    # 3D: the wrist lands within 2 cm of the truth on average (depth is what one view pins least).
    assert float((chain["wrist"] - truth_chain["wrist"]).norm(dim=-1).mean()) < 0.02


def test_pass_lowers_the_objective_and_reaches_a_stationary_point():
    n = 60
    problem, _ = make_problem(n, "perspective", fit_wrists=True, noise_px=2.0, seed=7)
    zero = torch.zeros(n, 2, 3, dtype=torch.float64)
    start_cost = si.image_pass_cost(problem, problem.theta_sh0, problem.theta_el0, zero)
    sh, el, turn = si.solve_arm_pass(problem, problem.theta_sh0, problem.theta_el0, zero, iterations=30)
    assert si.image_pass_cost(problem, sh, el, turn) < 0.05 * start_cost
    _, g0 = si.normal_equations(problem, problem.theta_sh0, problem.theta_el0, zero)
    _, g = si.normal_equations(problem, sh, el, turn)
    assert np.abs(g).max() < 1e-4 * np.abs(g0).max()


def test_temporal_terms_do_not_cross_segments():
    """No normal-equation block couples frames of two segments, and moving one segment's targets changes no
    other segment's gradient."""
    n = 30
    problem, _ = make_problem(n, "perspective", fit_wrists=True, lambdas=(1.0, 50.0, 200.0), seed=2, segments=3)
    zero = torch.zeros(n, 2, 3, dtype=torch.float64)
    blocks, g = si.normal_equations(problem, problem.theta_sh0, problem.theta_el0, zero)
    seg = problem.segment
    for d in (1, 2, 3):
        crossing = seg[d:] != seg[:-d]
        assert crossing.any()
        assert np.abs(blocks[d, :n - d][crossing]).max() == 0.0
        assert np.abs(blocks[d, :n - d][~crossing]).max() > 0.0
    moved = dict(problem.__dict__)
    shift = torch.zeros(n, 1, 1, dtype=torch.float64)
    shift[seg == 1] = 15.0
    moved["wrist_uv"] = problem.wrist_uv + shift
    moved["hand_uv"] = problem.hand_uv + shift[..., None]
    _, g_moved = si.normal_equations(si.ArmPassProblem(**moved), problem.theta_sh0, problem.theta_el0, zero)
    np.testing.assert_array_equal(g_moved[seg != 1], g[seg != 1])
    assert np.abs(g_moved[seg == 1] - g[seg == 1]).max() > 0.0
