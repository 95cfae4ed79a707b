"""The smoother's finger image pass: smoothing that keeps the handshapes the image shows.

The Whittaker smoother (operators/smooth.py) smooths each finger rotation on its own, with the same weight in every
direction. But the image sees some directions of a finger's rotation (bending in the image plane) far better than
others (bending towards the camera, twist about the bone), and a fast handshape change is then smoothed away where
the image had pinned it. This pass runs after the arm pass (operators/fit/arm_pass.py)
and re-fits each hand's MCP and PIP rotations (10 of its 15 joints), over all frames of a shard at once, to the
hand estimator's 2D landmarks together with the per-frame estimates the smoother smoothed, under the smoother's own
motion prior:

    min over theta (T, 10, 3)
        sum_t c_t sum_k |pi(p_tk(theta_t)) - u_tk|^2 / (sigma_v h_t)^2     (2D landmarks, in hand sizes)
      + sum_t e_t |theta_t - theta_est_t|^2 / sigma_e^2                      (per-frame estimates, radians)
      + sum_k mu_k |D_k theta|^2                                             (motion prior, per frame)

- 2D data: the landmarks of each finger's PIP and DIP joints (the knuckles and the wrist hang from the wrist, which
  this pass keeps), in the run's camera (weak perspective: the targets scaled about the wrist to the avatar hand's
  2D size, `evidence.hand_targets_at_scale`, as the arm pass does); c_t the hand score where the hand came from the
  hand estimator (`evidence.landmark_targets`), else 0; h_t the frame's 2D hand size (wrist -> middle knuckle, px).
  The DIP joint's rotation moves only the fingertip, which the avatar does not have (SMPL-X's hand joints end at the
  DIP; a tip is an extrapolation), so it keeps the smoother's value;
- sigma_v: each video's and hand's own landmark noise per coordinate, in hand sizes (`landmark_noise_hand_sizes`,
  `noise.hand_landmark_noise`: the robust scale of the landmarks' third differences over detected runs, their image
  positions over the video's median hand size - the residuals are against positions, and wrist-relative offsets
  would count the wrist's noise into every landmark's), clipped to [noise.SIGMA_2D_FLOOR, noise.SIGMA_2D] (0.1 hand
  sizes, the per-frame hand fit's own assumption); fewer than MIN_NOISE_WINDOWS windows: SIGMA_2D. Fast real motion
  would inflate the estimate (towards smoothing);
- the estimates: the refined table's finger rotations with the smoother's data weights e_t (the hand score, the
  fallback weight, 0 for interpolated and missing hands) and the smoother's noise estimate sigma_e
  (`noise.finger_noise_deg`, `hand_noise_scale`: hand_reference_noise_deg x sqrt(factor));
- motion prior mu = the smoother's finger lambdas / hand_reference_noise^2 x `smooth.finger_pass_temporal_scale`
  (default 1), at each video's frame rate as the smoother's (`temporal.difference_stencils`): the smoother's cost
  sum w |x - y|^2 + l |D x|^2 in units of its reference noise s (data weight 1 is a noise of s) is
  sum |x - y|^2 / s^2 + (l / s^2) |D x|^2, so l / s^2 is a statement about the motion alone
  (jerk standard deviation 1 / sqrt(mu_3) = 1.6 degrees per frame^3), re-used here. Without landmarks the pass IS
  the noise-adaptive smoother (in rotation vectors instead of 6D; tested); with them the image's handshape is kept
  where the image sees it. Rotation vectors stand in for the smoother's 6D (|d 6D|^2 is 1-2x |d theta|^2).

Solved by Gauss-Newton on the rotation vectors (additive steps; the chain rule through the right Jacobian,
`kinematics.rotations.so3_right_jacobian`), starting at the smoother's output: a finger's two fitted joints move only
its own two points, so the normal equations split into five independent systems per hand, each banded (6 unknowns
per frame, the motion prior coupling a frame to the next three); one banded Cholesky (`solvers.banded_step`) solves
them exactly, O(T) per iteration, all fingers of a hand in one call, with a small Levenberg shift
(`solvers.levenberg_shift`). No loop over frames. ITERATIONS = 2: the start is close (docs/decisions.md).
"""
from __future__ import annotations

import numpy as np
import torch
from tamaththul3d.kinematics.fk import forward_kinematics
from tamaththul3d.kinematics.rotations import rotvec_to_rotmat, so3_right_jacobian

from .camera import CameraModel, pixel_jacobian, project
from .indices import HAND21_PARENTS, HAND21_SIZE_POINTS
from .solvers import banded_step, levenberg_shift
from .temporal import banded_matvec, penalty_bands

ITERATIONS = 2
#: Information (per rad^2) that only pins a frame no other term reaches (1e-6: a 1000 rad move costs 1).
RIDGE = 1e-6
#: Levenberg-Marquardt damping, relative to the mean diagonal of the normal equations.
DAMPING = 1e-6
#: Per finger (MANO order: index, middle, pinky, ring, thumb): the joints the pass fits, in the 21-point tree
#: (operators/backends/hand_ik.py: 16 MANO joints, then the five tips), and the points they move: the MCP and PIP
#: joints, which move the PIP and DIP joints. The avatar has no fingertip (SMPL-X's 55 joints end at the DIP; a tip
#: is an extrapolation along the distal bone, and the synthetic ground truth draws it on the PIP -> DIP line, i.e.
#: as if the DIP never bent), so the DIP joint's rotation, which moves only the tip, keeps the smoother's value.
FINGER_JOINTS = tuple((1 + 3 * f, 2 + 3 * f) for f in range(5))
FINGER_POINTS = tuple((2 + 3 * f, 3 + 3 * f) for f in range(5))
#: Which of a finger's joints move each of its points (PIP: the MCP joint; DIP: MCP and PIP).
_MOVES = np.array([[1, 0], [1, 1]], np.float64)
#: Fitted joints among the 15 finger rotations (0-based), and unknowns per finger and frame.
FITTED = tuple(j - 1 for f in FINGER_JOINTS for j in f)
UNKNOWNS = 3 * 2


def hand_points(finger_rotvecs: torch.Tensor, wrist_glob: torch.Tensor, wrist_pos: torch.Tensor,
                rest_points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """FK of the 21-point hand tree hanging from a fixed wrist.

    finger_rotvecs: (T, 15, 3) radians, the FULL finger rotations (stored + hands_mean), parent frames;
    wrist_glob: (T, 3, 3) the wrist's global rotation (hand frame -> camera frame); wrist_pos: (T, 3) m, camera
    frame (transl included); rest_points: (T, 21, 3) m, the hand's rest joints and tips (any origin).
    Returns (glob_rotmats (T, 21, 3, 3), points (T, 21, 3) m camera frame)."""
    t = finger_rotvecs.shape[0]
    eye = torch.eye(3, dtype=finger_rotvecs.dtype).expand(t, 5, 3, 3)
    local = torch.cat([wrist_glob[:, None], rotvec_to_rotmat(finger_rotvecs), eye], dim=1)
    glob, joints = forward_kinematics(local, rest_points, HAND21_PARENTS)
    return glob, joints - rest_points[:, :1] + wrist_pos[:, None]


def finger_jacobians(finger_rotvecs: torch.Tensor, glob: torch.Tensor, points: torch.Tensor,
                     pixel_rows: torch.Tensor) -> torch.Tensor:
    """d (projected finger points) / d (fitted finger rotation vectors), per finger: (T, 5, 4, 6).

    finger_rotvecs (T, 15, 3); glob (T, 21, 3, 3) and points (T, 21, 3) from `hand_points`; pixel_rows
    (T, 21, 2, 3) px/m, the camera's d u / d p at each point. Rows: the finger's 2 points (FINGER_POINTS) x (u, v);
    columns: its 2 fitted joints (FINGER_JOINTS) x 3 rotation-vector components. A step d on joint j's rotation vector
    turns it by J_r d in its own frame, i.e. by G_j J_r d in the camera frame, and moves a point p below it by
    (G_j J_r d) x (p - o_j): d p / d d = -[p - o_j]x G_j J_r.
    """
    t = finger_rotvecs.shape[0]
    jr = so3_right_jacobian(finger_rotvecs)                                           # (T, 15, 3, 3)
    joints = torch.tensor(FINGER_JOINTS)                                              # (5, 2) tree indices
    pts = torch.tensor(FINGER_POINTS)                                                 # (5, 2)
    g = glob[:, joints]                                                               # (T, 5, 2, 3, 3)
    turn = g @ jr[:, joints - 1]                                                      # (T, 5, 2j, 3, 3) camera frame
    lever = points[:, pts][:, :, :, None] - points[:, joints][:, :, None]             # (T, 5, 2p, 2j, 3)
    lx, ly, lz = lever.unbind(-1)
    zero = torch.zeros_like(lx)
    skew = torch.stack([torch.stack([zero, -lz, ly], -1), torch.stack([lz, zero, -lx], -1),
                        torch.stack([-ly, lx, zero], -1)], -2)                        # (T, 5, 2p, 2j, 3, 3)
    dp = -skew @ turn[:, :, None]                                                     # (T, 5, 2p, 2j, 3, 3)
    dp = dp * torch.from_numpy(_MOVES).to(dp.dtype)[None, None, :, :, None, None]
    du = pixel_rows[:, pts][:, :, :, None] @ dp                                       # (T, 5, 2p, 2j, 2, 3)
    return du.permute(0, 1, 2, 4, 3, 5).reshape(t, 5, 4, UNKNOWNS)


def finger_image_pass(finger_rotvecs: torch.Tensor, estimate_rotvecs: torch.Tensor, estimate_weights: np.ndarray,
                      estimate_noise_rad: np.ndarray, wrist_glob: torch.Tensor, wrist_pos: torch.Tensor,
                      rest_points: torch.Tensor, landmarks_2d: np.ndarray, weights: np.ndarray,
                      noise_hand_sizes: np.ndarray, segment: np.ndarray, mu: np.ndarray, cam: torch.Tensor,
                      focal: torch.Tensor, principal: torch.Tensor, camera: CameraModel = "perspective",
                      iterations: int = ITERATIONS,
                      stencils: dict[int, np.ndarray] | None = None) -> torch.Tensor:
    """Re-fit one hand's 15 finger rotations over all frames (module docstring). float64 throughout.

    finger_rotvecs: (T, 15, 3) radians, the smoother's FULL finger rotations (the start); estimate_rotvecs
    (T, 15, 3) the per-frame estimates the smoother smoothed (FULL, the refined table's), estimate_weights (T,) >= 0
    their data weights (the smoother's), estimate_noise_rad (T,) their noise per component; wrist_glob
    (T, 3, 3), wrist_pos (T, 3) m camera frame, rest_points (T, 21, 3) m: as `hand_points`; landmarks_2d
    (T, 21, 2) px in the 21-point tree order (any value where the weight is 0); weights (T, 21) per landmark, or
    (T,) per frame, >= 0 (the hand score where a landmark counts, else 0); noise_hand_sizes (T,) the landmark noise sigma_v (`landmark_noise_hand_sizes`);
    segment (T,) int smoothing segments (no motion prior across a change); mu (3,) the motion prior's velocity,
    acceleration and jerk weights per rad^2; cam (T, 3), focal (T, 2), principal (T, 2): the run's camera;
    stencils: optional {k: (T - k, k + 1)} difference coefficients at the frames' real times (the smoother's
    `difference_stencils`). Returns (T, 15, 3) the fitted full finger rotations.
    """
    theta0 = finger_rotvecs.to(torch.float64)
    n = theta0.shape[0]
    w = _landmark_weights(weights)
    if n == 0 or iterations == 0 or not (w > 0).any():
        return theta0.clone()
    fitted = list(FITTED)
    k = UNKNOWNS
    est = estimate_rotvecs.to(torch.float64)[:, fitted].reshape(n, 5, k).numpy()
    # Per frame: the estimates' information c / sigma^2, plus a ridge that only pins a frame no term reaches.
    info = np.asarray(estimate_weights, np.float64) / np.asarray(estimate_noise_rad, np.float64) ** 2 + RIDGE
    u = torch.from_numpy(np.where((w > 0).any(-1)[:, None, None], np.asarray(landmarks_2d, np.float64), 0.0))
    size = torch.linalg.vector_norm(u[:, HAND21_SIZE_POINTS[1]] - u[:, HAND21_SIZE_POINTS[0]], dim=-1)
    use = torch.from_numpy(w > 0) & (size > 1e-6)[:, None]
    # Residual weight per frame and landmark: sqrt(c_t) / (sigma_v h_t), 0 where a landmark does not count.
    scale = torch.where(use, torch.sqrt(torch.from_numpy(w)) / (torch.from_numpy(np.asarray(noise_hand_sizes))
                                                                 * size.clamp_min(1e-6))[:, None], torch.zeros(()))
    pts = torch.tensor(FINGER_POINTS)                                                 # (5, 2)
    point_scale = scale[:, pts]                                                       # (T, 5, 2)
    temporal = penalty_bands(np.asarray(segment), np.asarray(mu, np.float64), stencils=stencils)  # (4, T) upper
    # Finger f's unknowns are columns f * 6T + 6 t + c (c: joint x component): five independent blocks, each banded
    # with the motion prior at offsets 6, 12, 18 (the same component 1-3 frames on) and the frame's own 6 x 6; in
    # LAPACK's lower layout (lower[d, j] = A[j + d, j]), which factors ~3x faster than the upper one at this band.
    band = 3 * k
    lower_t = np.zeros((band + 1, n, k))
    for d in range(4):
        if d < n:
            lower_t[k * d, :n - d] = temporal[3 - d, d:][:, None]
    theta = theta0.clone()
    wp, rest, wg = wrist_pos.to(torch.float64), rest_points.to(torch.float64), wrist_glob.to(torch.float64)
    for _ in range(iterations):
        glob, points = hand_points(theta, wg, wp, rest)
        uv = project(points, cam, focal, principal, camera)                           # (T, 21, 2)
        res = ((uv - u)[:, pts] * point_scale[..., None]).reshape(n, 5, 4)            # (T, 5, 4) hand sizes / sigma
        jac = finger_jacobians(theta, glob, points, pixel_jacobian(points, cam, focal, camera))
        jac = jac * point_scale.repeat_interleave(2, dim=-1)[..., None]               # (T, 5, 4, 6)
        hess = (jac.transpose(-1, -2) @ jac).numpy()                                  # (T, 5, 6, 6)
        grad = (jac.transpose(-1, -2) @ res[..., None])[..., 0].numpy()               # (T, 5, 6)
        x = theta[:, fitted].reshape(n, 5, k).numpy()
        grad = grad + info[:, None, None] * (x - est) \
            + banded_matvec(temporal, x.reshape(n, 5 * k)).reshape(n, 5, k)
        lower = np.broadcast_to(lower_t[:, None], (band + 1, 5, n, k)).copy()        # (19, 5, T, 6)
        lower[0] += info[None, :, None]
        for e in range(1, k):    # the frame's 6 x 6 block below its diagonal: offset e (band rows, not frames)
            lower[e, :, :, :k - e] += hess[:, :, np.arange(e, k), np.arange(k - e)].transpose(1, 0, 2)
        lower[0] += hess[:, :, np.arange(k), np.arange(k)].transpose(1, 0, 2)
        lower[0] += levenberg_shift(float(lower[0].mean()), DAMPING)
        step = banded_step(lower.reshape(band + 1, 5 * n * k), grad.transpose(1, 0, 2).reshape(-1))
        theta = theta.clone()
        theta[:, fitted] += torch.from_numpy(step.reshape(5, n, k).transpose(1, 0, 2).reshape(n, 10, 3))
    return theta


def _landmark_weights(weights: np.ndarray) -> np.ndarray:
    """(T, 21) float64 landmark weights from (T, 21) per landmark or (T,) per frame (repeated over the 21)."""
    w = np.asarray(weights, np.float64)
    return np.repeat(w[:, None], 21, axis=1) if w.ndim == 1 else w


def finger_pass_cost(finger_rotvecs: torch.Tensor, estimate_rotvecs: torch.Tensor, estimate_weights: np.ndarray,
                     estimate_noise_rad: np.ndarray, wrist_glob: torch.Tensor, wrist_pos: torch.Tensor,
                     rest_points: torch.Tensor, landmarks_2d: np.ndarray, weights: np.ndarray,
                     noise_hand_sizes: np.ndarray, segment: np.ndarray, mu: np.ndarray, cam: torch.Tensor,
                     focal: torch.Tensor, principal: torch.Tensor, camera: CameraModel = "perspective",
                     stencils: dict[int, np.ndarray] | None = None) -> float:
    """The pass's objective at finger_rotvecs (module docstring; the ridge left out), evaluated directly."""
    w = _landmark_weights(weights)
    u = torch.from_numpy(np.where((w > 0).any(-1)[:, None, None], np.asarray(landmarks_2d, np.float64), 0.0))
    size = torch.linalg.vector_norm(u[:, HAND21_SIZE_POINTS[1]] - u[:, HAND21_SIZE_POINTS[0]], dim=-1)
    _, points = hand_points(finger_rotvecs, wrist_glob, wrist_pos, rest_points)
    uv = project(points, cam, focal, principal, camera)
    pts = [p for f in FINGER_POINTS for p in f]
    data = ((((uv - u)[:, pts] ** 2).sum(-1) * torch.from_numpy(w[:, pts])).sum(-1)
            / (torch.from_numpy(np.asarray(noise_hand_sizes)) * size.clamp_min(1e-6)) ** 2).sum()
    est = (((finger_rotvecs - estimate_rotvecs) ** 2).sum((-1, -2)) * torch.from_numpy(
        np.asarray(estimate_weights, np.float64) / np.asarray(estimate_noise_rad, np.float64) ** 2)).sum()
    x = finger_rotvecs.reshape(len(w), 45).numpy()
    temporal = float((x * banded_matvec(penalty_bands(np.asarray(segment), np.asarray(mu), stencils=stencils),
                                        x)).sum())
    return float(data + est) + temporal
