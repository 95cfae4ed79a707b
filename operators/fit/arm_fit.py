"""The arm-chain fit of `refine.joints = "arms"`: the whole arm and the camera put on the 2D evidence.

The paper's refinement frees the shoulders only; `shoulders_elbows` frees the elbows too. Neither can move the
SHOULDER JOINTS (their positions hang from the collars and the camera), nor make the avatar's hand the size the
image shows it (a weak-perspective camera draws a hand 0.3 m in front of the torso at the torso's scale; the
figures are in docs/decisions.md). This fit frees what those errors need, for all frames of a shard at once (independent except for the focal length):

    collars, shoulders, elbows: (N, 2, 3) local rotations   -> the shoulder joints move (collars), the arms aim
    `perspective` only: shift (N, 2) m, log s (N,)          -> the root's lateral position (transl x, y) and the
                                                               camera's scale s = f / transl_z (px/m at the root)
    `perspective` only: log f, one per video                -> the focal length, i.e. the depth relief: at fixed
                                                               s the root's image does not move, only how much
                                                               nearer points grow (the hands)
    `estimate_shape`: a step on the betas, one per video    -> the lengths of the collar bones, upper arms,
                                                               forearms and hands (and where the collars sit)
    `head_depth` (perspective, with head estimates): the     -> how far the video's frames sit from the camera
    head's depth level, one per video                          on the whole, which the face cannot say

    L = sum_j c_j rho(pi(p_j) - k_j) / s                    pose shoulders, elbows, wrists (confidence c_j)
      + w_hand sum_side c_side sum_m rho(pi(q_m) - h_m) / s  the hand estimator's 16 hand landmarks (wrist + 15
                                                             finger joints, MANO order), c_side its score
      + w_reg (|d theta_sh|^2 + |d theta_el|^2) + w_collar |d theta_collar|^2      (d: from the aligned pose)
      + w_scale (d log s)^2 + w_focal ((log f - log f0) / sigma_f)^2 + depth guard + the shoulders' joint limits
      + w_shape |d beta / sigma_beta|^2                        (per video)
      + sum_side (r_ray^2 / 2 + rho_1(r_contact) + |r_pen|^2 / 2) / s   the depth operator's evidence (`depth`,
                                                                       perspective) and non-penetration
      + r_head^2 / (2 s)                                       the head's depth against the face's (`head_depth`)

rho(e) = sqrt(|e|^2 + eps^2) - eps (Charbonnier, eps = 1 px): the paper's L1 beyond a pixel, smooth at 0; rho_1
the same in standard deviations (`depth_terms.charbonnier`, core one standard deviation).
r_ray: each wrist along its viewing ray against the hand_depth table's position, relative to the head where the
frame has a head estimate, whitened by its standard deviation (`depth_terms.wrist_targets`); r_contact: where the
table says a hand touches the face, the other hand or the torso, the depth gap to the surface it is seen over
(`depth_terms.seen_over_gap`), whitened by the surfaces' own standard deviation, `[depth] finger_radius_m`
(given the touch, the gap is 0 up to how well the meshes model the skin), robust beyond the largest gap the
decision could call a touch (a contact far from closing pulls with a bounded force); r_pen: each sampled hand
vertex's depth inside the head, torso or other hand (`depth_terms.penetration_depths`), over the same radius, on
every frame with samples. All are in standard deviations, with no weight of their own, and enter at the exchange
the 2D rows make in their core (one standard deviation costs what one pixel does: / s); all are taken with the
root and the focal length where the fit started: they move the arms (the rays also the shape; the contact and
non-penetration rows are left out of the shape pass), and the torso's placement stays the 2D evidence's.
r_head: the avatar's head depth over the focal length, log(z_head / f) = log(1 / s + o_z / f) (o_z the head's depth
offset from the root), against the face's, log(z_face / f_table) (`depth_terms.head_depth_targets`), plus the
video's head level: the face's 2D size gives the head's depth on every frame to its fit's own precision
(docs/depth_and_contact.md has it measured) but only up to the face's metric size, one unknown factor per video. So
the level is a free variable of each video (no prior: the torso's 2D and the focal length decide it, as without the
row), and the row, whitened by the face fit's relative standard deviation, moves each frame's camera scale to the
face's profile: a body estimator's per-frame scale, or a pose model's shoulders widening with the arms' pose, no
longer moves the signer towards the camera and back.
q_m = wrist + o_m: the hand's joints hang from the wrist with the camera-frame offsets o_m of the aligned table
(its wrist GLOBAL rotation and finger pose, both kept: the forearm is re-solved for that rotation afterwards), so
the hand moves rigidly with the wrist and the fit places it. Under `perspective` its 2D size is its depth: the
hand estimator's hand size pulls the hand to the depth it was seen at, which the arm must reach, and across a
video that is what tells the focal length. Under `weak_perspective` a hand is drawn at the root's scale whatever
its depth, so the camera is not freed and the landmarks are first scaled about their wrist to the avatar hand's
own 2D size (`hand_targets_at_scale`): the hand is placed and turned as seen, not dragged by a size it cannot
have. Every term is in metres at the signer (pixels / s), so no weight depends on resolution or distance.

The shape step. The body estimator's shape need not be the one the image shows: the embedded body backend fits its
betas to MediaPipe's metric world landmarks, and the avatar's elbow can then fall short of its keypoint ALONG the
upper arm: no rotation makes a bone longer. So the betas of each video get one step d beta (all K = 10 by default),
with a Gaussian prior around the estimator's as wide as the estimator says its shape is uncertain (the body table's
`betas_std`, shape-space standard deviations per beta, the median over the video), and the betas clamped to
+-SHAPE_BETA_LIMIT. The width is the estimator's: betas that are known to be close move only where the image says
much, those from MediaPipe's bone lengths on a real signer (the embedded backend) more readily. The step is exact, not
linearised: the rest joints are linear in the betas (J_shapedirs) and FK at fixed rotations is linear in the rest
skeleton, so every bone and the collars' posed positions move linearly with d beta, and the hands' camera-frame
offsets by `hand_offsets_shape_jacobian`. Overall size is not observable from one view (a larger signer farther away
looks the same); the prior keeps it, the ratios the image shows move. The shape is fitted in a first pass on
SHAPE_FRAMES_PER_VIDEO frames spread over each video (`spread_frames`; each standing for its share of the video's
frames), with their arms and camera free too, then every frame is fitted on that shape: a per-video quantity needs a
few views, and its K columns would double every frame's normal equations.

The depth flips (`depth_flips`, perspective). One view fixes each bone's far joint up to two points of its viewing
ray, so an arm has four depth configurations with the same image (forearm, upper arm or both flipped:
`arm_chain.depth_flipped_arm`), and a local fit stays in the one it starts in: the body estimator's. On a touch
episode (`depth_terms.touch_episodes`: a run of frames on which a hand touches) the other three are fitted too,
from the fitted state flipped, each with the body estimator's pose flipped the same way as its prior, and the
episode keeps the configuration of lowest objective summed over its frames plus the jumps it makes at the
episode's ends (`_ChainProblem.best_of_depth_flips`). No weight of its own: the jumps are metres at the signer, as
the 2D rows are.

Constants (chosen from anatomy and units, not on the shared clips):
- w_hand = 1: each detected 2D point counts once, by its detector's confidence (a pose keypoint by its
  visibility, a hand landmark by the hand score); the hand then decides where the hand is (16 points on a crop
  at 4-8x the pose model's resolution) and the pose keypoints where the arm is;
- w_reg = 1 per rad^2 (as refine: 0.1 rad costs as much as 1 cm of 2D residual); w_collar = 4: the collar bone
  (~0.15 m) moves the shoulder 1.5 cm per 0.1 rad, and the collar's range is a quarter of the shoulder's;
- w_scale = 1: a 10 % change of the camera's scale costs as much as 1 cm of 2D residual;
- the focal prior: log f0 from `body.fov_deg` (a phone's 69.4 degrees), sigma_f = FOCAL_LOG_SIGMA = 0.5 (a factor
  of 1.65: 46-98 degrees at 1 sigma), w_focal = 1;
- the depth guard keeps every arm joint at least MIN_FIT_DEPTH_M = 0.15 m in front of the camera;
- the shape prior: w_shape = 1 (`refine.weight_shape`) at the body estimator's own `betas_std` (the betas are
  unit-variance over the model's training population; operators/body.py has each backend's), the clamp
  SHAPE_BETA_LIMIT = 3 (the embedded body backend's); SHAPE_FRAMES_PER_VIDEO = 16 is a cost bound (the synthetic
  round trip recovers the bone lengths to 4 mm from 16 frames).
Solved by batched Levenberg-Marquardt (`_ChainProblem`): closed-form Jacobians, one small normal-equation block per
frame, the per-video focal length and shape eliminated by their Schur complement (`solvers.solve_shared`), a step
kept per video where it lowers the objective (`solvers.next_damping`); at most `iterations` steps.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
import torch
from tamaththul3d.kinematics.fk import forward_kinematics
from tamaththul3d.kinematics.rotations import cross_rows, rotmat_between, rotmat_to_rotvec, rotvec_to_rotmat

from .arm_chain import arm_rest_bones, depth_flipped_arm, local_arm_rotmats, shoulder_swing_twist_angles
from .camera import CameraModel, pixel_jacobian, project
from .depth_terms import (ANCHOR_OTHER_WRIST, DepthTargets, charbonnier, head_depth_targets, penetration_depths,
                          seen_over_gap, touch_episodes, wrist_targets)
from .evidence import hand_targets_at_scale, per_landmark
from .indices import ARM_SLOTS, ARM_TREE_JOINTS, ARM_TREE_PARENTS, COLLAR_BODY_ROWS, ELBOW_BODY_ROWS, SHOULDER_BODY_ROWS
from .solvers import marquardt, next_damping, solve_shared

FOCAL_LOG_SIGMA = 0.5
MIN_FIT_DEPTH_M = 0.15
#: The head's depth level per video has no prior (the torso's 2D decides it); this precision only keeps its
#: normal equation regular in a video without a head estimate.
HEAD_LEVEL_PRECISION = 1e-9
#: The data term's smooth core (px): below it the residual counts quadratically (`_robust_px`).
ROBUST_EPS_PX = 1.0
#: The clamp of the betas the per-video shape step (`estimate_shape`) makes (as the embedded body backend's: 3
#: standard deviations, no observation makes a monster). Its prior's width is the body estimator's `betas_std`.
SHAPE_BETA_LIMIT = 3.0
#: Frames per video of the shape pass (`fit_arm_chains`), spread over the video: a cost bound (the shape's columns
#: about double a frame's normal equations), not an accuracy one (tests/operators/test_arm_fit.py recovers the bone
#: lengths from 16 frames).
SHAPE_FRAMES_PER_VIDEO = 16
#: The arm's other depth configurations (`_ChainProblem.flipped`): (upper arm flipped, forearm flipped).
DEPTH_FLIPS = ((False, True), (True, False), (True, True))


#: The fit's own prior weights (module docstring: chosen from units): the collars' rotations, the camera's log
#: scale and the focal length's log prior.
COLLAR_WEIGHT = 4.0
SCALE_WEIGHT = 1.0
FOCAL_WEIGHT = 1.0


@dataclass(frozen=True)
class ArmFitWeights:
    """The fit's weights and switches. The first twelve come from the [refine] section (refine builds them:
    `arm_fit_weights`), so they have no default here; the last five are the fit's own constants."""
    hand: float
    reg: float
    joint_limits: float
    shoulder_swing_limit_deg: float
    shoulder_twist_limit_deg: float
    iterations: int
    estimate_focal: bool
    estimate_shape: bool
    shape: float
    depth_flips: bool
    head_depth: bool
    collar: float = COLLAR_WEIGHT
    scale: float = SCALE_WEIGHT
    focal: float = FOCAL_WEIGHT
    shape_limit: float = SHAPE_BETA_LIMIT


def spread_frames(active: np.ndarray, groups: np.ndarray, per_group: int) -> np.ndarray:
    """(N,) bool: at most `per_group` of each group's active frames, spread evenly over them (the first of each of
    `per_group` equal runs of its active frames, in order); all of them where there are fewer.

    active: (N,) bool; groups: (N,) int (frames of one video, in frame order)."""
    active = np.asarray(active, bool)
    groups = np.asarray(groups, np.int64)
    out = np.zeros(len(active), bool)
    idx = np.flatnonzero(active)
    if not len(idx):
        return out
    order = idx[np.argsort(groups[idx], kind="stable")]
    g = groups[order]
    start = np.r_[True, g[1:] != g[:-1]]
    first = np.maximum.accumulate(np.where(start, np.arange(len(order)), 0))
    rank = np.arange(len(order)) - first
    count = np.bincount(g, minlength=int(groups.max()) + 1)[g]
    bins = rank * per_group // count
    out[order] = (rank == 0) | (bins != (rank - 1) * per_group // count)
    return out


def _robust_px(residual: torch.Tensor) -> torch.Tensor:
    """Per-point robust distance (...,) px of 2D residuals (..., 2): the Charbonnier sqrt(|r|^2 + eps^2) - eps with
    eps = ROBUST_EPS_PX, i.e. L1-like (the paper's) beyond a pixel, so an outlier pulls with a bounded force, and
    smooth near 0, so Gauss-Newton steps converge onto exact targets instead of chattering about the L1 kink."""
    return torch.sqrt((residual * residual).sum(-1) + ROBUST_EPS_PX ** 2) - ROBUST_EPS_PX


def fit_arm_chains(global_orient: torch.Tensor, body_pose: torch.Tensor, rest_joints: torch.Tensor,
                   transl: torch.Tensor, scale: torch.Tensor, principal: torch.Tensor, focal: torch.Tensor,
                   camera: CameraModel, pose_uv: np.ndarray, pose_w: np.ndarray, hand_uv: np.ndarray,
                   hand_w: np.ndarray, hand_off: np.ndarray, groups: np.ndarray, focal0: np.ndarray,
                   weights: ArmFitWeights, shape_dirs: torch.Tensor | None = None,
                   hand_off_shape: np.ndarray | None = None, betas0: np.ndarray | None = None,
                   depth: DepthTargets | None = None, betas_std: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Fit collars, shoulders, elbows, camera scale and root shift of every frame (module docstring).

    global_orient (N, 3), body_pose (N, 21, 3) radians; rest_joints (N, 55, 3) m; transl (N, 3) m; scale (N,) px/m
    (the weak camera's s); principal (N, 2) px: the weak camera's (tx, ty) / the pinhole's centre (u = s (x +
    transl_x) + tx under weak perspective); focal (N,) px; camera: the run's model; pose_uv (N, 6, 2) px and pose_w
    (N, 6) (refine.SUPERVISED order: shoulders, elbows, wrists; weight 0 = unused); hand_uv (N, 2, 16, 2) px,
    hand_w (N, 2, 16) per landmark, or (N, 2) per side (`hand_targets`); hand_off (N, 2, 16, 3) m (`hand_offsets`); groups (N,) int: frames of one video
    share one focal length (and one shape); focal0 (G,) px: each group's prior focal length.
    With `weights.estimate_shape` and shape_dirs given, each group also gets one shape step: shape_dirs (55, 3, K)
    m per unit beta, the rest joints' shape directions (`BodyModel.J_shapedirs[..., :K]`); hand_off_shape
    (N, 2, 16, 3, K) m, the derivative of hand_off by the betas (`hand_offsets_shape_jacobian`);
    betas0 (N, K), the frames' betas (for the clamp +- weights.shape_limit on betas0 + the step); betas_std (N,)
    the body estimator's shape uncertainty on each frame (shape-space standard deviations per beta; the body
    table's `betas_std`): each group's step has the prior N(0, sigma^2) per beta at weight weights.shape, sigma
    the median over the group's frames.
    depth: the depth operator's targets (`depth_terms.DepthTargets`; perspective only): each wrist and the head
    along their rays, and the touching hands' contacts, as whitened rows beside the 2D rows.
    Returns arrays in the inputs' dtype: body_pose (N, 21, 3), transl (N, 3) (transl_z = f / s), scale (N,),
    focal (N,) (each video's fitted focal length; the input where it is not estimated), betas_delta (N, K) (the
    step added to each frame's betas, one per video; zeros where not estimated, K = 0 without shape_dirs).
    Frames without any target keep everything but the focal length's depth (transl_z = f / s) and the video's shape
    step exactly.
    """
    n = body_pose.shape[0]
    groups = np.asarray(groups, dtype=np.int64)
    num_groups = int(groups.max()) + 1 if n else 0
    hand_w = per_landmark(np.asarray(hand_w), hand_off.shape[2])
    pose_w_t, hand_w_t = torch.from_numpy(pose_w), torch.from_numpy(hand_w)
    active = ((pose_w_t > 0).sum(-1) >= 2) | (hand_w_t.sum((-1, -2)) > 0)
    fit_shape = weights.estimate_shape and shape_dirs is not None and hand_off_shape is not None
    num_shape = int(shape_dirs.shape[-1]) if fit_shape else 0
    if fit_shape and (betas0 is None or np.shape(betas0)[0] != n or np.shape(betas0)[1] < num_shape):
        raise ValueError(f"the shape step needs betas0 (N={n}, >= {num_shape}) with shape_dirs; got "
                         f"{None if betas0 is None else np.shape(betas0)}")
    if fit_shape and (betas_std is None or np.shape(betas_std) != (n,)
                      or not bool(np.all(np.asarray(betas_std) > 0))):
        raise ValueError(f"the shape step needs betas_std (N={n},), the body estimator's shape uncertainty (> 0 "
                         f"shape-space standard deviations; the body table's betas_std), with shape_dirs; got "
                         f"{None if betas_std is None else np.asarray(betas_std)[:5]}")
    if weights.iterations == 0 or not bool(active.any()):
        return {"body_pose": body_pose.clone().numpy(), "transl": transl.clone().numpy(),
                "scale": scale.clone().numpy(), "focal": focal.clone().numpy(),
                "betas_delta": np.zeros((n, num_shape), dtype=body_pose.numpy().dtype)}
    if fit_shape:
        # Two passes: the shape on SHAPE_FRAMES_PER_VIDEO frames spread over each video (with the arms and camera of
        # those frames free too), then every frame on that shape. One shape per video is pinned by a few views of
        # the arms, and the shape's K columns in the per-frame blocks would otherwise double the fit's cost.
        # Each chosen frame stands for the video's active frames around it (weight = active / chosen), so that the
        # shape's prior weighs against the whole video's evidence, as in a fit on every frame. The shape pass takes
        # the depth rays but not the contact and non-penetration rows: a touch on a few frames must not set the
        # arm lengths of the whole video (shortened to reach a chin, they move every other frame's elbows off
        # their keypoints; docs/depth_and_contact.md); the contact moves each frame's arm rotations.
        sel = spread_frames(active.numpy(), groups, SHAPE_FRAMES_PER_VIDEO)
        num_active = np.bincount(groups, weights=active.numpy(), minlength=num_groups)
        num_chosen = np.bincount(groups, weights=sel, minlength=num_groups)
        stand_for = np.where(sel, num_active[groups] / np.maximum(num_chosen[groups], 1), 0.0)[:, None]
        first = _fit_pass(global_orient, body_pose, rest_joints, transl, scale, principal, focal, camera,
                          pose_uv, pose_w * stand_for, hand_uv, hand_w * stand_for[..., None], hand_off, groups, focal0,
                          weights, shape_dirs, hand_off_shape, betas0,
                          None if depth is None else depth.weighted(stand_for[:, 0]).without_surfaces(), betas_std)
        d = torch.from_numpy(first["betas_delta"]).to(rest_joints.dtype)                  # (N, K)
        dirs = shape_dirs.to(rest_joints.dtype)
        rest_shaped = rest_joints + (dirs[None] * d[:, None, None, :]).sum(-1)
        off_shaped = hand_off + (np.asarray(hand_off_shape) * first["betas_delta"][:, None, None, None, :]).sum(-1)
        out = _fit_pass(global_orient, body_pose, rest_shaped, transl, scale, principal, focal, camera,
                        pose_uv, pose_w, hand_uv, hand_w, off_shaped.astype(hand_off.dtype), groups, focal0, weights,
                        depth=depth)
        out["betas_delta"] = first["betas_delta"]
        return out
    return _fit_pass(global_orient, body_pose, rest_joints, transl, scale, principal, focal, camera, pose_uv, pose_w,
                     hand_uv, hand_w, hand_off, groups, focal0, weights, depth=depth)


def _fit_pass(global_orient: torch.Tensor, body_pose: torch.Tensor, rest_joints: torch.Tensor,
              transl: torch.Tensor, scale: torch.Tensor, principal: torch.Tensor, focal: torch.Tensor,
              camera: CameraModel, pose_uv: np.ndarray, pose_w: np.ndarray, hand_uv: np.ndarray,
              hand_w: np.ndarray, hand_off: np.ndarray, groups: np.ndarray, focal0: np.ndarray,
              weights: ArmFitWeights, shape_dirs: torch.Tensor | None = None,
              hand_off_shape: np.ndarray | None = None, betas0: np.ndarray | None = None,
              depth: DepthTargets | None = None, betas_std: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """One Levenberg-Marquardt fit of every active frame (`fit_arm_chains`' arguments and result); with
    shape_dirs, hand_off_shape, betas0 and betas_std (and weights.estimate_shape) one shape step per group too."""
    n = body_pose.shape[0]
    groups = np.asarray(groups, dtype=np.int64)
    num_groups = int(groups.max()) + 1 if n else 0
    pose_w_t, hand_w_t = torch.from_numpy(pose_w), torch.from_numpy(hand_w)
    active = ((pose_w_t > 0).sum(-1) >= 2) | (hand_w_t.sum((-1, -2)) > 0)
    body_out = body_pose.clone()
    transl_out, scale_out, focal_out = transl.clone(), scale.clone(), focal.clone()
    estimate_focal = weights.estimate_focal and camera == "perspective"
    fit_shape = weights.estimate_shape and shape_dirs is not None and hand_off_shape is not None
    num_shape = int(shape_dirs.shape[-1]) if fit_shape else 0
    delta_out = np.zeros((n, num_shape), dtype=body_pose.numpy().dtype)
    if weights.iterations == 0 or not bool(active.any()):
        return {"body_pose": body_out.numpy(), "transl": transl_out.numpy(), "scale": scale_out.numpy(),
                "focal": focal_out.numpy(), "betas_delta": delta_out}
    idx = torch.nonzero(active)[:, 0]
    # float32: the fit converges to the same pose as in float64 (test_arm_fit.py runs both input dtypes).
    loop = torch.float32
    go, bp, rest, tr = global_orient[idx], body_pose[idx], rest_joints[idx], transl[idx]
    local = local_arm_rotmats(go, bp)
    glob, joints = forward_kinematics(local, rest[:, list(ARM_TREE_JOINTS)], ARM_TREE_PARENTS)
    spine3 = ARM_TREE_JOINTS.index(9)
    spine3_glob = glob[:, spine3, None].to(loop)                                         # (n, 1, 3, 3)
    collar_slots, shoulder_slots = list(ARM_SLOTS["collar"]), list(ARM_SLOTS["shoulder"])
    collar_pos = joints[:, collar_slots].to(loop)                                        # (n, 2, 3), fixed
    tree_rest = rest[:, list(ARM_TREE_JOINTS)]
    collar_bone = (tree_rest[:, shoulder_slots] - tree_rest[:, collar_slots]).to(loop)   # collar -> shoulder, rest
    bones = arm_rest_bones(rest)
    upper_arm, forearm = bones["upper_arm"].to(loop), bones["forearm"].to(loop)
    upper_axis = upper_arm / torch.linalg.vector_norm(upper_arm, dim=-1, keepdim=True)
    theta_c0, theta_s0, theta_e0 = (bp[:, list(rows)].to(loop)
                                    for rows in (COLLAR_BODY_ROWS, SHOULDER_BODY_ROWS, ELBOW_BODY_ROWS))
    log_s0 = torch.log(scale[idx].clamp_min(1e-6)).to(loop)
    grp = torch.from_numpy(groups)[idx]
    log_f0 = torch.log(torch.from_numpy(np.asarray(focal0, np.float64))).to(loop)
    log_f = log_f0.clone()                                   # each video starts at its prior focal length
    tr_xy0, centre = tr[:, :2].to(loop), principal[idx].to(loop)
    pose_uv_t, pose_wl = torch.from_numpy(pose_uv)[idx].to(loop), pose_w_t[idx].to(loop)
    hand_uv_t, hand_wl = torch.from_numpy(hand_uv)[idx].to(loop), hand_w_t[idx].to(loop)
    hand_off_t = torch.from_numpy(hand_off)[idx].to(loop)
    if camera != "perspective":
        hand_uv_t = hand_targets_at_scale(hand_uv_t, hand_off_t, torch.exp(log_s0))
    m = len(idx)
    shape_terms = None
    if fit_shape:
        shape_terms = _shape_terms(local, idx, glob.dtype, shape_dirs, hand_off_shape, betas0, betas_std, groups,
                                   num_groups, num_shape, loop)
    state = _ChainState(rotvec_to_rotmat(torch.cat((theta_c0, theta_s0, theta_e0), dim=1)).contiguous(),
                        torch.zeros(m, 2, dtype=loop), log_s0.clone(), log_f.clone(),
                        torch.zeros(num_groups, num_shape, dtype=loop), torch.zeros(num_groups, dtype=loop))
    problem = _ChainProblem(spine3_glob[:, 0], collar_pos, collar_bone, upper_arm, forearm, upper_axis, hand_off_t,
                            tr_xy0, centre, grp, camera, estimate_focal,
                            torch.cat((pose_uv_t.reshape(m, 3, 2, 2).transpose(1, 2), hand_uv_t), dim=2),
                            torch.cat((pose_wl.reshape(m, 3, 2).transpose(1, 2),
                                       weights.hand * hand_wl), dim=2),
                            torch.cat((theta_c0, theta_s0, theta_e0), dim=1), log_s0, log_f0, weights, shape_terms,
                            _depth_tensors(depth, idx.numpy(), loop) if camera == "perspective" else None)
    state = problem.solve(state, num_groups)
    if weights.depth_flips and problem.depth is not None and "c_std" in problem.depth and not fit_shape:
        state = problem.best_of_depth_flips(state, torch.isfinite(problem.depth["c_std"]))
    rotvecs = rotmat_to_rotvec(state.local)                                             # (m, 6, 3)
    theta_c, theta_s, theta_e = rotvecs[:, 0:2], rotvecs[:, 2:4], rotvecs[:, 4:6]
    log_s, shift, log_f = state.log_s, state.shift, state.log_f
    fitted = bp.clone()
    for slots, theta in ((COLLAR_BODY_ROWS, theta_c), (SHOULDER_BODY_ROWS, theta_s), (ELBOW_BODY_ROWS, theta_e)):
        fitted[:, list(slots)] = theta.to(fitted.dtype)
    body_out[idx] = fitted
    scale_out[idx] = torch.exp(log_s).to(scale_out.dtype)
    transl_out[idx, :2] = (tr_xy0 + shift).to(transl_out.dtype)
    if estimate_focal:
        focal_out = torch.exp(log_f).to(focal_out.dtype)[torch.from_numpy(groups)]
    transl_out[:, 2] = focal_out / scale_out
    if fit_shape:
        delta_out = state.shape.to(body_out.dtype)[torch.from_numpy(groups)].numpy()
    return {"body_pose": body_out.numpy(), "transl": transl_out.numpy(), "scale": scale_out.numpy(),
            "focal": focal_out.numpy(), "betas_delta": delta_out}



def _depth_tensors(depth: DepthTargets | None, rows: np.ndarray, dtype: torch.dtype) -> dict[str, torch.Tensor] | None:
    """The depth targets of the active frames `rows` as tensors of the fit's dtype, or None without targets."""
    if depth is None:
        return None
    d = depth.take(rows)
    t = lambda a: torch.from_numpy(np.asarray(a, np.float64)).to(dtype)                # noqa: E731
    out = {"hand": t(d.hand_position_m), "hand_std": t(d.hand_ray_std_m), "head": t(d.head_position_m),
           "head_std": t(d.head_ray_std_m), "head_off": t(d.head_offset_m), "focal0": t(d.focal_px),
           "weight": t(np.ones(len(rows)) if d.weight is None else d.weight), "size_std": d.size_std}
    c = d.contact
    if c is not None and np.isfinite(c.gap_std_m).any():
        out.update(c_hand=t(c.hand_points), c_surface=t(c.surface_points), c_radius=c.radius_m,
                   c_other=torch.from_numpy(c.anchor == ANCHOR_OTHER_WRIST), c_std=t(c.gap_std_m),
                   c_tol=t(c.tolerance_m if c.tolerance_m is not None else np.full(c.gap_std_m.shape, c.radius_m)))
    p = d.penetration
    if p is not None:
        out.update(p_hand=t(p.hand_points), p_surface=t(p.surface_points), p_normals=t(p.surface_normals),
                   p_other=torch.from_numpy(np.asarray(p.other, bool)), p_std=p.std_m)
    return out


def _shape_terms(local: torch.Tensor, idx: torch.Tensor, dtype: torch.dtype, shape_dirs: torch.Tensor,
                 hand_off_shape: np.ndarray, betas0: np.ndarray, betas_std: np.ndarray, groups: np.ndarray,
                 num_groups: int, num_shape: int, loop: torch.dtype) -> dict[str, torch.Tensor]:
    """How the fit's fixed skeleton moves with the shape step (d / d beta, K = num_shape betas), in `loop` dtype:
    the collars' posed positions (m, 2, 3, K), the collar bones, upper arms and forearms (2, 3, K), the hand offsets
    (m, 2, 16, 3, K), each group's mean betas "betas0" (G, K) and its prior's width "prior_std" (G,) (the median of
    betas_std (N,) over its frames). local: (m, 12, 3, 3) the active frames' arm-tree rotations; idx: (m,) their
    rows; dtype: the rest joints' dtype."""
    n = len(groups)
    collar_slots, shoulder_slots = list(ARM_SLOTS["collar"]), list(ARM_SLOTS["shoulder"])
    # The rest skeleton is linear in the betas and FK is linear in the rest skeleton at fixed rotations, so the
    # collars' posed positions (rotations above them are not fitted) move by forward_kinematics of the shape
    # directions, and each rest bone by the difference of its ends' directions: exact, not linearised.
    dirs = shape_dirs.to(dtype)[list(ARM_TREE_JOINTS)].permute(2, 0, 1)[:, None]  # (K, 1, T, 3)
    collar_dirs = forward_kinematics(local, dirs.expand(-1, len(idx), -1, -1), ARM_TREE_PARENTS)[1]
    bone_dirs = dirs[:, 0]                                                            # (K, T, 3)
    elbow_slots, wrist_slots = list(ARM_SLOTS["elbow"]), list(ARM_SLOTS["wrist"])
    terms = {
        "collar_pos": collar_dirs[:, :, collar_slots].permute(1, 2, 3, 0).to(loop),        # (m, 2, 3, K)
        "collar_bone": (bone_dirs[:, shoulder_slots] - bone_dirs[:, collar_slots]).permute(1, 2, 0).to(loop),
        "upper_arm": (bone_dirs[:, elbow_slots] - bone_dirs[:, shoulder_slots]).permute(1, 2, 0).to(loop),
        "forearm": (bone_dirs[:, wrist_slots] - bone_dirs[:, elbow_slots]).permute(1, 2, 0).to(loop),
        "hand_off": torch.from_numpy(hand_off_shape)[idx].to(loop),                         # (m, 2, 16, 3, K)
    }
    b0 = torch.from_numpy(np.asarray(betas0, np.float64)[:, :num_shape])
    counts = torch.zeros(num_groups, dtype=torch.float64).index_add_(0, torch.from_numpy(groups),
                                                                     torch.ones(n, dtype=torch.float64))
    terms["betas0"] = (torch.zeros(num_groups, num_shape, dtype=torch.float64).index_add_(
        0, torch.from_numpy(groups), b0) / counts.clamp_min(1)[:, None]).to(loop)         # (G, K) video means
    std = np.asarray(betas_std, np.float64)
    terms["prior_std"] = torch.tensor([np.median(std[groups == g]) if counts[g] else 1.0
                                       for g in range(num_groups)], dtype=loop)            # (G,)
    return terms


@dataclass(frozen=True)
class _ChainState:
    """The free variables: local rotations (m, 6, 3, 3) of (collar L, R, shoulder L, R, elbow L, R); the root's
    shift (m, 2) m, log s (m,) (perspective only); log f (G,) per video (perspective + estimate_focal only); the
    shape step (G, K) per video (estimate_shape only; K = 0 otherwise); the head's depth level (G,) per video,
    log(z_head / f) above where the fit starts (the head row's only; 0 without it)."""
    local: torch.Tensor
    shift: torch.Tensor
    log_s: torch.Tensor
    log_f: torch.Tensor
    shape: torch.Tensor
    head_level: torch.Tensor

    def take(self, rows: torch.Tensor) -> _ChainState:
        """The frames `rows` (index tensor); the per-video variables whole."""
        return _ChainState(self.local[rows], self.shift[rows], self.log_s[rows], self.log_f, self.shape,
                           self.head_level)

    def where(self, use: torch.Tensor, other: _ChainState) -> _ChainState:
        """Per frame (use (m,) bool) this state's frame variables, else other's; the per-video ones this state's."""
        return _ChainState(torch.where(use[:, None, None, None], self.local, other.local),
                           torch.where(use[:, None], self.shift, other.shift),
                           torch.where(use, self.log_s, other.log_s),
                           self.log_f, self.shape, self.head_level)


class _ChainProblem:
    """The arm-chain objective of `fit_arm_chains` and its batched Levenberg-Marquardt solver.

    Rotations are updated on the manifold: a step perturbs each joint's GLOBAL rotation by exp(delta) (world frame),
    which turns every point below it about the joint, d p = delta x (p - p_joint), so the Jacobians are closed-form
    cross products; the hand's points move with the wrist (their camera-frame offsets are fixed, the wrist's global
    rotation being kept by the forearm re-solve). The 2D data term is the Charbonnier sum of c / s sqrt(|e|^2 +
    eps^2) - eps, minimised by iteratively reweighted Gauss-Newton; priors are quadratic in the local rotation
    vectors (their Jacobian taken as the parent's rotation transposed, exact to first order at small steps); the
    focal length of each video is eliminated by the Schur complement of the per-frame blocks (bundle adjustment).
    A step is kept only where it lowers the objective: per frame, or per video when the focal length couples them.
    Points are side-major, (m, 2, 19, .): per side shoulder, elbow, wrist, then the 16 hand joints.
    """

    LEVEL = torch.tensor([0, 1, 2] + [2] * 16)   # 0: moved by the collar; 1: + the shoulder; 2: + the elbow
    GUARD = math.sqrt(200.0)                      # depth guard: 100 relu(d_min - z)^2 written as 0.5 r^2

    def __init__(self, spine3_glob, collar_pos, collar_bone, upper_arm, forearm, upper_axis, hand_off, root_xy,
                 centre, groups, camera, estimate_focal, targets, data_weights, theta0, log_s0, log_f0,
                 weights: ArmFitWeights, shape_terms: dict[str, torch.Tensor] | None = None,
                 depth: dict[str, torch.Tensor] | None = None):
        self.depth = depth
        self.root0 = torch.cat((root_xy, (torch.exp(log_f0)[groups] / torch.exp(log_s0))[:, None]), dim=-1)
        self.spine3, self.collar_pos, self.collar_bone = spine3_glob, collar_pos, collar_bone
        self.upper_arm, self.forearm, self.upper_axis, self.hand_off = upper_arm, forearm, upper_axis, hand_off
        self.root_xy, self.centre, self.groups = root_xy, centre, groups
        self.persp, self.estimate_focal = camera == "perspective", estimate_focal
        self.camera = camera
        self.targets, self.data_weights, self.theta0 = targets, data_weights, theta0.reshape(-1, 18)
        self.log_s0, self.log_f0, self.weights = log_s0, log_f0, weights
        self.num_free = 18 + (3 if self.persp else 0)
        self.shape_terms = shape_terms
        self.num_shape = int(shape_terms["collar_bone"].shape[-1]) if shape_terms is not None else 0
        self.level_masks = [(self.LEVEL >= j).to(theta0.dtype)[None, None, :, None, None] for j in range(3)]
        self.num_head_level = 0
        if depth is not None and weights.head_depth and self.persp:
            # The head's depth profile from the face (`depth_terms.head_depth_targets`), levelled per video where
            # the fit starts: log(z_head / f) with z_head = the starting root's depth + head_off_z.
            start = torch.log(((self.root0[:, 2] + depth["head_off"][:, 2]) / torch.exp(log_f0)[groups])
                              .clamp_min(1e-9))
            target, inv_std = head_depth_targets(depth["head"], depth["head_std"], depth["focal0"], start,
                                                 depth["weight"], groups)
            self.depth = {**depth, "h_target": target, "h_inv_std": inv_std}
            self.num_head_level = 1
        # Per-video variables (eliminated by their Schur complement): log f, the K shape coefficients, the head's
        # depth level.
        self.num_video = int(estimate_focal) + self.num_shape + self.num_head_level

    # ---- forward --------------------------------------------------------------------------------------------
    def skeleton(self, st: _ChainState) -> tuple[torch.Tensor, ...]:
        """(collar positions (m, 2, 3), collar bones, upper arms, forearms (m, 2, 3) rest, hand offsets
        (m, 2, 16, 3)) of the state's shape: linear in the shape step, exactly (the rest skeleton is linear in the
        betas, FK in the rest skeleton)."""
        parts = (self.collar_pos, self.collar_bone, self.upper_arm, self.forearm, self.hand_off)
        if not self.num_shape:
            return parts
        t, d = self.shape_terms, st.shape                                                  # d: (G, K)
        # Rest bones are the same for every frame of a video: one product per video, then gathered per frame.
        bones = [(t[name] @ d.T).permute(2, 0, 1)[self.groups] for name in ("collar_bone", "upper_arm", "forearm")]
        d = d[self.groups]                                                                 # (m, K)
        # Broadcast products, not matmul: batched 3 x K products are dominated by per-matrix overhead.
        collar_pos = self.collar_pos + (t["collar_pos"] * d[:, None, None, :]).sum(-1)
        hand_off = self.hand_off + (t["hand_off"] * d[:, None, None, None, :]).sum(-1)
        return (collar_pos, self.collar_bone + bones[0], self.upper_arm + bones[1], self.forearm + bones[2], hand_off)

    def forward(self, st: _ChainState) -> dict[str, torch.Tensor]:
        m = st.local.shape[0]
        collar_pos, collar_bone, upper_arm, forearm, hand_off = self.skeleton(st)
        collar_g = self.spine3[:, None] @ st.local[:, 0:2]
        shoulder_g = collar_g @ st.local[:, 2:4]
        elbow_g = shoulder_g @ st.local[:, 4:6]
        shoulder = collar_pos + (collar_g @ collar_bone[..., None])[..., 0]                    # (m, 2, 3)
        elbow = shoulder + (shoulder_g @ upper_arm[..., None])[..., 0]
        wrist = elbow + (elbow_g @ forearm[..., None])[..., 0]
        s, f = torch.exp(st.log_s), torch.exp(st.log_f)[self.groups]
        root = torch.cat((self.root_xy + st.shift, (f / s)[:, None]), dim=-1)
        arm = torch.stack((shoulder, elbow, wrist), dim=2)                                    # (m, 2, 3, 3)
        anchors = torch.cat((arm, wrist[:, :, None].expand(m, 2, 16, 3)), dim=2)             # (m, 2, 19, 3)
        points = torch.cat((arm, wrist[:, :, None] + hand_off), dim=2) + root[:, None, None]
        cam = torch.cat((s[:, None], self.centre), dim=-1)
        uv = project(points.reshape(m, 38, 3), cam, torch.stack((f, f), -1), self.centre,
                     self.camera).reshape(m, 2, 19, 2)
        pivots = torch.stack((collar_pos, shoulder, elbow), dim=1)                           # (m, 3, 2, 3)
        return {"collar_g": collar_g, "shoulder_g": shoulder_g, "elbow_g": elbow_g, "pivots": pivots,
                "anchors": anchors, "points": points, "uv": uv, "s": s, "f": f, "root": root,
                "head_level": st.head_level[self.groups]}

    def shape_jacobian(self, out: dict[str, torch.Tensor]) -> torch.Tensor:
        """(m, 2, 19, 3, K): d points / d shape step at the current rotations (module docstring's points)."""
        t = self.shape_terms
        turn = lambda rot, bone: (rot[..., None] * bone[:, None]).sum(-2)                 # (m, 2, 3, 3) x (2, 3, K)
        shoulder = t["collar_pos"] + turn(out["collar_g"], t["collar_bone"])                 # (m, 2, 3, K)
        elbow = shoulder + turn(out["shoulder_g"], t["upper_arm"])
        wrist = elbow + turn(out["elbow_g"], t["forearm"])
        return torch.cat((torch.stack((shoulder, elbow, wrist), dim=2), wrist[:, :, None] + t["hand_off"]), dim=2)

    def rotvecs(self, st: _ChainState) -> torch.Tensor:
        """(m, 18) the local rotation vectors, slot-major (collar L, R, shoulder L, R, elbow L, R)."""
        return rotmat_to_rotvec(st.local).reshape(-1, 18)

    def _limits(self, theta_s: torch.Tensor) -> torch.Tensor:
        w = self.weights
        swing, twist = shoulder_swing_twist_angles(theta_s.reshape(-1, 2, 3), self.upper_axis)
        return math.sqrt(2 * w.joint_limits) * torch.cat(
            (torch.relu(swing - math.radians(w.shoulder_swing_limit_deg)),
             torch.relu(twist.abs() - math.radians(w.shoulder_twist_limit_deg))), dim=1)

    def _prior_scales(self, dtype: torch.dtype) -> torch.Tensor:
        w = self.weights
        return torch.tensor([math.sqrt(2 * w.collar)] * 6 + [math.sqrt(2 * w.reg)] * 12, dtype=dtype)

    def frame_costs(self, st: _ChainState) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The objective of each frame (m,): robust 2D data + priors + the depth guard (not the per-video priors),
        and the forward pass it was computed from (with the local rotation vectors, "theta"), which the next
        linearisation at the same state re-uses."""
        out = self.forward(st)
        err = out["uv"] - self.targets
        w = self.data_weights / out["s"][:, None, None]
        cost = (w * (torch.sqrt((err * err).sum(-1) + ROBUST_EPS_PX ** 2) - ROBUST_EPS_PX)).sum((-1, -2))
        theta = out["theta"] = self.rotvecs(st)
        cost = cost + 0.5 * ((self._prior_scales(theta.dtype) * (theta - self.theta0)) ** 2).sum(-1)
        if self.persp:
            cost = cost + self.weights.scale * (st.log_s - self.log_s0) ** 2
            cost = cost + 0.5 * ((self.GUARD * torch.relu(MIN_FIT_DEPTH_M - out["points"][..., 2])) ** 2).sum((-1, -2))
        if self.weights.joint_limits > 0:
            cost = cost + 0.5 * (self._limits(theta[:, 6:12]) ** 2).sum(-1)
        if self.depth is not None:
            cost = cost + self.depth_rows(out)[2]
        return cost, out

    def _wrist_jacobians(self, out: dict[str, torch.Tensor]) -> torch.Tensor:
        """(m, 2, 3, P): the wrist joints' derivatives by all of a frame's parameters (side-major rotations, then
        the shared ones, `normal_equations`' order) at a fixed root: the rotations' and the shape step's only."""
        m, dtype = out["s"].shape[0], out["s"].dtype
        shape_at = 18 + (3 if self.persp else 0) + int(self.estimate_focal)
        wrist_j = torch.zeros(m, 2, 3, shape_at + self.num_shape + self.num_head_level, dtype=dtype)
        eye = torch.eye(3, dtype=dtype).expand(m, 2, 3, 3)
        for joint in range(3):
            lever = out["anchors"][:, :, 2] - out["pivots"][:, joint]                        # (m, 2, 3)
            block = cross_rows(lever, eye)                                                   # (m, 2, 3, 3)
            for side in range(2):
                wrist_j[:, side, :, 9 * side + 3 * joint:9 * side + 3 * joint + 3] = block[:, side]
        if self.num_shape:
            wrist_j[..., shape_at:shape_at + self.num_shape] = self.shape_jacobian(out)[:, :, 2]
        return wrist_j

    def depth_rows(self, out: dict[str, torch.Tensor], jacobian: bool = False
                   ) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor]:
        """The depth targets' whitened rows (depth_terms module docstring): (J (m, R, P) or None, r (m, R), cost
        (m,)): rows left and right wrist along their rays (`depth_terms.wrist_targets`), each side's contact
        (robust: J and r carry the square root of its reweighting, the cost its Charbonnier), then each side's
        penetration depths (`depth_terms.penetration_depths`), then the head's depth (`head_depth`); 0 where a
        term is absent.

        The hand rows place the arms, not the torso: they are taken with the root and the focal length where the
        fit started (the wrist as the arm chain puts it from the starting root), so the root's position, the
        camera's scale and the focal length stay the 2D torso's and hands' to decide, and the depth evidence, which
        says where a hand is relative to the head, moves the arms. The head row places the root in depth: log(z_head
        / f) = log(1 / s + head_off_z / f) against the face's profile (`depth_terms.head_depth_targets`), on the
        camera's scale s and the focal length f."""
        d, root0 = self.depth, self.root0
        wrist = out["points"][:, :, 2] - out["root"][:, None] + root0[:, None]               # (m, 2, 3)
        head_z = root0[:, 2] + d["head_off"][:, 2]
        f0 = torch.exp(self.log_f0)[self.groups]
        target, row = wrist_targets(d["hand"], d["hand_std"], d["head"][:, None], d["head_std"][:, None],
                                       head_z[:, None], d["focal0"][:, None], f0[:, None], d["size_std"])
        res = [((wrist - target) * row).sum(-1)]
        # In the fit's units: a 2D row costs c rho(e) / s, i.e. |e|^2 / (2 s) for e within the Charbonnier core of
        # ROBUST_EPS_PX = 1 px, so a residual whitened at one pixel enters over s; the whitened 3D rows do too (one
        # standard deviation costs what one pixel does), and a frame standing for several counts as many.
        w2 = d["weight"] / torch.exp(self.log_s0)
        cost = 0.5 * w2 * (res[0] ** 2).sum(-1)
        contact, penetration = "c_std" in d, "p_hand" in d
        if contact:
            anchor = torch.where(d["c_other"][..., None], wrist.flip(1), root0[:, None])     # (m, 2, 3)
            gap, direction = seen_over_gap(wrist[:, :, None] + d["c_hand"], anchor[:, :, None] + d["c_surface"],
                                           d["c_radius"])
            use = torch.isfinite(gap) & torch.isfinite(d["c_std"])
            inv = torch.where(use, torch.full((), 1.0 / d["c_radius"], dtype=gap.dtype),
                              torch.zeros((), dtype=gap.dtype))
            whitened = torch.nan_to_num(gap) * inv
            core = torch.where(use, (f0 / d["focal0"])[:, None] * torch.nan_to_num(d["c_tol"], 1.0) / d["c_radius"],
                               torch.ones((), dtype=gap.dtype))
            robust, irls = charbonnier(whitened, core)
            cost = cost + w2 * robust.sum(-1)
            inv = inv * torch.sqrt(irls)
            res.append(whitened * torch.sqrt(irls))
        if penetration:
            anchor = torch.where(d["p_other"][..., None], wrist.flip(1)[:, :, None], root0[:, None, None])
            depth, normal, near = penetration_depths(wrist[:, :, None] + d["p_hand"], anchor + d["p_surface"],
                                                     d["p_normals"])
            pen = depth / d["p_std"]                                                          # (m, 2, P)
            cost = cost + 0.5 * w2 * (pen ** 2).sum((-1, -2))
            res.append(pen.reshape(len(pen), -1))
        head = "h_target" in d
        if head:
            s, f = out["s"], out["f"]
            per_focal = (1.0 / s + d["head_off"][:, 2] / f).clamp_min(1e-9)                  # z_head / f
            r_head = (torch.log(per_focal) - d["h_target"] - out["head_level"]) * d["h_inv_std"]
            cost = cost + 0.5 * w2 * r_head ** 2
            res.append(r_head[:, None])
        w = torch.sqrt(w2)[:, None]
        r = torch.cat(res, dim=1) * w
        if not jacobian:
            return None, r, cost
        wrist_j = self._wrist_jacobians(out)                                                 # (m, 2, 3, P)
        rows = [(row[..., None] * wrist_j).sum(-2)]
        if contact:
            other = torch.where(d["c_other"][..., None, None], wrist_j.flip(1), torch.zeros((), dtype=r.dtype))
            rows.append((direction[..., None] * (wrist_j - other)).sum(-2) * inv[..., None])
        if penetration:
            # depth = -(h - v) . n inside: by the own wrist -n, by the other wrist +n where the sample rides on it.
            rides = torch.take_along_dim(d["p_other"], near, -1).to(r.dtype)                 # (m, 2, P)
            own = -(normal[..., None] * wrist_j[:, :, None]).sum(-2)                          # (m, 2, P, Q)
            oth = (normal[..., None] * wrist_j.flip(1)[:, :, None]).sum(-2) * rides[..., None]
            rows.append(((own + oth) / d["p_std"]).reshape(len(pen), -1, wrist_j.shape[-1]))
        if head:
            # d log(1 / s + o / f) / d log s = -(1 / s) / (z_head / f); by log f: -(o / f) / (z_head / f).
            jh = torch.zeros(len(r_head), 1, wrist_j.shape[-1], dtype=r.dtype)
            jh[:, 0, 20] = -(1.0 / s) / per_focal * d["h_inv_std"]
            if self.estimate_focal:
                jh[:, 0, 21] = -(d["head_off"][:, 2] / f) / per_focal * d["h_inv_std"]
            if self.num_head_level:
                jh[:, 0, -1] = -d["h_inv_std"]
            rows.append(jh)
        return torch.cat(rows, dim=1) * w[..., None], r, cost

    # ---- linearisation --------------------------------------------------------------------------------------
    def normal_equations(self, st: _ChainState, out: dict[str, torch.Tensor]
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None,
                                                         torch.Tensor | None, torch.Tensor | None]:
        """Gauss-Newton normal equations of the IRLS surrogate at st, assembled per side without a dense Jacobian:
        (H (m, P, P), g (m, P), H_xv (m, P, Q), H_vv (m, Q, Q), g_v (m, Q)); the last three only with per-video
        variables (Q of them: log f, then the shape step).

        Parameters, side-major: left collar, shoulder, elbow (world-frame rotation steps, 9), the same right (9),
        then under perspective the root's shift (2) and log s (1). Each 2D point contributes w J^T J with J its
        (2, 9 + c) Jacobian over its own side's rotations and the c shared parameters (shift, log s, log f, shape)."""
        m, dtype = st.local.shape[0], st.local.dtype
        pts, uv, s, f = out["points"], out["uv"], out["s"], out["f"]
        err = uv - self.targets                                                           # (m, 2, 19, 2)
        irls = (self.data_weights / s[:, None, None]) / torch.sqrt((err * err).sum(-1) + ROBUST_EPS_PX ** 2)
        # du/dp (m, 2, 19, 2, 3); the depth guard keeps the points in front, so no clamp is active at a solution.
        rows = pixel_jacobian(pts, s[:, None, None].expand(m, 2, 3), torch.stack((f, f), -1)[:, None].expand(m, 2, 2),
                              self.camera, min_depth=1e-6, zero_clamped=False)
        cols = []
        for joint in range(3):                       # collar, shoulder, elbow: the only loop, over the tree
            lever = out["anchors"] - out["pivots"][:, joint][:, :, None]                   # (m, 2, 19, 3)
            cols.append(cross_rows(lever, rows) * self.level_masks[joint])               # (m, 2, 19, 2, 3)
        if self.persp:
            cols += [rows[..., :2], (rows[..., 2] * (-(f / s))[:, None, None, None])[..., None]]
        if self.estimate_focal:
            cols.append(((uv - self.centre[:, None, None]) + rows[..., 2] * (f / s)[:, None, None, None])[..., None])
        shape_jac = self.shape_jacobian(out) if self.num_shape else None
        if shape_jac is not None:
            cols.append((rows[..., None] * shape_jac[..., None, :, :]).sum(-2))           # (m, 2, 19, 2, K)
        if self.num_head_level:
            cols.append(torch.zeros(m, 2, 19, 2, self.num_head_level, dtype=dtype))        # the head row's only
        jac = torch.cat(cols, dim=-1).reshape(m, 2, 38, -1)                              # (m, side, 2K, 9 + c)
        nc = jac.shape[-1] - 9
        jw = jac * irls.repeat_interleave(2, dim=2)[..., None]
        hs = jw.transpose(-1, -2) @ jac                                                   # (m, 2, 9 + c, 9 + c)
        gs = (jw.transpose(-1, -2) @ err.reshape(m, 2, 38, 1))[..., 0]                   # (m, 2, 9 + c)
        zero = torch.zeros(m, 9, 9, dtype=dtype)
        if nc:
            h = torch.cat((torch.cat((hs[:, 0, :9, :9], zero, hs[:, 0, :9, 9:]), dim=2),
                           torch.cat((zero, hs[:, 1, :9, :9], hs[:, 1, :9, 9:]), dim=2),
                           torch.cat((hs[:, 0, 9:, :9], hs[:, 1, 9:, :9], hs[:, 0, 9:, 9:] + hs[:, 1, 9:, 9:]), dim=2)),
                          dim=1)
            g = torch.cat((gs[:, 0, :9], gs[:, 1, :9], gs[:, 0, 9:] + gs[:, 1, 9:]), dim=1)
        else:
            h = torch.cat((torch.cat((hs[:, 0], zero), dim=2), torch.cat((zero, hs[:, 1]), dim=2)), dim=1)
            g = gs.reshape(m, 18)
        # Priors on the local rotation vectors: d theta / d delta = parent^T (first order), so J^T J = scale^2 I
        # and J^T r = scale parent r, per joint and side.
        w = self.weights
        theta = out["theta"]
        parents = torch.stack((self.spine3[:, None].expand(m, 2, 3, 3), out["collar_g"], out["shoulder_g"]),
                              dim=2)                                                      # (m, side, joint, 3, 3)
        scales = self._prior_scales(dtype).reshape(3, 2, 3).transpose(0, 1)              # (side, joint, 3)
        r_prior = (scales[None] * (theta - self.theta0).reshape(m, 3, 2, 3).transpose(1, 2))  # (m, 2, 3, 3)
        g_prior = (scales[None] * (parents @ r_prior[..., None])[..., 0]).reshape(m, 18)
        diag = torch.zeros(m, h.shape[1], dtype=dtype)
        diag[:, :18] = (scales ** 2).reshape(18)
        g = g.clone()
        g[:, :18] += g_prior
        if self.persp:
            diag[:, 20] += 2 * w.scale
            g[:, 20] += 2 * w.scale * (st.log_s - self.log_s0)
        h = h + torch.diag_embed(diag)
        if w.joint_limits > 0:
            theta_s = theta[:, 6:12].detach().requires_grad_(True)
            with torch.enable_grad():
                lim = self._limits(theta_s)                                               # (m, 4)
                if bool((lim > 0).any()):
                    jl = torch.stack([torch.autograd.grad(lim[:, row].sum(), theta_s, retain_graph=row < 3)[0]
                                      for row in range(4)], dim=1)                        # (m, 4, 6)
                    for side in range(2):
                        c0 = 9 * side + 3
                        j_side = jl[..., 3 * side:3 * side + 3] @ parents[:, side, 1].transpose(-1, -2)
                        h[:, c0:c0 + 3, c0:c0 + 3] += j_side.transpose(1, 2) @ j_side
                        g[:, c0:c0 + 3] += (j_side.transpose(1, 2) @ lim.detach()[..., None])[..., 0]
        if self.persp:
            depth = pts[..., 2]
            active = depth < MIN_FIT_DEPTH_M
            if bool(active.any()):
                ez = torch.zeros_like(rows[..., :1, :])
                ez[..., 0, 2] = 1.0
                jz = [(cross_rows(out["anchors"] - out["pivots"][:, j][:, :, None], ez)
                       * self.level_masks[j])[..., 0, :] for j in range(3)]
                jz += [torch.zeros(m, 2, 19, 2, dtype=dtype), (-(f / s))[:, None, None, None].expand(m, 2, 19, 1)]
                if self.estimate_focal:
                    jz.append((f / s)[:, None, None, None].expand(m, 2, 19, 1))
                if shape_jac is not None:
                    jz.append(shape_jac[..., 2, :])
                if self.num_head_level:
                    jz.append(torch.zeros(m, 2, 19, self.num_head_level, dtype=dtype))
                jz = torch.cat(jz, dim=-1) * (-self.GUARD * active.to(dtype))[..., None]   # (m, 2, 19, 9 + c)
                rz = self.GUARD * torch.relu(MIN_FIT_DEPTH_M - depth)
                hz = jz.transpose(-1, -2) @ jz                                            # (m, 2, 9 + c, 9 + c)
                gz = (jz.transpose(-1, -2) @ rz[..., None])[..., 0]
                for side in range(2):
                    ix = torch.tensor(list(range(9 * side, 9 * side + 9)) + list(range(18, 18 + nc)))
                    h[:, ix[:, None], ix[None, :]] += hz[:, side]
                    g[:, ix] += gz[:, side]
        if self.depth is not None:
            jd, rd, _ = self.depth_rows(out, jacobian=True)
            h = h + jd.transpose(-1, -2) @ jd
            g = g + (jd.transpose(-1, -2) @ rd[..., None])[..., 0]
        p = self.num_free                                   # the per-video variables follow, from index p
        if self.num_video:
            return h[:, :p, :p], g[:, :p], h[:, :p, p:], h[:, p:, p:], g[:, p:]
        return h, g, None, None, None

    def step(self, st: _ChainState, delta: torch.Tensor, delta_v: torch.Tensor) -> _ChainState:
        """Apply a step: per joint exp(delta) on the left of its global rotation (children keep their locals)."""
        m = st.local.shape[0]
        # delta is side-major (L collar, shoulder, elbow, R ...); the slots are joint-major (collar L, R, ...).
        turn = rotvec_to_rotmat(delta[:, :18].reshape(m, 2, 3, 3).transpose(1, 2).reshape(m, 6, 3))
        collar_g = self.spine3[:, None] @ st.local[:, 0:2]
        shoulder_g = collar_g @ st.local[:, 2:4]
        elbow_g = shoulder_g @ st.local[:, 4:6]
        tc, ts, te = turn[:, 0:2], turn[:, 2:4], turn[:, 4:6]
        collar_n = tc @ collar_g
        shoulder_n = ts @ tc @ shoulder_g
        elbow_n = te @ ts @ tc @ elbow_g
        local = torch.cat((self.spine3[:, None].transpose(-1, -2) @ collar_n,
                           collar_n.transpose(-1, -2) @ shoulder_n,
                           shoulder_n.transpose(-1, -2) @ elbow_n), dim=1)
        shift, log_s = st.shift, st.log_s
        if self.persp:
            shift, log_s = shift + delta[:, 18:20], log_s + delta[:, 20]
        log_f, shape, head_level = st.log_f, st.shape, st.head_level
        ef = int(self.estimate_focal)
        if self.estimate_focal:
            log_f = log_f + delta_v[:, 0]
        if self.num_shape:
            # Projected onto the betas' box: the video's betas (mean) + the step within +- shape_limit.
            b0, lim = self.shape_terms["betas0"], self.weights.shape_limit
            shape = torch.clamp(b0 + shape + delta_v[:, ef:ef + self.num_shape], -lim, lim) - b0
        if self.num_head_level:
            head_level = head_level + delta_v[:, ef + self.num_shape]
        return _ChainState(local, shift, log_s, log_f, shape, head_level)

    # ---- the depth flips ------------------------------------------------------------------------------------
    #: Per-frame attributes (first axis: the frames), indexed by `frames`.
    FRAME_FIELDS = ("spine3", "collar_pos", "collar_bone", "upper_arm", "forearm", "upper_axis", "hand_off", "root_xy",
                    "centre", "groups", "targets", "data_weights", "theta0", "log_s0", "root0")

    def frames(self, rows: torch.Tensor) -> _ChainProblem:
        """The same objective on the frames `rows` alone, with each video's focal length held where the state has
        it (no per-video variable: every frame is its own Levenberg-Marquardt problem)."""
        if self.num_shape:
            raise ValueError("the frames of a fit with a shape step share it; take frames of a fit without one")
        sub = copy.copy(self)
        m = self.targets.shape[0]
        for name in self.FRAME_FIELDS:
            setattr(sub, name, getattr(self, name)[rows])
        if self.depth is not None:
            sub.depth = {k: v[rows] if torch.is_tensor(v) and v.ndim and v.shape[0] == m else v
                         for k, v in self.depth.items()}
        sub.estimate_focal, sub.num_video, sub.num_head_level = False, 0, 0
        return sub

    def flipped(self, st: _ChainState, flip_upper: torch.Tensor, flip_forearm: torch.Tensor) -> _ChainState:
        """The state with each side's upper arm (flip_upper (m, 2) bool) and/or forearm (flip_forearm) turned to
        its other depth configuration (`arm_chain.depth_flipped_arm`: every joint keeps its pixel); the collars,
        the root and the camera as they are. Perspective camera (a weak camera's flip is a mirror in depth)."""
        out = self.forward(st)
        shoulder, elbow, wrist = (out["points"][:, :, j] for j in range(3))                 # (m, 2, 3) camera
        elbow_new, wrist_new = depth_flipped_arm(shoulder, elbow, wrist, flip_upper, flip_forearm)
        turn_upper = rotmat_between(elbow - shoulder, elbow_new - shoulder)                  # (m, 2, 3, 3)
        turn_forearm = rotmat_between((turn_upper @ (wrist - elbow)[..., None])[..., 0], wrist_new - elbow_new)
        shoulder_g = turn_upper @ out["shoulder_g"]
        elbow_g = turn_forearm @ turn_upper @ out["elbow_g"]
        local = torch.cat((st.local[:, 0:2], out["collar_g"].transpose(-1, -2) @ shoulder_g,
                           shoulder_g.transpose(-1, -2) @ elbow_g), dim=1)
        return _ChainState(local, st.shift, st.log_s, st.log_f, st.shape, st.head_level)

    def best_of_depth_flips(self, st: _ChainState, touching: torch.Tensor) -> _ChainState:
        """The fitted state `st`, where a touch episode (`depth_terms.touch_episodes` of touching (m, 2) bool)
        ends lower in one of the arm's other depth configurations: the forearm, the upper arm or both flipped
        (`flipped`) on the episode's touching sides, each fitted from there at the state's focal length.

        The image cannot tell these apart (each projects the same), and a local fit cannot cross from one to
        another (a bone passes through the image plane's parallel on the way, moving its far joint in the image),
        so an arm that the body estimator reached towards the camera stays there however much the contact row
        pulls. The body estimator's depth is least sure in exactly that direction, so each configuration is scored
        with its prior flipped the same way (the estimator's pose up to the flips, as a mixture of equal weights);
        the 2D rows, the joint limits and the depth, contact and non-penetration rows decide. One configuration per
        episode: a real arm changes configuration only by passing through the parallel, not between two frames of
        one touch. The episode's score is the sum of its frames' objectives plus the jumps its configuration makes
        against the frames just before and after it (elbows and wrists, metres, at the 2D rows' exchange: a metre
        costs what a metre of 2D residual at the signer does). Frames outside every episode keep the configuration
        they were fitted in: there the depth evidence (its standard deviation several centimetres) is too weak to
        choose between configurations 10-30 cm apart."""
        episode = touch_episodes(touching, self.groups)
        rows = torch.nonzero(episode >= 0)[:, 0]
        if not len(rows):
            return st
        ep = episode[rows]
        # The sides that flip: those touching on some frame of the episode, on all of its frames.
        decided = torch.zeros(int(ep.max()) + 1, 2, dtype=torch.bool).index_put_((ep,), touching[rows], accumulate=True)
        sub, mask = self.frames(rows), decided[ep]
        configs = [st.take(rows)]
        costs = [sub.frame_costs(configs[0])[0]]
        # The three other configurations fitted in one batch (their frames stacked), each from the fitted state
        # flipped and with its prior flipped the same way.
        r = len(rows)
        hyp = self.frames(rows.repeat(len(DEPTH_FLIPS)))
        flip_upper = torch.cat([mask & upper for upper, _ in DEPTH_FLIPS])
        flip_forearm = torch.cat([mask & forearm for _, forearm in DEPTH_FLIPS])
        prior_state = _ChainState(rotvec_to_rotmat(hyp.theta0.reshape(-1, 6, 3)), torch.zeros_like(hyp.root_xy),
                                  hyp.log_s0, st.log_f, st.shape, st.head_level)
        hyp.theta0 = hyp.rotvecs(hyp.flipped(prior_state, flip_upper, flip_forearm))
        start = st.take(rows.repeat(len(DEPTH_FLIPS)))
        fitted = hyp.solve(hyp.flipped(start, flip_upper, flip_forearm), len(rows) * len(DEPTH_FLIPS))
        fitted_costs = hyp.frame_costs(fitted)[0]
        for k in range(len(DEPTH_FLIPS)):
            configs.append(fitted.take(torch.arange(k * r, (k + 1) * r)))
            costs.append(fitted_costs[k * r:(k + 1) * r])
        score = torch.zeros(len(decided), len(configs), dtype=costs[0].dtype).index_add_(0, ep, torch.stack(costs, 1))
        # The jumps each configuration makes at its episode's ends against the frames just outside (same video).
        joints = self.forward(st)["points"][:, :, 1:3]                          # (m, 2, 2, 3) elbows, wrists
        ends = torch.stack([sub.forward(c)["points"][:, :, 1:3] for c in configs], 1)      # (R, K, 2, 2, 3)
        m = len(episode)
        for step in (-1, 1):
            neighbour = (rows + step).clamp(0, m - 1)
            edge = ((rows + step >= 0) & (rows + step < m) & (episode[neighbour] != ep)
                    & (self.groups[neighbour] == self.groups[rows]))
            jump = torch.linalg.vector_norm(ends - joints[neighbour][:, None], dim=-1).sum((-1, -2))   # (R, K)
            score.index_add_(0, ep[edge], jump[edge])
        choice = torch.argmin(score, dim=1)[ep]                                           # (R,)
        best = configs[0]
        for k in range(1, len(configs)):
            best = configs[k].where(choice == k, best)
        local, shift, log_s = st.local.clone(), st.shift.clone(), st.log_s.clone()
        local[rows], shift[rows], log_s[rows] = best.local, best.shift, best.log_s
        return _ChainState(local, shift, log_s, st.log_f, st.shape, st.head_level)

    def solve(self, st: _ChainState, num_groups: int) -> _ChainState:
        w = self.weights
        m = st.local.shape[0]
        per_video = self.num_video > 0
        lm_groups = self.groups if per_video else torch.arange(m)
        num_lm = num_groups if per_video else m
        dtype = st.local.dtype
        # Priors of the per-video variables, 0.5 prior (v - v0)^2: the focal length's (log f0, sigma_f), the shape
        # step's (0, the video's betas_std) and the head level's, as precisions (G, Q).
        num_videos = st.log_f.shape[0]
        prior = torch.tensor([2.0 * w.focal / FOCAL_LOG_SIGMA ** 2] * int(self.estimate_focal)
                             + [0.0] * self.num_shape + [HEAD_LEVEL_PRECISION] * self.num_head_level,
                             dtype=dtype).repeat(num_videos, 1)
        if self.num_shape:
            at = int(self.estimate_focal)
            prior[:, at:at + self.num_shape] = (2.0 * w.shape / self.shape_terms["prior_std"].to(dtype) ** 2)[:, None]

        def video_offset(state: _ChainState) -> torch.Tensor:
            parts = ([(state.log_f - self.log_f0)[:, None]] if self.estimate_focal else []) + [state.shape]
            parts += [state.head_level[:, None]] if self.num_head_level else []
            return torch.cat(parts, dim=1)                                                # (G, Q)

        def totals(state: _ChainState, costs: torch.Tensor) -> torch.Tensor:
            t = torch.zeros(num_lm, dtype=dtype).index_add_(0, lm_groups, costs)
            return t + 0.5 * (prior * video_offset(state) ** 2).sum(-1) if per_video else t

        costs, out = self.frame_costs(st)
        total = totals(st, costs)
        damping = torch.full((num_lm,), 1e-3, dtype=dtype)
        for _ in range(w.iterations):          # LM iterations, every frame and video in one batched step
            hxx, grad, hxv, hvv, gv = self.normal_equations(st, out)
            a = marquardt(hxx, damping[lm_groups], ridge=1e-9)
            if hxv is not None:
                # The per-frame blocks eliminated (Schur complement), one (Q, Q) system per video.
                delta, delta_v = solve_shared(a, grad, hxv, hvv, gv, self.groups, num_lm, prior, video_offset(st),
                                              damping)
            else:
                delta = -torch.linalg.solve(a, grad[..., None])[..., 0]
                delta_v = torch.zeros(st.log_f.shape[0], 0, dtype=dtype)
            cand = self.step(st, delta, delta_v)
            cand_costs, cand_out = self.frame_costs(cand)
            cand_total = totals(cand, cand_costs)
            better = cand_total < total
            keep = better[lm_groups]
            st = _ChainState(torch.where(keep[:, None, None, None], cand.local, st.local),
                             torch.where(keep[:, None], cand.shift, st.shift),
                             torch.where(keep, cand.log_s, st.log_s),
                             torch.where(better, cand.log_f, st.log_f) if self.estimate_focal else st.log_f,
                             torch.where(better[:, None], cand.shape, st.shape) if self.num_shape else st.shape,
                             torch.where(better, cand.head_level, st.head_level) if self.num_head_level
                             else st.head_level)
            costs = torch.where(keep, cand_costs, costs)
            out = {k: torch.where(keep.reshape((m,) + (1,) * (v.ndim - 1)), cand_out[k], v) for k, v in out.items()}
            total = torch.where(better, cand_total, total)
            damping = next_damping(damping, better, 1e-8, 1e8)
        return st
