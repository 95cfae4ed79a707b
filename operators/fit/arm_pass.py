"""The smoother's arm image pass: smoothing must not undo the image fit.

The Whittaker smoother (operators/smooth.py) smooths every rotation of the kinematic chain on its own; composed
down the arm, the smoothed shoulders, elbows and wrists drift off the image evidence the refinement had fitted.
This pass runs after it and
re-fits the arm chains of ALL frames of a shard at once, with the temporal penalty on what the image sees, the
joint POSITIONS, instead of on each rotation:

    min over theta_sh, theta_el (N, 2, 3)
        sum_t sum_j c_tj |pi(p_tj) - k_tj|^2 / s_t^2                          (2D data, metres at the signer)
      + l1 |D1 P|^2 + l2 |D2 P|^2 + l3 |D3 P|^2                                (P: elbows, wrists, knuckles, m)
      + w_reg |theta - theta_smoothed|^2

- data: the pose keypoints of shoulders, elbows, wrists (confidence >= refine.min_keypoint_confidence) and, with
  `refine.joints = "shoulders_elbows"`, the hand estimator's wrist and knuckles (times refine.weight_hand_2d),
  with `refine.joints = "arms"` its 16 hand landmarks (`evidence.hand_targets`) - the same targets and weights as
  the refinement (`refine.supervision`, `evidence.hand_supervision`);
- temporal: the smoother's own body weights (smooth.weight_velocity / acceleration / jerk) times
  `smooth.image_pass_temporal_scale` (default 0.03), at each video's frame rate as the smoother's
  (`temporal.difference_stencils`, the same in Hz at any rate); difference windows that cross a segment (cut or video
  boundary) are left out, as in the smoother. Against a data weight c ~ 1, l2 = 2 x 0.03 and l3 = 10 x 0.03
  weigh as much as the data where l2 x^2 + l3 x^3 = 1, x = (2 sin(w / 2))^2: w = 1.28 rad/frame, 6.1 Hz at 30 fps
  (the parameter smoother's body jerk term alone: 3.2 Hz);
- w_reg = IMAGE_PASS_REG = 1e-2 per rad^2 on the shoulder and elbow rotation vectors, from units: 0.1 rad costs as
  much as one keypoint 1 cm off (the data term is in squared metres at the signer), the statement refine's and
  arm_fit's priors make, and WRIST_TURN_REG's. It holds what the image pins least - the depth of an elbow or a hand
  (a monocular view sees it only through the hand's 2D size and the bone lengths), the elbow's twist (it moves no
  supervised point) and frames without 2D evidence - at the smoothed pose;
- depth (with the depth operator's table, perspective): each wrist's ray target, each touching hand's contact
  gap (robust, over the finger radius) and every sampled hand vertex's depth inside the head, torso or other hand,
  as the refinement takes them (`depth_rows`), whitened, then at one pixel's worth (over s, like the 2D rows):
  the refinement has placed the arms in depth, and this holds them there against the smoothing;
- the wrists' smoothed GLOBAL rotations are kept (the knuckles hang from them), and the forearms are re-solved for
  them afterwards (`align.realign_forearms`), so the hand orientation, the exact wrist alignment and the zero
  wrist twist of the smoother's output all hold after this pass too.
With `refine.joints = "arms"` the pass also turns each wrist's global rotation (fit_wrists): the hand estimator's
16 landmarks pin the hand's orientation down, and the smoothed orientation had moved off them. The forearms are
then re-solved for the turned wrists. Otherwise only the shoulders' and elbows' local rotations change; everything
else is the smoother's.

Solved by Levenberg-Marquardt over all frames at once (`solve_arm_pass`): additive steps on the rotation vectors
through SO(3)'s right Jacobian (`point_jacobians`, closed form), and the temporal terms are M^T (P x I) M with P the
smoother's own banded penalty (`temporal.penalty_bands`), so the Gauss-Newton normal equations of each arm are
block-banded (9 unknowns per frame, a frame coupled to the next three) and one `solveh_banded` call solves both
arms exactly per iteration (`solvers.banded_step`); a step is kept only where it lowers the objective
(`solvers.next_damping`). `image_pass_cost` evaluates the objective directly (the tests check the normal equations
against autograd of it). At most `smooth.image_pass_iterations` iterations; it stops early when a step gains less
than CONVERGED of the objective.

Levenberg-Marquardt rather than a first-order solver: stopped early, a first-order solver acts as an unstated prior
towards the smoothed pose; converged, the prior is the stated w_reg. The measurements that chose IMAGE_PASS_REG and
`smooth.image_pass_temporal_scale` are in docs/decisions.md (benchmarks/integration.py).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tamaththul3d.kinematics.fk import forward_kinematics
from tamaththul3d.kinematics.rotations import cross_rows, rotvec_to_rotmat, so3_right_jacobian

from .arm_chain import arm_rest_bones, knuckle_offsets, local_arm_rotmats
from .camera import CameraModel, pixel_jacobian, project
from .depth_terms import charbonnier, penetration_depths, seen_over_gap
from .evidence import hand_targets_at_scale, per_landmark
from .indices import ARM_SLOTS, ARM_TREE_JOINTS, ARM_TREE_PARENTS, ELBOW_BODY_ROWS, SHOULDER_BODY_ROWS
from .solvers import banded_step, next_damping
from .temporal import banded_matvec, penalty_bands, point_differences

#: Levenberg-Marquardt iterations at most (each solves all frames' normal equations exactly).
IMAGE_PASS_ITERATIONS = 5
#: The starting Levenberg-Marquardt damping, relative to the normal equations' diagonal.
LM_DAMPING = 1e-3
#: Stop when a kept step lowers the objective by less than this share of it.
CONVERGED = 1e-5
#: The prior on the shoulder and elbow rotation vectors, per rad^2 (module docstring: from units).
IMAGE_PASS_REG = 1e-2
#: fit_wrists: the prior on each wrist turn, per rad^2 (0.1 rad costs as much as one hand landmark 1 cm off, in the
#: pass's squared metres at the signer: loose, so the 16 landmarks decide and the temporal terms smooth).
WRIST_TURN_REG = 1e-2
#: With the 16 hand joints as targets (MANO order), the ones the temporal terms follow: wrist and 4 knuckles.
TEMPORAL_HAND = (0, 1, 4, 7, 10)


def image_consistency_pass(global_orient: torch.Tensor, body_pose: torch.Tensor, rest_joints: torch.Tensor,
                           transl: torch.Tensor, cam: torch.Tensor, keypoints_2d: np.ndarray, conf: np.ndarray,
                           hand_targets: np.ndarray, hand_weights: np.ndarray, wrist_glob: torch.Tensor,
                           segment: np.ndarray, lambdas: np.ndarray, weight_hand_2d: float,
                           iterations: int = IMAGE_PASS_ITERATIONS, temporal_scale: float = 1.0,
                           focal: torch.Tensor | None = None, principal: torch.Tensor | None = None,
                           camera: CameraModel = "weak_perspective",
                           hand_offsets: np.ndarray | None = None,
                           fit_wrists: bool = False,
                           stencils: dict[int, np.ndarray] | None = None,
                           depth_rays: tuple[torch.Tensor, torch.Tensor] | None = None,
                           contact: dict[str, torch.Tensor] | None = None,
                           penetration: dict[str, torch.Tensor] | None = None,
                           ) -> tuple[torch.Tensor, torch.Tensor]:
    """Re-fit the shoulders' and elbows' local rotations of all frames to the 2D evidence (module docstring).

    global_orient (N, 3), body_pose (N, 21, 3) radians (the smoother's output, float64); rest_joints (N, 55, 3) m;
    transl (N, 3) m; cam (N, 3) (s px/m, tx, ty); keypoints_2d (N, 6, 2) px and conf (N, 6) from
    `refine.supervision` (SUPERVISED order); hand_targets (N, 2, 5, 2) px and hand_weights (N, 2, 5) per
    landmark (or (N, 2) per side) from `evidence.hand_supervision`; wrist_glob (N, 2, 3, 3) the wrists' (smoothed) global rotations; segment (N,) int
    smoothing segments (one id per (video, segment) of the shard); lambdas (3,) velocity, acceleration, jerk.
    hand_offsets: (N, 2, K, 3) m, camera frame: the hand points' offsets from the wrist, when hand_targets are
    (N, 2, K, 2) other than the wrist and knuckles (`refine.joints = "arms"`: the 16 hand joints,
    `arm_chain.hand_offsets`); None: the wrist and knuckles from the rest pose and wrist_glob.
    fit_wrists: also turn each wrist's global rotation (a world-frame rotation per frame and side, the hand's
    points turning with it about the wrist) to the hand landmarks, with the same temporal terms: the smoother's
    wrist orientation, fitted to the image again (`refine.joints = "arms"`, whose targets pin the orientation down).
    stencils: optional {k: (N - k, k + 1)} difference coefficients at the frames' real times (the smoother's
    `difference_stencils`: the same temporal terms in Hz at every frame rate, and across dropped frames).
    depth_rays: optional (target, row) (N, 2, 3) of the wrists' depth targets (`depth_terms.ray_targets` at the
    run's focal length; row 0 where a frame has none): each adds its whitened ray residual to the objective;
    contact: the touching hands' samples (`ArmPassProblem.contact`), each touch a whitened gap residual;
    penetration: the non-penetration samples (`ArmPassProblem.penetration`).
    Returns (body_pose (N, 21, 3) float64 with new shoulder and elbow rotations, wrist_glob (N, 2, 3, 3) float64:
    the wrists' global rotations after the pass, = the input unless fit_wrists); the forearm re-solve for them is
    the caller's.
    """
    n = body_pose.shape[0]
    conf_t = torch.from_numpy(np.asarray(conf, np.float64))
    hand_w = torch.from_numpy(np.asarray(hand_weights, np.float64))
    if iterations == 0 or n == 0 or not bool((conf_t.sum() + hand_w.sum()) > 0):
        return body_pose.clone(), wrist_glob.clone()
    problem = arm_pass_problem(global_orient, body_pose, rest_joints, transl, cam, keypoints_2d, conf, hand_targets,
                               hand_weights, wrist_glob, segment, lambdas, weight_hand_2d, temporal_scale, focal,
                               principal, camera, hand_offsets, fit_wrists, stencils=stencils,
                               depth_rays=depth_rays, contact=contact, penetration=penetration)
    theta_sh, theta_el = problem.theta_sh0.clone(), problem.theta_el0.clone()
    turn = torch.zeros(n, 2, 3, dtype=torch.float64)
    theta_sh, theta_el, turn = solve_arm_pass(problem, theta_sh, theta_el, turn, iterations)
    out = body_pose.clone()
    out[:, list(SHOULDER_BODY_ROWS)] = theta_sh.to(out.dtype)
    out[:, list(ELBOW_BODY_ROWS)] = theta_el.to(out.dtype)
    wrists = wrist_glob.clone()
    if fit_wrists:
        wrists = rotvec_to_rotmat(turn.to(wrist_glob.dtype)) @ wrist_glob
    return out, wrists


def arm_pass_problem(global_orient: torch.Tensor, body_pose: torch.Tensor, rest_joints: torch.Tensor,
                     transl: torch.Tensor, cam: torch.Tensor, keypoints_2d: np.ndarray, conf: np.ndarray,
                     hand_targets: np.ndarray, hand_weights: np.ndarray, wrist_glob: torch.Tensor,
                     segment: np.ndarray, lambdas: np.ndarray, weight_hand_2d: float, temporal_scale: float = 1.0,
                     focal: torch.Tensor | None = None, principal: torch.Tensor | None = None,
                     camera: CameraModel = "weak_perspective", hand_offsets: np.ndarray | None = None,
                     fit_wrists: bool = False, stencils: dict[int, np.ndarray] | None = None,
                     depth_rays: tuple[torch.Tensor, torch.Tensor] | None = None,
                     contact: dict[str, torch.Tensor] | None = None,
                     penetration: dict[str, torch.Tensor] | None = None) -> ArmPassProblem:
    """The pass's fixed inputs (`ArmPassProblem`) from `image_consistency_pass`'s arguments, float64."""
    f64 = torch.float64
    n = body_pose.shape[0]
    go, bp, rest = global_orient.to(f64), body_pose.to(f64), rest_joints.to(f64)
    local = local_arm_rotmats(go, bp)
    glob, joints = forward_kinematics(local, rest[:, list(ARM_TREE_JOINTS)], ARM_TREE_PARENTS)
    bones = arm_rest_bones(rest)
    wg = wrist_glob.to(f64)
    if hand_offsets is None:
        hand_off = knuckle_offsets(rest, wg)                                        # (N, 2, 5, 3) camera, fixed
    else:
        hand_off = torch.from_numpy(np.asarray(hand_offsets, np.float64))          # (N, 2, K, 3) camera, fixed
    cam64 = cam.to(f64)
    hand_uv = torch.from_numpy(np.asarray(hand_targets, np.float64))
    if hand_offsets is not None and camera != "perspective":
        hand_uv = hand_targets_at_scale(hand_uv, hand_off, cam64[:, 0])
    inv_s2 = 1.0 / cam64[:, :1].clamp_min(1e-6) ** 2                                # metres at the signer
    kp = torch.from_numpy(np.asarray(keypoints_2d, np.float64)).reshape(n, 3, 2, 2)   # (joint, side) order
    pose_w = (torch.from_numpy(np.asarray(conf, np.float64)) * inv_s2).reshape(n, 3, 2).transpose(1, 2)
    k_hand = hand_off.shape[2]
    return ArmPassProblem(
        collar_glob=glob[:, list(ARM_SLOTS["collar"])],
        shoulder_pos=joints[:, list(ARM_SLOTS["shoulder"])] + transl.to(f64)[:, None],
        upper_arm=bones["upper_arm"].to(f64), forearm=bones["forearm"].to(f64), hand_off=hand_off,
        shoulder_uv=kp[:, 0], elbow_uv=kp[:, 1], wrist_uv=kp[:, 2], pose_w=pose_w, hand_uv=hand_uv,
        hand_w=weight_hand_2d * torch.from_numpy(per_landmark(np.asarray(hand_weights, np.float64),
                                                              hand_off.shape[2])) * inv_s2[..., None],
        cam=cam64, focal=(torch.ones(n, 2, dtype=f64) if focal is None else focal.to(f64)),
        principal=(cam64[:, 1:] if principal is None else principal.to(f64)), camera=camera,
        segment=np.asarray(segment), lambdas=tuple(float(v) * temporal_scale for v in lambdas),
        stencils=None if stencils is None else {k: np.asarray(v, np.float64) for k, v in stencils.items()},
        temporal_hand=tuple(range(k_hand)) if k_hand <= 5 else TEMPORAL_HAND,
        theta_sh0=bp[:, list(SHOULDER_BODY_ROWS)].clone(), theta_el0=bp[:, list(ELBOW_BODY_ROWS)].clone(),
        fit_wrists=fit_wrists, depth_target=None if depth_rays is None else depth_rays[0].to(f64),
        depth_row=None if depth_rays is None else depth_rays[1].to(f64),
        contact=None if contact is None else {k: v.to(f64) if v.is_floating_point() else v
                                              for k, v in contact.items()},
        penetration=None if penetration is None else {k: v.to(f64) if v.is_floating_point() else v
                                                      for k, v in penetration.items()})


def solve_arm_pass(problem: ArmPassProblem, theta_sh: torch.Tensor, theta_el: torch.Tensor, turn: torch.Tensor,
                   iterations: int = IMAGE_PASS_ITERATIONS) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Levenberg-Marquardt on the pass's objective from (theta_sh, theta_el, turn) (N, 2, 3): each step solves the
    block-banded normal equations of all frames exactly (one `solveh_banded` call, both sides), and is kept only
    where it lowers the objective (the damping then falls, else it grows and the step is retried)."""
    n, q = theta_sh.shape[0], problem.unknowns
    cost = image_pass_cost(problem, theta_sh, theta_el, turn)
    damping = LM_DAMPING
    banded = None
    for _ in range(iterations):
        if banded is None:                      # linearise where the state moved (a rejected step keeps it)
            blocks, g = normal_equations(problem, theta_sh, theta_el, turn)
            banded = _lower_band(blocks)
        lower = banded.copy()
        lower[0] += damping * lower[0] + 1e-12                                     # Marquardt, on the diagonal
        step = banded_step(lower, g.transpose(1, 0, 2).reshape(-1))
        step = torch.from_numpy(step.reshape(2, n, q).transpose(1, 0, 2))            # (N, 2, q)
        cand = (theta_sh + step[..., 0:3], theta_el + step[..., 3:6],
                turn + step[..., 6:9] if problem.fit_wrists else turn)
        cand_cost = image_pass_cost(problem, *cand)
        if cand_cost < cost:
            theta_sh, theta_el, turn = cand
            if cost - cand_cost <= CONVERGED * cost:
                break
            cost, damping, banded = cand_cost, next_damping(damping, True, 1e-9), None
        else:
            damping = next_damping(damping, False, 1e-9)
    return theta_sh, theta_el, turn


@dataclass(frozen=True)
class ArmPassProblem:
    """The pass's fixed inputs, float64, per frame and side (N frames, sides left / right; K hand points).

    collar_glob (N, 2, 3, 3) the collars' global rotations; shoulder_pos (N, 2, 3) m camera frame (transl
    included); upper_arm, forearm (N, 2, 3) m the rest bones in their parents' frames; hand_off (N, 2, K, 3) m
    camera frame, the hand points' offsets from the wrist (the wrist's own offset is 0 where it is a point);
    shoulder_uv, elbow_uv, wrist_uv (N, 2, 2) px the pose keypoints and pose_w (N, 2, 3) their weights (confidence /
    s^2: metres at the signer); hand_uv (N, 2, K, 2) px and hand_w (N, 2, K) (weight_hand_2d x score / s^2);
    cam (N, 3), focal (N, 2), principal (N, 2): the run's camera; segment (N,) int; lambdas (3,) the temporal
    weights (already x temporal_scale); temporal_hand: the hand points the temporal terms follow (with the elbow);
    theta_sh0, theta_el0 (N, 2, 3) the smoother's local rotation vectors; fit_wrists: the wrist turns are free;
    stencils: optional per-window difference coefficients (the smoother's `difference_stencils`); depth_target,
    depth_row (N, 2, 3): the wrists' ray targets (`depth_terms.ray_targets`: the whitened residual of a wrist w is
    (w - target) . row; row 0 where a frame has no estimate), or None; contact: the touching hands' samples
    (`depth_terms.ContactSurfaces` as tensors: "hand" (N, 2, P, 3) offsets from the wrist, "surface" (N, 2, S, 3)
    camera-frame points, or offsets from the other wrist where "other" (N, 2) is True, "inv_std" (N, 2) 1 / the
    touching surfaces' std (`[depth] finger_radius_m`), 0 where a hand touches nothing, "core" (N, 2) the robust
    core in those standard deviations (`depth_terms.charbonnier`), "radius" () the finger radius), or None;
    penetration: the non-penetration samples (`depth_terms.PenetrationSamples` as tensors: "hand" (N, 2, P, 3)
    offsets from the wrist, "surface" (N, 2, S, 3) camera-frame points, or offsets from the other wrist where
    "other" (N, 2, S) is True, "normals" (N, 2, S, 3), "std" () m), or None."""
    collar_glob: torch.Tensor
    shoulder_pos: torch.Tensor
    upper_arm: torch.Tensor
    forearm: torch.Tensor
    hand_off: torch.Tensor
    shoulder_uv: torch.Tensor
    elbow_uv: torch.Tensor
    wrist_uv: torch.Tensor
    pose_w: torch.Tensor
    hand_uv: torch.Tensor
    hand_w: torch.Tensor
    cam: torch.Tensor
    focal: torch.Tensor
    principal: torch.Tensor
    camera: CameraModel
    segment: np.ndarray
    lambdas: tuple[float, float, float]
    temporal_hand: tuple[int, ...]
    theta_sh0: torch.Tensor
    theta_el0: torch.Tensor
    fit_wrists: bool
    stencils: dict[int, np.ndarray] | None = None
    depth_target: torch.Tensor | None = None
    depth_row: torch.Tensor | None = None
    contact: dict[str, torch.Tensor] | None = None
    penetration: dict[str, torch.Tensor] | None = None

    @property
    def unknowns(self) -> int:
        """Per frame and side: shoulder, elbow (and the wrist turn) rotation vectors."""
        return 9 if self.fit_wrists else 6


def arm_chain(problem: ArmPassProblem, theta_sh: torch.Tensor, theta_el: torch.Tensor, turn: torch.Tensor,
              ) -> dict[str, torch.Tensor]:
    """FK of both arms at (theta_sh, theta_el, turn) (N, 2, 3) radians: the shoulders' and elbows' global rotations
    (N, 2, 3, 3), the elbow and wrist positions (N, 2, 3) m and the hand points (N, 2, K, 3) m (camera frame)."""
    shoulder_glob = problem.collar_glob @ rotvec_to_rotmat(theta_sh)
    elbow_glob = shoulder_glob @ rotvec_to_rotmat(theta_el)
    elbow = problem.shoulder_pos + (shoulder_glob @ problem.upper_arm[..., None])[..., 0]
    wrist = elbow + (elbow_glob @ problem.forearm[..., None])[..., 0]
    turn_r = rotvec_to_rotmat(turn)
    hand = wrist[:, :, None] + torch.einsum("nsij,nskj->nski", turn_r, problem.hand_off)
    return {"shoulder_glob": shoulder_glob, "elbow_glob": elbow_glob, "elbow": elbow, "wrist": wrist,
            "turn": turn_r, "hand": hand}


def _project(problem: ArmPassProblem, points: torch.Tensor) -> torch.Tensor:
    """(N, 2, P, 2) px of camera-frame points (N, 2, P, 3)."""
    return project(points, problem.cam[:, None], problem.focal[:, None], problem.principal[:, None],
                   problem.camera)


def image_pass_cost(problem: ArmPassProblem, theta_sh: torch.Tensor, theta_el: torch.Tensor, turn: torch.Tensor,
                    ) -> float:
    """The pass's objective (module docstring) at (theta_sh, theta_el, turn), evaluated directly: the slow,
    obvious twin of the Gauss-Newton solve's bookkeeping."""
    chain = arm_chain(problem, theta_sh, theta_el, turn)
    pose_pts = torch.stack((problem.shoulder_pos, chain["elbow"], chain["wrist"]), dim=2)      # (N, 2, 3, 3)
    pose_uv = torch.stack((problem.shoulder_uv, problem.elbow_uv, problem.wrist_uv), dim=2)
    data = (problem.pose_w * ((_project(problem, pose_pts) - pose_uv) ** 2).sum(-1)).sum()
    data = data + (problem.hand_w * ((_project(problem, chain["hand"]) - problem.hand_uv) ** 2).sum(-1)
                   ).sum()
    moving = torch.cat((chain["elbow"][:, :, None], chain["hand"][:, :, list(problem.temporal_hand)]), dim=2)
    seg = torch.from_numpy(np.asarray(problem.segment))
    n = moving.shape[0]
    st = problem.stencils or {}
    temporal = sum(lam * (point_differences(moving, seg, k + 1, st.get(k + 1)) ** 2).sum()
                   for k, lam in enumerate(problem.lambdas) if lam > 0 and n > k + 1)
    reg = IMAGE_PASS_REG * (((theta_sh - problem.theta_sh0) ** 2).sum() + ((theta_el - problem.theta_el0) ** 2).sum())
    if problem.fit_wrists:
        reg = reg + WRIST_TURN_REG * (turn ** 2).sum()
    for _, _, cost in depth_rows(problem, chain):
        data = data + cost
    return float(data + temporal + reg)


def depth_rows(problem: ArmPassProblem, chain: dict[str, torch.Tensor]
               ) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """The 3D rows on the wrists (depth_terms module docstring): per term (r (N, 2, R), v (N, 2, R, 3), cost ()),
    the Gauss-Newton residuals, their derivatives by the wrist's position and the term's cost: the wrists' ray
    targets (R = 1), the contact gaps (R = 1; robust: r and v carry the square root of the Charbonnier's
    reweighting, the cost is the Charbonnier itself) and the penetration depths of the non-penetration samples
    (R = P). The samples ride on the wrist: the wrist turn is left out of them, in the objective and its
    derivative alike; a sample on the other hand is held where that hand is in each linearisation (the sides'
    normal equations stay uncoupled), while the objective moves it with that hand.

    In the pass's own units: its 2D rows are squared pixels over s^2 (metres at the signer), i.e. residuals
    whitened at one pixel, so a whitened 3D residual enters over s as well (one standard deviation costs what one
    pixel does). The pass starts from the refinement's arms, which the depth evidence has already placed; here it
    holds them there against the smoothing, as the 2D rows hold the image."""
    out = []
    wrist = chain["wrist"]
    unit = 1.0 / problem.cam[:, :1].clamp_min(1e-6)                                       # (N, 1) m per px
    if problem.depth_row is not None:
        row = problem.depth_row * unit[..., None]
        r = ((wrist - problem.depth_target) * row).sum(-1)
        out.append((r[..., None], row[:, :, None], (r ** 2).sum()))
    c = problem.contact
    if c is not None:
        anchor = torch.where(c["other"][..., None], wrist.flip(1), torch.zeros((), dtype=wrist.dtype))
        gap, direction = seen_over_gap(wrist[:, :, None] + c["hand"], anchor[:, :, None] + c["surface"],
                                       float(c["radius"]))
        whitened = torch.nan_to_num(gap) * c["inv_std"]
        robust, irls = charbonnier(whitened, c["core"])
        scale = torch.sqrt(irls) * unit
        out.append(((whitened * scale)[..., None], (direction * (c["inv_std"] * scale)[..., None])[:, :, None],
                    2.0 * (robust * unit ** 2).sum()))
    p = problem.penetration
    if p is not None:
        anchor = torch.where(p["other"][..., None], wrist.flip(1)[:, :, None], torch.zeros((), dtype=wrist.dtype))
        depth, normal, _ = penetration_depths(wrist[:, :, None] + p["hand"], anchor + p["surface"], p["normals"])
        inv = unit[..., None] / p["std"]
        r = depth * inv
        out.append((r, -normal * inv[..., None], (r ** 2).sum()))
    return out


def point_jacobians(problem: ArmPassProblem, theta_sh: torch.Tensor, theta_el: torch.Tensor, turn: torch.Tensor,
                    chain: dict[str, torch.Tensor]) -> torch.Tensor:
    """d (elbow, wrist, hand points) / d (unknowns): (N, 2, 2 + K, 3, q), q = `problem.unknowns`.

    Additive steps on the rotation vectors: joint j's global rotation G_j exp(theta_j) turns by G_j J_r d in the
    camera frame, moving a point p below it by -[p - o_j]x G_j J_r d (o_j the joint's position); the hand points
    ride rigidly on the wrist position and turn about it with the wrist turn R(c): d (R(c) o) = -R(c) [o]x J_r d."""
    n = theta_sh.shape[0]
    k_hand = problem.hand_off.shape[2]
    q = problem.unknowns
    turn_sh = chain["shoulder_glob"] @ so3_right_jacobian(theta_sh)                 # (N, 2, 3, 3)
    turn_el = chain["elbow_glob"] @ so3_right_jacobian(theta_el)
    elbow, wrist = chain["elbow"], chain["wrist"]
    d_elbow_sh = _cross_columns(turn_sh, elbow - problem.shoulder_pos)             # -[p - o]x G J_r
    d_wrist_sh = _cross_columns(turn_sh, wrist - problem.shoulder_pos)
    d_wrist_el = _cross_columns(turn_el, wrist - elbow)
    jac = torch.zeros(n, 2, 2 + k_hand, 3, q, dtype=theta_sh.dtype)
    jac[:, :, 0, :, 0:3] = d_elbow_sh
    jac[:, :, 1:, :, 0:3] = d_wrist_sh[:, :, None]
    jac[:, :, 1:, :, 3:6] = d_wrist_el[:, :, None]
    if problem.fit_wrists:
        # -R [o]x J_r = -[R o]x (R J_r): column by column, (R J_r)_col x (R o).
        turned = chain["hand"] - wrist[:, :, None]                                  # R(c) o, (N, 2, K, 3)
        basis = (chain["turn"] @ so3_right_jacobian(turn))[:, :, None]              # (N, 2, 1, 3, 3)
        jac[:, :, 2:, :, 6:9] = _cross_columns(basis, turned)
    return jac


def _cross_columns(basis: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) whose column c is basis[..., :, c] x v, i.e. -[v]x basis: basis (..., 3, 3), v (..., 3). Through
    the component-wise cross product (`rotations.cross_rows`: v x each row), on the basis's columns as rows."""
    return -cross_rows(v, basis.transpose(-1, -2)).transpose(-1, -2)


def normal_equations(problem: ArmPassProblem, theta_sh: torch.Tensor, theta_el: torch.Tensor, turn: torch.Tensor,
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton normal equations of the pass at a state, halved (cost / 2): (blocks (4, N, 2, q, q), with
    blocks[d, t] = H[frame t + d, frame t] per side, and g (N, 2, q)). Each side's unknowns couple a frame to the
    next three only (the temporal windows), so H is block-banded."""
    n = theta_sh.shape[0]
    q = problem.unknowns
    chain = arm_chain(problem, theta_sh, theta_el, turn)
    jac = point_jacobians(problem, theta_sh, theta_el, turn, chain)                 # (N, 2, 2 + K, 3, q)
    points = torch.cat((chain["elbow"][:, :, None], chain["wrist"][:, :, None], chain["hand"]), dim=2)
    uv = _project(problem, points)                                                  # (N, 2, 2 + K, 2)
    target = torch.cat((problem.elbow_uv[:, :, None], problem.wrist_uv[:, :, None], problem.hand_uv), dim=2)
    w = torch.cat((problem.pose_w[..., 1:], problem.hand_w), dim=2)
    rows = (pixel_jacobian(points, problem.cam[:, None], problem.focal[:, None], problem.camera) @ jac
            ).reshape(n, 2, -1, q)                                                  # (N, 2, 2 (2 + K), q)
    rows_w = rows * w.repeat_interleave(2, dim=2)[..., None]
    blocks = np.zeros((4, n, 2, q, q))
    blocks[0] = (rows_w.transpose(-1, -2) @ rows).numpy()
    g = (rows_w.transpose(-1, -2) @ (uv - target).reshape(n, 2, -1, 1))[..., 0].numpy()   # (N, 2, q)
    for r, v, _ in depth_rows(problem, chain):    # the wrists' whitened 3D rows (depth_terms module docstring)
        row = (v[..., None] * jac[:, :, 1, None]).sum(-2)                              # (N, 2, R, q)
        blocks[0] += (row.transpose(-1, -2) @ row).numpy()
        g += (row * r[..., None]).sum(-2).numpy()
    # The temporal terms sum_k l_k |D_k M|^2 on the moving points M (the elbow and the followed hand points) are
    # M^T (P x I) M with P = sum_k l_k D_k^T D_k, the smoother's banded penalty (`temporal.penalty_bands`, windows
    # inside one segment): linearised, H[t + d, t] += P[t + d, t] A_{t+d}^T A_t with A_t = d M_t / d x_t, and
    # g += A^T (P M).
    follow = [0] + [2 + i for i in problem.temporal_hand]
    moving = points[:, :, follow].reshape(n, -1).numpy()                            # (N, 2 x 3M)
    a = jac[:, :, follow].reshape(n, 2, -1, q)                                      # (N, 2, 3M, q)
    a_t = a.transpose(-1, -2)
    penalty = penalty_bands(np.asarray(problem.segment), np.asarray(problem.lambdas, np.float64),
                            stencils=problem.stencils)                              # (4, N) upper
    if penalty.any():
        pm = torch.from_numpy(banded_matvec(penalty, moving)).reshape(n, 2, -1, 1)
        g += (a_t @ pm)[..., 0].numpy()
        for d in range(min(4, n)):
            coef = penalty[3 - d, d:]                                               # P[t, t + d], t < N - d
            blocks[d, :n - d] += coef[:, None, None, None] * (a_t[d:] @ a[:n - d]).numpy()
    # The priors (their Jacobians: the identity, in the additive rotation-vector steps).
    prior = [IMAGE_PASS_REG] * 6 + [WRIST_TURN_REG] * (3 if problem.fit_wrists else 0)
    blocks[0] += np.diag(prior)
    g[..., 0:3] += IMAGE_PASS_REG * (theta_sh - problem.theta_sh0).numpy()
    g[..., 3:6] += IMAGE_PASS_REG * (theta_el - problem.theta_el0).numpy()
    if problem.fit_wrists:
        g[..., 6:9] += WRIST_TURN_REG * turn.numpy()
    return blocks, g


def _lower_band(blocks: np.ndarray) -> np.ndarray:
    """LAPACK lower banded form (4q, 2 N q) of the block-banded H (`normal_equations`), unknowns side-major then
    frame-major: lower[e, col] = H[col + e, col]. The side blocks do not couple (their band entries stay 0)."""
    _, n, _, q, _ = blocks.shape
    lower = np.zeros((4 * q, 2, n, q))
    for d in range(4):
        if d >= n:
            break
        for alpha in range(q):
            for beta in range(q):
                e = d * q + beta - alpha
                if 0 <= e < 4 * q:
                    lower[e, :, :n - d, alpha] = blocks[d, :n - d, :, beta, alpha].T
    return lower.reshape(4 * q, 2 * n * q)
