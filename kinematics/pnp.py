"""Perspective-n-point: the pose (rotation and translation) of a rigid set of metric points seen in an image.

Pure functions over any batch shape `...` (torch, float64 recommended), no loop over the batch; the only loop
walks Levenberg-Marquardt iterations.

Model: camera-frame points P_k = R X_k + t (X_k (..., K, 3) metres in the object's own frame, R (..., 3, 3) object ->
camera, t (..., 3) metres: the camera-frame position of the object's origin), pinhole pixels
u_k = fx P_k,x / P_k,z + cx, v_k = fy P_k,y / P_k,z + cy (docs/contracts.md). `solve_pnp` minimises

    sum_k w_k |pi(R X_k + t) - obs_k|^2            (pixels^2)

over (R, t) from a start (R0, t0), with left increments R <- exp(omega) R, t <- t + delta (6 parameters).

Uncertainty: with the weights read as relative precisions (w = 1: a landmark of the common noise level), the noise
variance per coordinate is estimated from the residuals, sigma^2 = sum_k w_k |r_k|^2 / (2 K_w - 6) (K_w the points
with weight), and the covariance of (omega, t) is sigma^2 (J^T W J)^-1 at the solution (Gauss-Newton / Laplace).
Its (t, t) block is the covariance of the object's origin; `ray_std` projects it on the viewing ray. Both follow
from the image alone: a smaller object (fewer pixels per metre of depth) or noisier landmarks give a larger
covariance, without any tuned constant.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .rotations import cross_rows, rotvec_to_rotmat

#: Points are never projected from closer than this (metres); a fit whose points reach it has failed.
MIN_DEPTH_M = 0.02


@dataclass
class PnPFit:
    """Result of `solve_pnp`, batch shape `...`.

    rotmats (..., 3, 3) object -> camera; transl (..., 3) m, the camera-frame position of the object's origin;
    covariance (..., 6, 6) of (omega rad, t m) (NaN where not determined); sigma_px (...,) the residual noise
    estimate per image coordinate; rms_px (...,) the weighted rms reprojection error (px per point);
    converged (...,) bool: finite, enough points, in front of the camera, and the last step small.
    """
    rotmats: torch.Tensor
    transl: torch.Tensor
    covariance: torch.Tensor
    sigma_px: torch.Tensor
    rms_px: torch.Tensor
    converged: torch.Tensor

    @property
    def transl_covariance(self) -> torch.Tensor:
        """(..., 3, 3) m^2: covariance of `transl` (the rotation marginalised out)."""
        return self.covariance[..., 3:, 3:]


def project_points(points_cam: torch.Tensor, focal: torch.Tensor, principal: torch.Tensor) -> torch.Tensor:
    """(..., K, 2) px of camera-frame points (..., K, 3) m; focal, principal (..., 2) px."""
    depth = points_cam[..., 2:].clamp_min(MIN_DEPTH_M)
    return focal[..., None, :] * points_cam[..., :2] / depth + principal[..., None, :]


def projection_jacobian(points_cam: torch.Tensor, focal: torch.Tensor) -> torch.Tensor:
    """d pixel / d point (..., K, 2, 3) px/m of the pinhole at camera-frame points (..., K, 3) m."""
    z = points_cam[..., 2].clamp_min(MIN_DEPTH_M)
    fx, fy = focal[..., None, 0] / z, focal[..., None, 1] / z
    zero = torch.zeros_like(z)
    return torch.stack([torch.stack([fx, zero, -fx * points_cam[..., 0] / z], -1),
                        torch.stack([zero, fy, -fy * points_cam[..., 1] / z], -1)], -2)


def pose_jacobian(model_points: torch.Tensor, rotmats: torch.Tensor, transl: torch.Tensor, focal: torch.Tensor,
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """(camera-frame points (..., K, 3) m, d pixel / d (omega, t) (..., K, 2, 6)) at the pose (R, t).

    A left increment omega moves the point R X by omega x (R X) = -(R X) x omega; t moves it one to one."""
    rotated = model_points @ rotmats.transpose(-1, -2)
    points = rotated + transl[..., None, :]
    eye = torch.eye(3, dtype=points.dtype, device=points.device)
    # d P / d omega: column m is e_m x (R X), i.e. rows (R X) x e_m negated; cross_rows(a, rows) = a x row.
    d_omega = -cross_rows(rotated, eye.expand(*rotated.shape[:-1], 3, 3)).transpose(-1, -2)
    d_point = torch.cat([d_omega, eye.expand(*rotated.shape[:-1], 3, 3)], -1)            # (..., K, 3, 6)
    return points, projection_jacobian(points, focal) @ d_point


def _normal_equations(weights: torch.Tensor, jac: torch.Tensor, res: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """(J^T W J (..., 6, 6), J^T W r (..., 6)) of weights (..., K), jac (..., K, 2, 6), residuals (..., K, 2), with
    the K points' two image rows stacked (batched matmuls: einsum over these small axes is several times slower)."""
    rows = jac.flatten(-3, -2)                                                   # (..., 2K, 6)
    weighted = rows * weights.repeat_interleave(2, dim=-1)[..., None]
    return weighted.transpose(-1, -2) @ rows, (weighted.transpose(-1, -2) @ res.flatten(-2)[..., None])[..., 0]


#: A frame leaves the Levenberg-Marquardt loop once its proposed step is below this (radians, and relative to its
#: depth): the iterations left would move it by less than that, far below any landmark's precision.
STEP_TOLERANCE = 1e-10


def _levenberg_marquardt(xyz: torch.Tensor, obs: torch.Tensor, w: torch.Tensor, focal: torch.Tensor,
                         principal: torch.Tensor, rot: torch.Tensor, t: torch.Tensor, usable: torch.Tensor,
                         iterations: int, damping: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The iterations of `solve_pnp` on a flat batch B: xyz (B, K, 3), obs (B, K, 2), w (B, K), focal, principal
    (B, 2), the start rot (B, 3, 3) and t (B, 3), usable (B,). Each iteration works on the frames still moving
    (usable, and their last proposed step above STEP_TOLERANCE), so that converged frames cost nothing. Returns
    (rot, t)."""
    rot, t = rot.clone(), t.clone()
    lam = torch.full(usable.shape, damping, dtype=xyz.dtype)
    eye6 = torch.eye(6, dtype=xyz.dtype)

    def cost_of(r: torch.Tensor, tr: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        pts = xyz[a] @ r.transpose(-1, -2) + tr[..., None, :]
        res = project_points(pts, focal[a], principal[a]) - obs[a]
        return (w[a] * (res ** 2).sum(-1)).sum(-1)

    active = torch.nonzero(usable).reshape(-1)
    cost = torch.zeros(usable.shape, dtype=xyz.dtype)
    cost[active] = cost_of(rot[active], t[active], active)
    for _ in range(iterations):  # Levenberg-Marquardt iterations, never the batch
        if active.numel() == 0:
            break
        a = active
        points, jac = pose_jacobian(xyz[a], rot[a], t[a], focal[a])
        res = project_points(points, focal[a], principal[a]) - obs[a]                      # (A, K, 2)
        jtwj, jtwr = _normal_equations(w[a], jac, res)
        diag = torch.diag_embed(jtwj.diagonal(dim1=-2, dim2=-1))
        step = -torch.linalg.solve(jtwj + lam[a, None, None] * (diag + 1e-12 * eye6), jtwr)
        rot_new = rotvec_to_rotmat(step[..., :3]) @ rot[a]
        t_new = t[a] + step[..., 3:]
        cost_new = cost_of(rot_new, t_new, a)
        better = torch.isfinite(cost_new) & (cost_new <= cost[a]) & (t_new[..., 2] > MIN_DEPTH_M)
        rot[a] = torch.where(better[..., None, None], rot_new, rot[a])
        t[a] = torch.where(better[..., None], t_new, t[a])
        cost[a] = torch.where(better, cost_new, cost[a])
        lam[a] = torch.where(better, lam[a] / 10, lam[a] * 10).clamp(1e-9, 1e9)
        moving = (step[..., :3].norm(dim=-1) >= STEP_TOLERANCE) \
            | (step[..., 3:].norm(dim=-1) >= STEP_TOLERANCE * t[a, 2].abs())
        active = a[moving | ~torch.isfinite(step).all(-1)]   # a failed solve retries with more damping
    return rot, t


def solve_pnp(model_points: torch.Tensor, pixels: torch.Tensor, weights: torch.Tensor, focal: torch.Tensor,
              principal: torch.Tensor, init_rotmats: torch.Tensor, init_transl: torch.Tensor,
              iterations: int = 12, damping: float = 1e-3) -> PnPFit:
    """The pose (R, t) of rigid points seen at `pixels`, by Levenberg-Marquardt from (init_rotmats, init_transl).

    model_points: (..., K, 3) m, object frame; pixels: (..., K, 2) px (NaN where unseen: weight 0 there);
    weights: (..., K) >= 0 relative precisions (1 = the common noise level); focal, principal: (..., 2) px;
    init_rotmats (..., 3, 3), init_transl (..., 3) m: the start (e.g. the estimator's rotation and
    `operators.fit.camera.fit_translation`). A step is kept only where it lowers the cost (the damping then falls
    tenfold, else it grows tenfold). Fewer than 4 weighted points (6 parameters need more than 6 residuals) give
    NaN. Returns a PnPFit (module docstring for the covariance).
    """
    dtype = model_points.dtype
    if model_points.shape[-1] != 3 or pixels.shape[-1] != 2 or model_points.shape[:-1] != weights.shape:
        raise ValueError(f"solve_pnp needs model_points (..., K, 3), pixels (..., K, 2) and weights (..., K) with the "
                         f"same (..., K); got {tuple(model_points.shape)}, {tuple(pixels.shape)}, "
                         f"{tuple(weights.shape)}")
    focal, principal = focal.to(dtype), principal.to(dtype)
    seen = torch.isfinite(pixels).all(-1) & torch.isfinite(model_points).all(-1)
    w = torch.where(seen, weights.to(dtype).clamp_min(0), torch.zeros((), dtype=dtype))
    obs = torch.nan_to_num(pixels.to(dtype))
    xyz = torch.nan_to_num(model_points)
    count = (w > 0).sum(-1)
    usable = (count >= 4) & torch.isfinite(init_transl).all(-1) & torch.isfinite(init_rotmats).all((-1, -2))
    rot = torch.where(usable[..., None, None], init_rotmats.to(dtype), torch.eye(3, dtype=dtype))
    t = torch.where(usable[..., None], init_transl.to(dtype), torch.tensor([0.0, 0.0, 1.0], dtype=dtype))
    eye6 = torch.eye(6, dtype=dtype)
    batch = count.shape
    flat = [a.expand(*batch, *a.shape[len(a.shape) - tail:]).reshape(-1, *a.shape[len(a.shape) - tail:])
            for a, tail in ((xyz, 2), (obs, 2), (w, 1), (focal, 1), (principal, 1), (rot, 2), (t, 1))]
    rot, t = _levenberg_marquardt(*flat, usable.reshape(-1), iterations, damping)
    rot, t = rot.reshape(*batch, 3, 3), t.reshape(*batch, 3)
    points, jac = pose_jacobian(xyz, rot, t, focal)
    res = project_points(points, focal, principal) - obs
    jtwj, jtwr = _normal_equations(w, jac, res)
    wsum = w.sum(-1)
    dof = (2 * count - 6).clamp_min(1).to(dtype)
    sigma2 = (w * (res ** 2).sum(-1)).sum(-1) / dof
    # Relative weights: the noise level is that of weight 1; sigma2 above already includes the weights.
    info = torch.where(usable[..., None, None], jtwj, eye6)
    covariance = sigma2[..., None, None] * torch.linalg.inv(info)
    # Converged: the Gauss-Newton step left at the solution is below 1e-6 rad and 1e-6 of the depth.
    rest = -(torch.linalg.inv(info) @ jtwr[..., None])[..., 0]
    small = (rest[..., :3].norm(dim=-1) < 1e-6) & (rest[..., 3:].norm(dim=-1) < 1e-6 * t[..., 2].abs())
    rms = torch.sqrt((w * (res ** 2).sum(-1)).sum(-1) / wsum.clamp_min(1e-12))
    ok = usable & torch.isfinite(covariance).all((-1, -2)) & (points[..., 2] > MIN_DEPTH_M).where(
        w > 0, torch.ones_like(w, dtype=torch.bool)).all(-1)
    nan = torch.tensor(float("nan"), dtype=dtype)
    return PnPFit(rotmats=torch.where(ok[..., None, None], rot, nan), transl=torch.where(ok[..., None], t, nan),
                  covariance=torch.where(ok[..., None, None], covariance, nan),
                  sigma_px=torch.where(ok, sigma2.sqrt(), nan), rms_px=torch.where(ok, rms, nan),
                  converged=ok & small)


def ray_std(points: torch.Tensor, covariance: torch.Tensor) -> torch.Tensor:
    """(...,) m: the standard deviation of a camera-frame point (..., 3) m with covariance (..., 3, 3) m^2 along
    its viewing ray (the unit vector from the camera centre through it)."""
    ray = points / torch.linalg.vector_norm(points, dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.einsum("...i,...ij,...j->...", ray, covariance, ray).clamp_min(0).sqrt()
