"""The smoother's final image-consistency pass (issue 10, "smoothing must not undo the image fit").

The Whittaker smoother (operators/smooth.py) smooths every rotation of the kinematic chain on its own; composed
down the arm, the smoothed shoulders, elbows and wrists drift off the image evidence the refinement had fitted
(selfie_signing: right wrist 16.7 px after refinement, 27.3 px after smoothing). This pass runs after it and
re-fits the arm chains of ALL frames of a shard at once, with the temporal penalty on what the image sees, the
joint POSITIONS, instead of on each rotation:

    min over theta_sh, theta_el (N, 2, 3)
        sum_t sum_j c_tj |pi(p_tj) - k_tj|^2 / s_t^2                          (2D data, metres at the signer)
      + l1 |D1 P|^2 + l2 |D2 P|^2 + l3 |D3 P|^2                                (P: elbows, wrists, knuckles, m)
      + w_reg |theta - theta_smoothed|^2

- data: the pose keypoints of shoulders, elbows, wrists (confidence >= refine.min_keypoint_confidence) and, with
  `refine.joints = "shoulders_elbows"`, the hand estimator's wrist and knuckles (times refine.weight_hand_2d),
  with `refine.joints = "arms"` its 16 hand landmarks (`arm_fit.hand_targets`) - the same targets and weights as
  the refinement (`refine.supervision`, `refine.hand_supervision`);
- temporal: the smoother's own body weights (smooth.weight_velocity / acceleration / jerk) times
  `smooth.image_pass_temporal_scale` (default 0.1); difference windows that cross a segment (cut or video
  boundary) are left out, as in the smoother. Against a data weight c ~ 1, l3 = 10 x 0.1 = 1 puts the -3 dB point
  of the jerk term where (2 sin(w / 2))^6 = 1, w = pi / 3 rad/frame, i.e. fps / 6 (5 Hz at 30 fps; the parameter
  smoother's body jerk term alone: 3.2 Hz). The scale was chosen on the synthetic ground truth
  (benchmarks/integration.py, 20 x 150 frames, refine.joints = shoulders; scale 1.0 at 150 iterations, 0.1 and
  0.01 at 50): scale 1.0 / 0.1 / 0.01
  -> body PA-MPVPE 8.88 / 8.92 / 9.51 mm (pass off: 8.83), MPJPE 17.95 / 18.08 / 19.63 mm (off: 18.07), arm
  joints 20.01 / 20.07 / 21.35 mm (off: 20.35), jitter reduction 0.990 / 0.986 / 0.979 (off: 0.986). 0.01 breaks
  the 5 % bound on the synthetic figures; 0.1 is the weakest (the most image-faithful on real video) within it;
  scale 1.0 was also measured at 150 iterations and is too slow for the 1000 us/frame budget;
- w_reg = IMAGE_PASS_REG (1e-3 per rad^2: it only holds frames that carry no 2D evidence, and gauges the elbow's
  twist, which moves no supervised point; chosen small against the data term, ~ (0.01 m)^2 per keypoint);
- the wrists' smoothed GLOBAL rotations are kept (the knuckles hang from them), and the forearms are re-solved for
  them afterwards (`align.realign_forearms`), so the hand orientation, the exact wrist alignment and the zero
  wrist twist of the smoother's output all hold after this pass too.
With `refine.joints = "arms"` the pass also turns each wrist's global rotation (fit_wrists): the hand estimator's
16 landmarks pin the hand's orientation down, and the smoothed orientation had moved off them (shared clips,
benchmarks/realvideo.py, hand joints after smoothing: asl_house 0.172 / 0.140 -> 0.146 / 0.122, asl_wrong_what R
0.163 -> 0.155, selfie_signing R 0.359 -> 0.279 hand sizes; synthetic figures unchanged within 0.1 mm, jitter
reduction 0.985 -> 0.984). The forearms are then re-solved for the turned wrists.
Otherwise only the shoulders' and elbows' local rotations change; everything else is the smoother's. Adam over all
frames (the temporal terms couple them), IMAGE_PASS_ITERATIONS steps, lr decayed linearly to a tenth.
"""
from __future__ import annotations

import numpy as np
import torch
from tamaththul3d.kinematics.fk import forward_kinematics
from tamaththul3d.kinematics.rotations import rotvec_to_rotmat

from .align import (
    ARM_SLOTS,
    ARM_TREE_JOINTS,
    ARM_TREE_PARENTS,
    SIDES,
    arm_rest_bones,
    local_arm_rotmats,
)
from .camera import CameraModel, project
from .refine import _ELBOW_BODY_IDX, _SHOULDER_BODY_IDX, HAND_TARGET_JOINTS

IMAGE_PASS_ITERATIONS = 50
IMAGE_PASS_LR = 1e-2
IMAGE_PASS_REG = 1e-3
#: fit_wrists: the prior on each wrist turn, per rad^2 (0.1 rad costs as much as one hand landmark 1 cm off, in the
#: pass's squared metres at the signer: loose, so the 16 landmarks decide and the temporal terms smooth).
WRIST_TURN_REG = 1e-2
#: With the 16 hand joints as targets (MANO order), the ones the temporal terms follow: wrist and 4 knuckles.
TEMPORAL_HAND = (0, 1, 4, 7, 10)
_STENCILS = {1: (-1.0, 1.0), 2: (1.0, -2.0, 1.0), 3: (-1.0, 3.0, -3.0, 1.0)}


def _differences(points: torch.Tensor, segment: torch.Tensor, order: int) -> torch.Tensor:
    """k-th finite differences over frames of points (N, ...) with windows inside one segment: (N - k, ...)."""
    c = _STENCILS[order]
    n = points.shape[0]
    d = sum(c[i] * points[i:n - order + i] for i in range(order + 1))
    same = (segment[order:] == segment[:n - order]).to(points.dtype)
    return d * same.reshape((-1,) + (1,) * (points.ndim - 1))


def image_consistency_pass(global_orient: torch.Tensor, body_pose: torch.Tensor, rest_joints: torch.Tensor,
                           transl: torch.Tensor, cam: torch.Tensor, keypoints_2d: np.ndarray, conf: np.ndarray,
                           hand_targets: np.ndarray, hand_weights: np.ndarray, wrist_glob: torch.Tensor,
                           segment: np.ndarray, lambdas: np.ndarray, weight_hand_2d: float,
                           iterations: int = IMAGE_PASS_ITERATIONS, temporal_scale: float = 1.0,
                           focal: torch.Tensor | None = None, principal: torch.Tensor | None = None,
                           camera: CameraModel = "weak_perspective",
                           hand_offsets: np.ndarray | None = None,
                           fit_wrists: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Re-fit the shoulders' and elbows' local rotations of all frames to the 2D evidence (module docstring).

    global_orient (N, 3), body_pose (N, 21, 3) radians (the smoother's output, float64); rest_joints (N, 55, 3) m;
    transl (N, 3) m; cam (N, 3) (s px/m, tx, ty); keypoints_2d (N, 6, 2) px and conf (N, 6) from
    `refine.supervision` (SUPERVISED order); hand_targets (N, 2, 5, 2) px and hand_weights (N, 2) from
    `refine.hand_supervision`; wrist_glob (N, 2, 3, 3) the wrists' (smoothed) global rotations; segment (N,) int
    smoothing segments (one id per (video, segment) of the shard); lambdas (3,) velocity, acceleration, jerk.
    hand_offsets: (N, 2, K, 3) m, camera frame: the hand points' offsets from the wrist, when hand_targets are
    (N, 2, K, 2) other than the wrist and knuckles (`refine.joints = "arms"`: the 16 hand joints,
    `arm_fit.hand_offsets`); None: the wrist and knuckles from the rest pose and wrist_glob.
    fit_wrists: also turn each wrist's global rotation (a world-frame rotation per frame and side, the hand's
    points turning with it about the wrist) to the hand landmarks, with the same temporal terms: the smoother's
    wrist orientation, fitted to the image again (`refine.joints = "arms"`, whose targets pin the orientation down).
    Returns (body_pose (N, 21, 3) float64 with new shoulder and elbow rotations, wrist_glob (N, 2, 3, 3) float64:
    the wrists' global rotations after the pass, = the input unless fit_wrists); the forearm re-solve for them is
    the caller's.
    """
    n = body_pose.shape[0]
    conf_t = torch.from_numpy(conf)
    hand_w = torch.from_numpy(hand_weights)
    if iterations == 0 or n == 0 or not bool((conf_t.sum() + hand_w.sum()) > 0):
        return body_pose.clone(), wrist_glob.clone()
    local = local_arm_rotmats(global_orient, body_pose)
    glob, joints = forward_kinematics(local, rest_joints[:, list(ARM_TREE_JOINTS)], ARM_TREE_PARENTS)
    loop = torch.float32
    collar_glob = glob[:, list(ARM_SLOTS["collar"])].to(loop)
    shoulder_pos = (joints[:, list(ARM_SLOTS["shoulder"])] + transl[:, None]).to(loop)
    bones = arm_rest_bones(rest_joints)
    upper_arm, forearm = bones["upper_arm"].to(loop), bones["forearm"].to(loop)
    if hand_offsets is None:
        offsets = torch.stack([rest_joints[:, list(HAND_TARGET_JOINTS[s])]
                               - rest_joints[:, HAND_TARGET_JOINTS[s][0], None] for s in SIDES], dim=1)  # wrist frame
        hand_off = torch.einsum("nsij,nsmj->nsmi", wrist_glob, offsets).to(loop)      # (N, 2, 5, 3) camera, fixed
    else:
        hand_off = torch.from_numpy(np.asarray(hand_offsets)).to(loop)                # (N, 2, K, 3) camera, fixed
    k_hand = hand_off.shape[2]
    hand_l = torch.from_numpy(hand_targets).to(loop)
    if hand_offsets is not None and camera != "perspective":
        from .arm_fit import (
            hand_targets_at_scale,  # the same targets as the `arms` refinement
        )
        hand_l = hand_targets_at_scale(hand_l, hand_off, cam[:, 0].to(loop))
    cam_l = cam.to(loop)
    focal_l = (torch.ones(n, 2) if focal is None else focal).to(loop)
    principal_l = (cam[:, 1:] if principal is None else principal).to(loop)
    inv_s2 = 1.0 / cam_l[:, :1].clamp_min(1e-6) ** 2
    kp_l, conf_l = torch.from_numpy(keypoints_2d).to(loop), conf_t.to(loop)
    w_pose = conf_l * inv_s2                                                           # (N, 6)
    w_hand = weight_hand_2d * hand_w.to(loop) * inv_s2                                 # (N, 2)
    seg = torch.from_numpy(np.asarray(segment))
    theta_sh0 = body_pose[:, list(_SHOULDER_BODY_IDX)].to(loop)
    theta_el0 = body_pose[:, list(_ELBOW_BODY_IDX)].to(loop)
    theta_sh = theta_sh0.clone().requires_grad_(True)
    theta_el = theta_el0.clone().requires_grad_(True)
    turn = torch.zeros(n, 2, 3, dtype=loop, requires_grad=fit_wrists)                 # world-frame wrist turns
    optimiser = torch.optim.Adam([theta_sh, theta_el] + ([turn] if fit_wrists else []), lr=IMAGE_PASS_LR)
    schedule = torch.optim.lr_scheduler.LinearLR(optimiser, 1.0, 0.1, total_iters=max(iterations, 1))
    lam = [float(v) * temporal_scale for v in lambdas]
    for _ in range(iterations):
        optimiser.zero_grad(set_to_none=True)
        shoulder_glob = collar_glob @ rotvec_to_rotmat(theta_sh)
        elbow_glob = shoulder_glob @ rotvec_to_rotmat(theta_el)
        elbow_pos = shoulder_pos + (shoulder_glob @ upper_arm[..., None])[..., 0]
        wrist_pos = elbow_pos + (elbow_glob @ forearm[..., None])[..., 0]
        arm = torch.cat((shoulder_pos, elbow_pos, wrist_pos), dim=1)                  # SUPERVISED order (N, 6, 3)
        data = (w_pose * ((project(arm, cam_l, focal_l, principal_l, camera) - kp_l) ** 2).sum(-1)).sum()
        off = hand_off if not fit_wrists else torch.einsum("nsij,nskj->nski", rotvec_to_rotmat(turn), hand_off)
        hand_pts = wrist_pos[:, :, None] + off                                          # (N, 2, K, 3)
        hand_uv = project(hand_pts.reshape(n, 2 * k_hand, 3), cam_l, focal_l, principal_l,
                          camera).reshape(n, 2, k_hand, 2)
        data = data + (w_hand * ((hand_uv - hand_l) ** 2).sum((-1, -2))).sum()
        # The temporal terms on the elbow, the wrist and the four knuckles (MANO order 0, 1, 4, 7, 10 when the
        # 16 hand joints are targets): the hand's points move rigidly with the wrist here, so more of them
        # would only weigh the same motion more (and cost a third of the pass).
        moving = torch.cat((elbow_pos[:, :, None], hand_pts if k_hand <= 5 else hand_pts[:, :, list(TEMPORAL_HAND)]),
                           dim=2)                                                       # (N, 2, 6, 3)
        temporal = sum(l * (_differences(moving, seg, k + 1) ** 2).sum() for k, l in enumerate(lam) if l > 0
                       and n > k + 1)
        reg = IMAGE_PASS_REG * (((theta_sh - theta_sh0) ** 2).sum() + ((theta_el - theta_el0) ** 2).sum())
        if fit_wrists:
            reg = reg + WRIST_TURN_REG * (turn ** 2).sum()
        loss = data + temporal + reg
        loss.backward()
        optimiser.step()
        schedule.step()
    out = body_pose.clone()
    out[:, list(_SHOULDER_BODY_IDX)] = theta_sh.detach().to(out.dtype)
    out[:, list(_ELBOW_BODY_IDX)] = theta_el.detach().to(out.dtype)
    wrists = wrist_glob.clone()
    if fit_wrists:
        wrists = rotvec_to_rotmat(turn.detach().to(wrist_glob.dtype)) @ wrist_glob
    return out, wrists
