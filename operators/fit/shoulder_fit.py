"""The paper's refinement and its elbow variant: the shoulders' (and elbows') local rotations of every frame fitted
to the 2D evidence by Adam, all frames at once (operators/refine.py says what each `refine.joints` fits).

`settings` is the refinement's (operators/refine.py RefineSettings: iterations, learning_rate, weight_2d,
weight_reg, weight_hand_2d, weight_joint_limits, shoulder_swing_limit_deg, shoulder_twist_limit_deg,
weight_pose_prior, camera); `pose_prior`, when given, maps body poses (n, 63) radians to a prior energy (n,) (a
VPoser's |z|^2).
"""
from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np
import torch

from tamaththul3d.kinematics.fk import forward_kinematics
from tamaththul3d.kinematics.rotations import rotvec_to_rotmat

from .arm_chain import arm_rest_bones, knuckle_offsets, local_arm_rotmats, shoulder_swing_twist_angles
from .camera import CameraModel, project
from .evidence import per_landmark
from .indices import ARM_SLOTS, ARM_TREE_JOINTS, ARM_TREE_PARENTS, ELBOW_BODY_ROWS, SHOULDER_BODY_ROWS

#: A prior on whole body poses: (n, 63) radians -> (n,) energy.
PosePrior = Callable[[torch.Tensor], torch.Tensor]


def reprojection_error_px(points: torch.Tensor, cam: torch.Tensor, keypoints_2d: torch.Tensor,
                          conf: torch.Tensor, focal: torch.Tensor | None = None, principal: torch.Tensor | None = None,
                          camera: CameraModel = "weak_perspective") -> torch.Tensor:
    """Confidence-weighted mean pixel distance (N,), NaN where no keypoint counts.

    points (N, J, 3) m camera frame; cam (N, 3); keypoints_2d (N, J, 2) px; conf (N, J) (0 = ignored);
    focal, principal (N, 2) px: the perspective camera (`camera = "perspective"` only).
    """
    dist = torch.linalg.vector_norm(project(points, cam, focal, principal, camera) - torch.nan_to_num(keypoints_2d),
                                    dim=-1)
    total = conf.sum(-1)
    return torch.where(total > 0, (conf * dist).sum(-1) / total.clamp_min(1e-12), torch.full_like(total, math.nan))


def _limits_and_prior(theta_sh: torch.Tensor, theta_el: torch.Tensor | None, upper_axis: torch.Tensor,
                      body_pose: torch.Tensor, settings: Any, pose_prior: PosePrior | None) -> torch.Tensor:
    """The terms both refinements share: the shoulders' joint-limit penalty and, with a VPoser, the pose prior of
    the full body pose with the optimised shoulders (and elbows, when given) substituted.

    theta_sh, theta_el: (n, 2, 3) rotvecs; upper_axis: (n, 2, 3) rest upper-arm directions; body_pose: (n, 21, 3)."""
    loss = torch.zeros((), dtype=theta_sh.dtype)
    if settings.weight_joint_limits > 0:
        swing_max = math.radians(settings.shoulder_swing_limit_deg)
        twist_max = math.radians(settings.shoulder_twist_limit_deg)
        swing_angle, twist = shoulder_swing_twist_angles(theta_sh, upper_axis)
        loss = loss + settings.weight_joint_limits * (torch.relu(swing_angle - swing_max) ** 2
                                                      + torch.relu(twist.abs() - twist_max) ** 2).sum()
    if pose_prior is not None and settings.weight_pose_prior > 0:
        full = body_pose.clone()
        full[:, list(SHOULDER_BODY_ROWS)] = theta_sh
        if theta_el is not None:
            full[:, list(ELBOW_BODY_ROWS)] = theta_el
        loss = loss + settings.weight_pose_prior * pose_prior(full.reshape(-1, 63)).sum()
    return loss


def refine_shoulders(params: dict[str, np.ndarray], rest_joints: np.ndarray, cam: np.ndarray,
                     keypoints_2d: np.ndarray, conf: np.ndarray, settings: Any,
                     pose_prior: PosePrior | None = None, focal: np.ndarray | None = None,
                     principal: np.ndarray | None = None) -> np.ndarray:
    """Optimise the shoulders' local rotations of all frames at once; returns body_pose (N, 21, 3) float64.

    params: read_params() arrays (float64); rest_joints (N, 55, 3) m; cam (N, 3); keypoints_2d (N, 6, 2) px and
    conf (N, 6) from `supervision`. Frames without any usable keypoint keep their initial shoulders exactly.
    focal, principal (N, 2) px: the perspective camera, used when settings.camera == "perspective".
    """
    go = torch.from_numpy(params["global_orient"])
    body_pose = torch.from_numpy(params["body_pose"])
    rest = torch.from_numpy(rest_joints)
    transl = torch.from_numpy(params["transl"])
    cam_t = torch.from_numpy(cam)
    kp = torch.from_numpy(keypoints_2d)
    conf_t = torch.from_numpy(conf)
    focal_t, principal_t = _perspective(cam, focal, principal)
    active = conf_t.sum(-1) > 0
    if settings.iterations == 0 or not bool(active.any()):
        return params["body_pose"].copy()
    # Optimise only the frames that carry supervision (the others keep theta_init exactly).
    idx = torch.nonzero(active)[:, 0]
    go, body_pose, rest, transl, cam_t, kp, conf_t, focal_t, principal_t = (
        t[idx] for t in (go, body_pose, rest, transl, cam_t, kp, conf_t, focal_t, principal_t))
    local = local_arm_rotmats(go, body_pose)
    glob, joints = forward_kinematics(local, rest[:, list(ARM_TREE_JOINTS)], ARM_TREE_PARENTS)
    collar_glob = glob[:, list(ARM_SLOTS["collar"])]                      # (n, 2, 3, 3)
    shoulder_pos = joints[:, list(ARM_SLOTS["shoulder"])] + transl[:, None]  # (n, 2, 3), independent of theta
    elbow_rel = local[:, list(ARM_SLOTS["elbow"])]
    bones = arm_rest_bones(rest)
    upper_arm, forearm = bones["upper_arm"], bones["forearm"]
    upper_axis = upper_arm / torch.linalg.vector_norm(upper_arm, dim=-1, keepdim=True)
    theta_init = body_pose[:, list(SHOULDER_BODY_ROWS)].clone()
    # The loop runs in float32 (the closed-form forearm re-solve afterwards is float64): half the memory traffic,
    # and 50 Adam steps at lr 1e-2 do not need more than float32's 1e-7 relative precision.
    loop = torch.float32
    collar_glob, shoulder_pos, elbow_rel, upper_arm, forearm, upper_axis, cam_l, kp_l, conf_l, theta0 = (
        t.to(loop) for t in (collar_glob, shoulder_pos, elbow_rel, upper_arm, forearm, upper_axis, cam_t, kp, conf_t,
                             theta_init))
    focal_l, principal_l = focal_t.to(loop), principal_t.to(loop)
    elbow_forearm = (elbow_rel @ forearm[..., None])[..., 0]               # R_elbow d_forearm, fixed
    theta = theta0.clone().requires_grad_(True)
    weights_2d = settings.weight_2d * conf_l / cam_l[:, :1]                # c_j / s: the L1 in metres
    optimiser = torch.optim.Adam([theta], lr=settings.learning_rate)
    for _ in range(settings.iterations):
        optimiser.zero_grad(set_to_none=True)
        shoulder_rel = rotvec_to_rotmat(theta)
        shoulder_glob = collar_glob @ shoulder_rel                          # (n, 2, 3, 3)
        elbow_pos = shoulder_pos + (shoulder_glob @ upper_arm[..., None])[..., 0]
        wrist_pos = elbow_pos + (shoulder_glob @ elbow_forearm[..., None])[..., 0]
        points = torch.cat((shoulder_pos, elbow_pos, wrist_pos), dim=1)     # order of SUPERVISED_SMPLX
        residual = (project(points, cam_l, focal_l, principal_l, settings.camera) - kp_l).abs().sum(-1)  # (n, 6) px
        loss = (weights_2d * residual).sum() + settings.weight_reg * ((theta - theta0) ** 2).sum()
        loss = loss + _limits_and_prior(theta, None, upper_axis, body_pose.to(loop), settings, pose_prior)
        loss.backward()
        optimiser.step()
    out = params["body_pose"].copy()
    refined = out[idx.numpy()]
    refined[:, list(SHOULDER_BODY_ROWS)] = theta.detach().numpy()
    out[idx.numpy()] = refined
    return out


def _perspective(cam: np.ndarray, focal: np.ndarray | None, principal: np.ndarray | None,
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """(focal, principal) (N, 2) tensors; without a perspective camera, placeholders (the weak camera's centre)
    that only `camera = "weak_perspective"` reads - i.e. never."""
    n = len(cam)
    f = np.ones((n, 2)) if focal is None else np.nan_to_num(focal, nan=1.0)
    c = cam[:, 1:] if principal is None else np.nan_to_num(principal)
    return torch.from_numpy(np.ascontiguousarray(f)), torch.from_numpy(np.ascontiguousarray(c))


def refine_shoulders_elbows(params: dict[str, np.ndarray], rest_joints: np.ndarray, cam: np.ndarray,
                            keypoints_2d: np.ndarray, conf: np.ndarray, hand_targets: np.ndarray,
                            hand_weights: np.ndarray, wrist_glob: np.ndarray, settings: Any,
                            pose_prior: PosePrior | None = None, focal: np.ndarray | None = None,
                            principal: np.ndarray | None = None) -> np.ndarray:
    """`refine.joints = "shoulders_elbows"`: shoulders AND elbows free, hand-estimator targets added.

    L = w_reg (|theta_sh - theta_sh0|^2 + |theta_el - theta_el0|^2) + w_lim (shoulder limits, as `shoulders`)
      + w_2d sum_j c_j |pi(p_j) - k_j|_1 / s                              (pose shoulders, elbows, wrists)
      + w_2d w_hand sum_side c_hand sum_m |pi(q_m) - h_m|_1 / s            (hand wrist + 4 knuckles)
      (+ w_pose |z|^2 with VPoser)
    with q_m = wrist + G_wrist (r_m - r_wrist): the knuckles hang from the wrist, whose GLOBAL rotation G_wrist is
    the aligned table's (the hand estimator's where the hand came from it) and is kept: the forearm is re-solved
    for it afterwards (`realign_forearms`, exact). Adam as in `refine_shoulders`, the learning rate decayed
    linearly to a tenth over the iterations (an elbow moves the hand twice as far as the same shoulder angle, so
    the last steps need to be finer).

    params, rest_joints, cam, keypoints_2d, conf: as `refine_shoulders`; hand_targets (N, 2, 5, 2) px and
    hand_weights (N, 2, 5) per landmark (or (N, 2) per side) from `hand_supervision`; wrist_glob (N, 2, 3, 3)
    the wrists' global rotations (camera).
    Returns body_pose (N, 21, 3) float64; frames without any target keep their pose exactly.
    """
    go = torch.from_numpy(params["global_orient"])
    body_pose = torch.from_numpy(params["body_pose"])
    rest = torch.from_numpy(rest_joints)
    transl = torch.from_numpy(params["transl"])
    cam_t, kp, conf_t = torch.from_numpy(cam), torch.from_numpy(keypoints_2d), torch.from_numpy(conf)
    hand_t = torch.from_numpy(hand_targets)
    hand_w = torch.from_numpy(per_landmark(np.asarray(hand_weights), hand_targets.shape[2]))
    wrist_g = torch.from_numpy(wrist_glob)
    focal_t, principal_t = _perspective(cam, focal, principal)
    active = (conf_t.sum(-1) > 0) | (hand_w.sum((-1, -2)) > 0)
    if settings.iterations == 0 or not bool(active.any()):
        return params["body_pose"].copy()
    idx = torch.nonzero(active)[:, 0]
    go, body_pose, rest, transl, cam_t, kp, conf_t, hand_t, hand_w, wrist_g, focal_t, principal_t = (
        t[idx] for t in (go, body_pose, rest, transl, cam_t, kp, conf_t, hand_t, hand_w, wrist_g, focal_t,
                         principal_t))
    local = local_arm_rotmats(go, body_pose)
    glob, joints = forward_kinematics(local, rest[:, list(ARM_TREE_JOINTS)], ARM_TREE_PARENTS)
    collar_glob = glob[:, list(ARM_SLOTS["collar"])]
    shoulder_pos = joints[:, list(ARM_SLOTS["shoulder"])] + transl[:, None]
    bones = arm_rest_bones(rest)
    upper_arm, forearm = bones["upper_arm"], bones["forearm"]
    upper_axis = upper_arm / torch.linalg.vector_norm(upper_arm, dim=-1, keepdim=True)
    hand_off = knuckle_offsets(rest, wrist_g)                                        # (n, 2, 5, 3) camera, fixed
    theta_sh0 = body_pose[:, list(SHOULDER_BODY_ROWS)].clone()
    theta_el0 = body_pose[:, list(ELBOW_BODY_ROWS)].clone()
    loop = torch.float32
    (collar_glob, shoulder_pos, upper_arm, forearm, upper_axis, cam_l, kp_l, conf_l, hand_l, hand_wl, hand_off,
     theta_sh0, theta_el0) = (t.to(loop) for t in (collar_glob, shoulder_pos, upper_arm, forearm, upper_axis,
                                                    cam_t, kp, conf_t, hand_t, hand_w, hand_off, theta_sh0,
                                                    theta_el0))
    focal_l, principal_l = focal_t.to(loop), principal_t.to(loop)
    theta_sh = theta_sh0.clone().requires_grad_(True)
    theta_el = theta_el0.clone().requires_grad_(True)
    inv_s = 1.0 / cam_l[:, :1]
    weights_2d = settings.weight_2d * conf_l * inv_s                                   # (n, 6)
    weights_hand = (settings.weight_2d * settings.weight_hand_2d * hand_wl * inv_s[..., None])    # (n, 2, 5)
    optimiser = torch.optim.Adam([theta_sh, theta_el], lr=settings.learning_rate)
    schedule = torch.optim.lr_scheduler.LinearLR(optimiser, 1.0, 0.1, total_iters=max(settings.iterations, 1))
    for _ in range(settings.iterations):
        optimiser.zero_grad(set_to_none=True)
        shoulder_glob = collar_glob @ rotvec_to_rotmat(theta_sh)
        elbow_glob = shoulder_glob @ rotvec_to_rotmat(theta_el)
        elbow_pos = shoulder_pos + (shoulder_glob @ upper_arm[..., None])[..., 0]
        wrist_pos = elbow_pos + (elbow_glob @ forearm[..., None])[..., 0]
        points = torch.cat((shoulder_pos, elbow_pos, wrist_pos), dim=1)
        residual = (project(points, cam_l, focal_l, principal_l, settings.camera) - kp_l).abs().sum(-1)
        hand_points = wrist_pos[:, :, None] + hand_off                                 # (n, 2, 5, 3)
        hand_uv = project(hand_points.reshape(len(idx), 10, 3), cam_l, focal_l, principal_l,
                          settings.camera).reshape(-1, 2, 5, 2)
        hand_res = (hand_uv - hand_l).abs().sum(-1)                                    # (n, 2, 5)
        loss = ((weights_2d * residual).sum() + (weights_hand * hand_res).sum()
                + settings.weight_reg * (((theta_sh - theta_sh0) ** 2).sum() + ((theta_el - theta_el0) ** 2).sum()))
        loss = loss + _limits_and_prior(theta_sh, theta_el, upper_axis, body_pose.to(loop), settings, pose_prior)
        loss.backward()
        optimiser.step()
        schedule.step()
    out = params["body_pose"].copy()
    refined = out[idx.numpy()]
    refined[:, list(SHOULDER_BODY_ROWS)] = theta_sh.detach().numpy()
    refined[:, list(ELBOW_BODY_ROWS)] = theta_el.detach().numpy()
    out[idx.numpy()] = refined
    return out


