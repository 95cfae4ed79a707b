"""A hand's global rotation (and, `fit_hand_pose_2d`, its finger articulation) made consistent with its 2D landmarks.

MediaPipe Hands regresses its world landmarks (metres, from which `hand_ik.lift_hands` takes the wrist rotation)
apart from its image landmarks, and the two disagree: the avatar's hand, drawn with the world-landmark rotation,
is off the image landmarks by ~10 degrees in plane on the shared clips. The image landmarks are what the annotation
must agree with, so the wrist's global rotation R is re-fitted to them, with the lifted 3D hand (its articulation,
from the world landmarks) kept as the shape:

    min over R, s, t   sum_k |s P R X_k + t - u_k|^2 / (sigma_2d h)^2  +  |log(R R0^T)|^2 / sigma_rot^2

X_k (21, 3) metres: the lifted hand's keypoints in its own (template) frame, FK of the lifted finger rotations
with an identity wrist; P = the first two rows (weak perspective, x right, y down); u_k the 2D landmarks, px;
h the 2D hand size (wrist -> middle knuckle, px), so that the residual is in hand sizes and the weights do not
depend on resolution or distance; R0 the world-landmark rotation (initial value and prior); s (px/m) and t (px) a
free per-hand weak-perspective camera. Under a weak-perspective camera the best R does not depend on the camera's
scale or offset, so the R fitted here is the one consistent with the landmarks under the run's camera too (the
body's weak-perspective camera; a perspective camera adds at most the hand's depth extent over its distance).

The weak-perspective depth ambiguity (a hand tilted towards or away from the camera projects alike) is resolved by
R0: Gauss-Newton starts at R0 and the prior keeps it in R0's basin. Constants (chosen from geometry and the
estimators' published accuracy, not on the shared clips):
- SIGMA_2D = 0.1 hand sizes: MediaPipe Hands' 2D landmark error is a few percent of the hand's size on clean images;
  0.1 also covers the blur of signing video;
- SIGMA_ROT = 0.5 rad (~30 degrees): a loose prior, so that the 21 landmarks decide (their information is about
  21 x (0.5 / 0.1)^2 times the prior's) except along directions they do not see (the depth flip);
- GN_ITERATIONS = 12 Levenberg-Marquardt steps (converged to < 1e-9 rad on the synthetic round trip in
  tests/operators/test_hand_image_fit.py).
Vectorised over hands (closed-form Jacobians of the weak projection, rotation updated on the left,
R <- exp(delta) R), damped Gauss-Newton steps (`fit.solvers.damped_gauss_newton_step`); no loop over frames.
"""
from __future__ import annotations

import torch

from tamaththul3d.kinematics.fk import forward_kinematics
from tamaththul3d.kinematics.rotations import rotmat_to_rotvec, rotvec_to_rotmat
from tamaththul3d.kinematics.skeleton import descendant_mask

from ..fit.camera import pixel_jacobian
from ..fit.indices import HAND_SIZE_LANDMARKS
from ..fit.noise import SIGMA_2D
from ..fit.solvers import damped_gauss_newton_step

SIGMA_ROT = 0.5
GN_ITERATIONS = 12
DAMPING = 1e-6


def _init_camera(projected_xy: torch.Tensor, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Least-squares (log s, t) of u = s x + t for points (..., K, 2) metres and pixels (..., K, 2)."""
    xm, um = projected_xy.mean(-2, keepdim=True), pixels.mean(-2, keepdim=True)
    dx, du = projected_xy - xm, pixels - um
    s = (dx * du).sum((-1, -2)) / (dx * dx).sum((-1, -2)).clamp_min(1e-12)
    s = s.clamp_min(1e-6)
    return torch.log(s), (um[..., 0, :] - s[..., None] * xm[..., 0, :])


def fit_hand_rotation_2d(landmarks_2d: torch.Tensor, local_points: torch.Tensor, init_rotmats: torch.Tensor,
                         *, sigma_2d: float = SIGMA_2D, sigma_rot: float = SIGMA_ROT,
                         iterations: int = GN_ITERATIONS) -> tuple[torch.Tensor, torch.Tensor]:
    """The wrist rotation that puts a lifted hand on its 2D landmarks (module docstring).

    landmarks_2d: (N, K, 2) px, finite (select detected hands first); local_points: (N, K, 3) metres, the same
    K keypoints in the hand's own frame (wrist at the origin); init_rotmats: (N, 3, 3) the initial / prior
    rotation, hand frame -> camera frame. float32 or float64 (the solve runs in float64).
    Returns (rotmats (N, 3, 3) in the input dtype, rms_residual_hand_sizes (N,)).
    """
    if landmarks_2d.ndim != 3 or landmarks_2d.shape[-1] != 2 or local_points.shape[:-1] != landmarks_2d.shape[:-1] \
            or local_points.shape[-1] != 3 or init_rotmats.shape != (landmarks_2d.shape[0], 3, 3):
        raise ValueError(f"expected landmarks_2d (N, K, 2), local_points (N, K, 3), init_rotmats (N, 3, 3); got "
                         f"{tuple(landmarks_2d.shape)}, {tuple(local_points.shape)}, {tuple(init_rotmats.shape)}")
    dtype = landmarks_2d.dtype
    n = landmarks_2d.shape[0]
    if n == 0:
        return init_rotmats.clone(), landmarks_2d.new_zeros(0)
    u = landmarks_2d.to(torch.float64)
    x = local_points.to(torch.float64)
    r0 = init_rotmats.to(torch.float64)
    size = torch.linalg.vector_norm(u[:, HAND_SIZE_LANDMARKS[1]] - u[:, HAND_SIZE_LANDMARKS[0]], dim=-1).clamp_min(1e-6)
    if u.shape[1] <= max(HAND_SIZE_LANDMARKS):  # fewer points than the 21 landmarks: use their spread as the size
        size = (u - u.mean(-2, keepdim=True)).norm(dim=-1).mean(-1).clamp_min(1e-6)

    log_s, t = _init_camera((x @ r0.transpose(-1, -2))[..., :2], u)
    rot = r0.clone()
    k = u.shape[1]
    w2d = 1.0 / (sigma_2d * size)                                               # (N,) per hand size
    eye2 = torch.eye(2, dtype=torch.float64)
    for _ in range(iterations):  # Gauss-Newton (Levenberg-Marquardt) iterations, all hands at once
        y = x @ rot.transpose(-1, -2)                                           # (N, K, 3) rotated hand
        s = torch.exp(log_s)
        pred = s[:, None, None] * y[..., :2] + t[:, None]
        r2d = (pred - u) * w2d[:, None, None]                                   # (N, K, 2)
        # d pred / d delta for R <- exp(delta) R: s P (-[y]x); rows of -[y]x: (0, z, -y), (-z, 0, x).
        zero = torch.zeros_like(y[..., 0])
        d_rot = torch.stack([torch.stack([zero, y[..., 2], -y[..., 1]], -1),
                             torch.stack([-y[..., 2], zero, y[..., 0]], -1)], -2) * s[:, None, None, None]
        d_logs = (s[:, None, None] * y[..., :2])[..., None]                     # (N, K, 2, 1)
        d_t = eye2.expand(*y.shape[:2], 2, 2)                                   # (N, K, 2, 2)
        jac = torch.cat([d_rot, d_logs, d_t], -1) * w2d[:, None, None, None]    # (N, K, 2, 6)
        jac = jac.reshape(len(u), 2 * k, 6)
        # The prior on the rotation's distance to R0 (its Jacobian in delta ~ identity, exact at R = R0).
        w_prior = rotmat_to_rotvec(rot @ r0.transpose(-1, -2)) / sigma_rot     # (N, 3)
        jac_p = torch.cat([torch.eye(3, dtype=torch.float64) / sigma_rot, torch.zeros(3, 3, dtype=torch.float64)],
                          -1).expand(len(u), 3, 6)
        step = damped_gauss_newton_step(torch.cat([jac, jac_p], 1),
                                        torch.cat([r2d.reshape(len(u), 2 * k), w_prior], 1), DAMPING)
        rot = rotvec_to_rotmat(step[:, :3]) @ rot
        log_s = log_s + step[:, 3]
        t = t + step[:, 4:]
    y = x @ rot.transpose(-1, -2)
    pred = torch.exp(log_s)[:, None, None] * y[..., :2] + t[:, None]
    rms = ((pred - u).norm(dim=-1) / size[:, None]).mean(-1)
    return rot.to(dtype), rms.to(dtype)


# ---------------------------------------------------------------------------------------------------------------
# The whole hand: wrist rotation and finger articulation
# ---------------------------------------------------------------------------------------------------------------

#: Prior on each finger joint's rotation away from the lifted one (radians): the angle a ~1 cm world-landmark error
#: makes over a ~3 cm phalanx (atan(1 / 3) ~ 0.32). MediaPipe's 3D hand is regressed apart from its 2D landmarks;
#: a joint turned by SIGMA_FINGER moves a landmark half a hand size below it by 0.15 hand sizes = 1.5 SIGMA_2D in
#: the image plane, so each landmark below a joint outweighs the joint's prior about 2x where the image sees the
#: turn, and the lift decides where it does not (the depth of a bend). Chosen from units, not on any clip.
SIGMA_FINGER = 0.3
POSE_ITERATIONS = 12


def fit_hand_pose_2d(landmarks_2d: torch.Tensor, init_rotmats: torch.Tensor, init_hand_pose: torch.Tensor,
                     rest_joints: torch.Tensor, parents: tuple[int, ...], points: tuple[int, ...], *,
                     sigma_2d: float = SIGMA_2D, sigma_rot: float = SIGMA_ROT, sigma_finger: float = SIGMA_FINGER,
                     iterations: int = POSE_ITERATIONS, focal: torch.Tensor | None = None,
                     principal: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The wrist rotation AND the 15 finger rotations that put a lifted hand on its 2D landmarks.

        min  sum_k |s P p_k + t - u_k|^2 / (sigma_2d h)^2 + |log(R R0^T)|^2 / sigma_rot^2
             + sum_j |log(L_j L_j0^T)|^2 / sigma_finger^2

    as `fit_hand_rotation_2d` (same weak camera per hand, same 2D weights), with the finger joints' local rotations
    L_j free too and held near the lift's L_j0 (the 3D lift stays the articulation prior: it decides what the image
    cannot see, the depth of a bend). With `focal` (N,) px and `principal` (N, 2) px the camera is the run's
    pinhole instead, u = f (p + T)_xy / (p + T)_z + c with a free per-hand position T (m; the hand's size in
    the image sets its distance): a hand 0.3 m from a phone spans a quarter of its distance in depth, and a hand
    fitted under weak perspective is then drawn distorted by the pinhole the rest of the workflow projects with.
    landmarks_2d: (N, K, 2) px, finite; init_rotmats: (N, 3, 3) wrist rotation, hand frame -> camera frame;
    init_hand_pose: (N, 15, 3) axis-angle radians, the lifted finger rotations (parent frames, MANO joints 1..15);
    rest_joints: (T, 3) or (N, T, 3) metres, the hand tree's rest joints (wrist first, its 16 joints then any tips), one
        tree for every hand or one per hand;
    parents: (T,) the tree (tips have identity rotations); points: (K,) the tree point of each landmark.
    Closed-form Jacobians: a step exp(delta_j) on joint j's global rotation turns every point below it,
    d p_k = delta_j x (p_k - p_j); the local rotations take the step as L_j <- exp(G_parent^T delta_j) L_j (a
    retraction, exact to first order). float32 or float64 (the solve runs in float64).
    Returns (rotmats (N, 3, 3), hand_pose (N, 15, 3), rms_residual_hand_sizes (N,)), in the input dtype.
    """
    dtype = landmarks_2d.dtype
    n, k = landmarks_2d.shape[:2]
    if init_rotmats.shape != (n, 3, 3) or init_hand_pose.shape != (n, 15, 3) or len(points) != k:
        raise ValueError(f"expected landmarks_2d (N, K, 2), init_rotmats (N, 3, 3), init_hand_pose (N, 15, 3) and K "
                         f"points; got {tuple(landmarks_2d.shape)}, {tuple(init_rotmats.shape)}, "
                         f"{tuple(init_hand_pose.shape)}, {len(points)}")
    if n == 0:
        return init_rotmats.clone(), init_hand_pose.clone(), landmarks_2d.new_zeros(0)
    f64 = torch.float64
    u = landmarks_2d.to(f64)
    r0 = init_rotmats.to(f64)
    l0 = rotvec_to_rotmat(init_hand_pose.to(f64))                                  # (N, 15, 3, 3)
    rest = rest_joints.to(f64)
    num_tree = len(parents)
    size = torch.linalg.vector_norm(u[:, HAND_SIZE_LANDMARKS[1]] - u[:, HAND_SIZE_LANDMARKS[0]], dim=-1).clamp_min(1e-6)
    w2d = 1.0 / (sigma_2d * size)
    idx = list(points)
    below = torch.from_numpy(descendant_mask(parents, 16)[idx])                    # (K, 16)
    finger_parents = [parents[j] for j in range(1, 16)]
    tips = torch.eye(3, dtype=f64).expand(n, num_tree - 16, 3, 3)

    def forward(rot, local):
        rel = torch.cat([rot[:, None], local, tips], dim=1)
        return forward_kinematics(rel, rest, parents)                               # glob, joints (N, T, ...)

    rot, local = r0.clone(), l0.clone()
    glob, joints = forward(rot, local)
    log_s, t = _init_camera(joints[:, idx, :2], u)
    pinhole = focal is not None
    if pinhole:
        f = focal.to(f64)
        c = principal.to(f64)
        # The weak camera's fit as the start: depth f / s, and the position whose image is t.
        depth = f / torch.exp(log_s)
        shift = torch.cat([(t - c) * (depth / f)[:, None], depth[:, None]], -1)            # (N, 3) m
    num_params = 48 + 3
    eye3 = torch.eye(3, dtype=f64)

    def project(p):
        if not pinhole:
            return torch.exp(log_s)[:, None, None] * p[..., :2] + t[:, None]
        q = p + shift[:, None]
        return f[:, None, None] * q[..., :2] / q[..., 2:].clamp_min(1e-3) + c[:, None]

    for _ in range(iterations):  # Gauss-Newton (Levenberg-Marquardt) iterations, all hands at once
        p = joints[:, idx]                                                          # (N, K, 3)
        r2d = (project(p) - u) * w2d[:, None, None]
        if pinhole:                                                                 # du/dp (N, K, 2, 3)
            rows = pixel_jacobian(p + shift[:, None], None, torch.stack((f, f), -1), "perspective",
                                  min_depth=1e-3, zero_clamped=False)
        else:
            rows = pixel_jacobian(p, torch.exp(log_s)[:, None].expand(n, 3), None, "weak_perspective")
        lever = (p[:, :, None] - joints[:, None, :16]) * below[None, :, :, None]    # (N, K, 16, 3)
        # d p_k = delta_j x lever, so d (row . p_k) / d delta_j = lever x row, for each row of du/dp.
        l0_, l1_, l2_ = (v[..., None] for v in lever.unbind(-1))                   # (N, K, 16, 1)
        r0_, r1_, r2_ = (rows[:, :, None, :, m] for m in range(3))                 # (N, K, 1, 2)
        d_rot = torch.stack([l1_ * r2_ - l2_ * r1_, l2_ * r0_ - l0_ * r2_, l0_ * r1_ - l1_ * r0_],
                            -1)                                                     # (N, K, 16, 2, 3)
        d_rot = d_rot.permute(0, 1, 3, 2, 4).reshape(n, k, 2, 48)
        if pinhole:
            d_cam = rows                                                            # d u / d T
        else:
            d_cam = torch.cat([(torch.exp(log_s)[:, None, None] * p[..., :2])[..., None],
                               torch.eye(2, dtype=f64).expand(n, k, 2, 2)], -1)    # d u / d (log s, t)
        jac = (torch.cat([d_rot, d_cam], -1) * w2d[:, None, None, None]).reshape(n, 2 * k, num_params)
        # Priors: the wrist's distance to R0 (Jacobian ~ I), each finger's local distance to L_j0 (~ G_parent^T).
        r_wrist = rotmat_to_rotvec(rot @ r0.transpose(-1, -2)) / sigma_rot
        r_fingers = rotmat_to_rotvec(local @ l0.transpose(-1, -2)) / sigma_finger  # (N, 15, 3)
        jac_p = torch.zeros(n, 48, num_params, dtype=f64)
        jac_p[:, :3, :3] = eye3 / sigma_rot
        g_par = glob[:, finger_parents].transpose(-1, -2) / sigma_finger           # (N, 15, 3, 3)
        rows = torch.arange(15)
        blocks = torch.zeros(n, 15, 3, 15, 3, dtype=f64)
        blocks[:, rows, :, rows, :] = g_par.permute(1, 0, 2, 3)
        jac_p[:, 3:, 3:48] = blocks.reshape(n, 45, 45)
        step = damped_gauss_newton_step(torch.cat([jac, jac_p], 1),
                                        torch.cat([r2d.reshape(n, 2 * k), r_wrist, r_fingers.reshape(n, 45)], 1),
                                        DAMPING)
        delta = step[:, :48].reshape(n, 16, 3)
        rot = rotvec_to_rotmat(delta[:, 0]) @ rot
        local = rotvec_to_rotmat((glob[:, finger_parents].transpose(-1, -2) @ delta[:, 1:, :, None])[..., 0]) @ local
        if pinhole:
            shift = shift + step[:, 48:]
        else:
            log_s = log_s + step[:, 48]
            t = t + step[:, 49:]
        glob, joints = forward(rot, local)
    rms = ((project(joints[:, idx]) - u).norm(dim=-1) / size[:, None]).mean(-1)
    return rot.to(dtype), rotmat_to_rotvec(local).to(dtype), rms.to(dtype)
