"""The damped least-squares core shared by the fits (the arm fit, the arm pass over time, the finger pass, the
hand fits): damping of the normal equations, the Levenberg-Marquardt accept rule, the dense and banded steps, and
the elimination of parameters shared by a group of frames (one focal length and one shape per video).

Each fit linearises its own objective (closed-form Jacobians) and keeps its own loop: the arm fit and the arm pass
are Levenberg-Marquardt (a step is kept only where it lowers the objective, per video or for the whole shard), the
finger pass and the hand fits Gauss-Newton with a fixed small Levenberg shift (they start close and take a fixed
number of steps). What they share, written once here, is how a step is damped, solved and accepted.
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.linalg import solveh_banded

#: Levenberg-Marquardt: the damping's factor after an accepted step, and after a rejected one.
DAMPING_DECREASE = 0.3
DAMPING_INCREASE = 10.0


def levenberg_shift(diagonal_mean: torch.Tensor | float, relative: float) -> torch.Tensor | float:
    """The constant a Levenberg step adds to every diagonal entry of the normal equations: relative x (the mean
    diagonal + 1), so the damping follows the problem's scale and still pins a direction no term reaches."""
    return relative * (diagonal_mean + 1.0)


def marquardt(hessian: torch.Tensor, damping: torch.Tensor, ridge: float = 0.0) -> torch.Tensor:
    """hessian (..., P, P) + damping (...) x its own diagonal (Marquardt's scale-invariant damping), + ridge x I."""
    out = hessian + damping[..., None, None] * torch.diagonal(hessian, dim1=-2, dim2=-1).diag_embed()
    if ridge:
        out = out + ridge * torch.eye(hessian.shape[-1], dtype=hessian.dtype)
    return out


def next_damping(damping, accepted, low: float, high: float = float("inf")):
    """The Levenberg-Marquardt rule: after an accepted step the damping x DAMPING_DECREASE (at least `low`), after a
    rejected one x DAMPING_INCREASE (at most `high`). damping, accepted: a float and a bool, or tensors (one damping
    per independently accepted group)."""
    if isinstance(damping, torch.Tensor):
        return torch.where(accepted, damping * DAMPING_DECREASE, damping * DAMPING_INCREASE).clamp(low, high)
    return max(damping * DAMPING_DECREASE, low) if accepted else min(damping * DAMPING_INCREASE, high)


def damped_gauss_newton_step(jac: torch.Tensor, res: torch.Tensor, relative_damping: float) -> torch.Tensor:
    """(N, P) the Gauss-Newton step of N independent problems with Jacobians jac (N, R, P) and residuals res (N, R),
    damped by `levenberg_shift` of each problem's mean diagonal: -(J^T J + d I)^-1 J^T r."""
    jtj = jac.transpose(-1, -2) @ jac
    damping = levenberg_shift(jtj.diagonal(dim1=-2, dim2=-1).mean(-1)[:, None, None], relative_damping) * torch.eye(
        jac.shape[-1], dtype=jac.dtype)
    return torch.linalg.solve(jtj + damping, -(jac.transpose(-1, -2) @ res[..., None]))[..., 0]


def banded_step(lower_bands: np.ndarray, gradient: np.ndarray) -> np.ndarray:
    """The step -A^-1 g of a symmetric positive definite banded system in LAPACK's lower layout
    (lower_bands[d, j] = A[j + d, j], already damped) and its gradient g: one banded Cholesky, O(T)."""
    return solveh_banded(lower_bands, -gradient, lower=True, check_finite=False)


def solve_shared(frame_hessian: torch.Tensor, frame_grad: torch.Tensor, cross_hessian: torch.Tensor,
                 shared_hessian: torch.Tensor, shared_grad: torch.Tensor, groups: torch.Tensor, num_groups: int,
                 shared_prior: torch.Tensor, shared_offset: torch.Tensor, shared_damping: torch.Tensor,
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """The step of a least-squares problem whose frames share parameters within groups, without forming it whole.

    Per frame m: its own P parameters and its group's Q shared ones, normal equations [[frame_hessian (m, P, P)
    (already damped), cross_hessian (m, P, Q)], [cross^T, shared_hessian (m, Q, Q)]] and gradients frame_grad (m, P),
    shared_grad (m, Q); groups (m,) int in [0, num_groups). The shared parameters have a Gaussian prior of precisions
    shared_prior (Q,), or (G, Q) per group, about shared_offset (G, Q) = their distance to the prior mean, and their
    own Marquardt damping shared_damping (G,). The frame blocks are eliminated by their Schur complement (bundle
    adjustment; smplfitter's lstsq_partial_share), so the cost is m small P x P solves and one Q x Q solve per group.
    Returns (frame step (m, P), shared step (G, Q)).
    """
    def group_sum(values: torch.Tensor) -> torch.Tensor:
        return torch.zeros((num_groups,) + values.shape[1:], dtype=values.dtype).index_add_(0, groups, values)

    solved = torch.linalg.solve(frame_hessian, torch.cat((frame_grad[..., None], cross_hessian), -1))
    a_g, a_b = solved[..., 0], solved[..., 1:]                                        # (m, P), (m, P, Q)
    schur = group_sum(shared_hessian - cross_hessian.transpose(-1, -2) @ a_b) + torch.diag_embed(shared_prior)
    rhs = group_sum(shared_grad - (cross_hessian.transpose(-1, -2) @ a_g[..., None])[..., 0]) \
        + shared_prior * shared_offset
    shared_step = -torch.linalg.solve(marquardt(schur, shared_damping), rhs[..., None])[..., 0]   # (G, Q)
    frame_step = -(a_g + (a_b @ shared_step[groups][..., None])[..., 0])
    return frame_step, shared_step
