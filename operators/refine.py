"""refine: 2D-supervised refinement (paper step 4), batched over every frame of a shard.

The paper's (`refine.joints = "shoulders"`): only the two shoulders' local rotations theta (N, 2, 3) are free;
everything else is fixed. Per frame

    L = w_reg |theta - theta_init|^2
      + w_2d sum_j c_j |pi(p_j) - k_j|_1 / s                     (j = shoulders, elbows, wrists)
      + w_lim (relu(swing - swing_max)^2 + relu(|twist| - twist_max)^2)   (per shoulder, radians)
      + w_pose |z|^2                                             (only with a VPoser checkpoint)

pi is the run's camera; k_j, c_j are the MediaPipe Pose keypoints and confidences (below
`refine.min_keypoint_confidence`, outside the frame, or without a pose, body or camera they count 0:
`fit.evidence.pose_targets`). Dividing by s puts the 2D term in metres at the signer, so the weights do not depend
on the image resolution or the signer's size in the frame. Swing and twist are the shoulder's local rotation split
about the rest-pose upper-arm axis.

The frames are independent, so the sum over all N frames is minimised by one Adam over (N, 2, 3) at once (Adam's
update is per element, so this equals N separate runs). Each step needs only the arm chain, and the shoulders'
positions and parents' rotations do not depend on theta: they are computed once, and a step costs two small matmuls
per arm.

Afterwards the forearm is re-solved in closed form (`operators.align.realign_forearms`, same method as `align`)
for the new shoulder, so that wherever the hand came from the hand estimator (or was interpolated between two of
its detections) the wrist's global rotation still equals the aligned one. Both forearm methods only turn the
forearm about its own axis, so the re-solve keeps the elbow and wrist positions the optimiser fitted.

`refine.joints`: `shoulders` is the paper's refinement above. `shoulders_elbows` frees the elbows too and adds the
hand estimator's 2D wrist and four knuckles as targets (both in operators/fit/shoulder_fit.py). `arms` (the default;
operators/fit/arm_fit.py) frees the collars too (the shoulder joints move), takes all 16 of the hand estimator's
hand landmarks as targets and, under the perspective camera, the root's position, the camera's scale and one focal
length per video, solved by batched Levenberg-Marquardt; with `refine.estimate_shape` also one shape step per video,
because no rotation makes a bone the length the image shows. The wrist's global rotation and the zero wrist twist are
kept exactly in all three (the forearm re-solve). With the depth operator's `hand_depth` table (an optional
input) and the perspective camera, `arms` also takes each wrist's depth along its viewing ray and each touching
hand's contact as whitened rows (operators/fit/depth_terms.py, docs/depth_and_contact.md). Where `arms` fits the
focal length, the head that align turned onto the face's viewing ray under the body table's focal length is turned
onto it under the fitted one (`face_align.head_onto_focal`; neck and head only, split by `[face] neck_share`). The
measurements that chose these defaults are in docs/decisions.md (benchmarks/integration.py,
benchmarks/realvideo.py).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import torch

from tamaththul3d import schemas
from tamaththul3d.kinematics.skeleton import HEAD
from tamaththul3d.settings import opt

from .align import (
    AlignConfig,
    ForearmMethod,
    finite_rows,
    read_params,
    realign_forearms,
    rest_joints_of,
)
from .base import GeometryOperator, OperatorContext
from .depth import DepthConfig, surface_samples
from .face import FaceConfig
from .face_align import head_onto_focal
from .fit.arm_chain import arm_points, arm_rest_bones, hand_offsets, hand_offsets_shape_jacobian, wrist_glob_rotmats
from .fit.arm_fit import ArmFitWeights, fit_arm_chains
from .fit.camera import DEFAULT_CAMERA, CameraModel, table_camera
from .fit.depth_terms import DepthTargets, read_depth_targets
from .fit.evidence import hand_supervision, hand_targets, pose_targets
from .fit.indices import SIDES, SUPERVISED_MEDIAPIPE
from .fit.shoulder_fit import PosePrior, refine_shoulders, refine_shoulders_elbows, reprojection_error_px
from .image_agreement import table_rotmats
from .keypoints import landmarks_in_image
from .tables import check_same_keys


#: The [refine] config section; owned here, composed into the run's Config by workflow/config.py.
@dataclass(frozen=True)
class RefineConfig:
    enabled: bool = opt(True, "run the 2D refinement")
    joints: Literal["shoulders", "shoulders_elbows", "arms"] = opt(
        "arms", "joints the 2D refinement optimises: `arms` (default: collars, shoulders and elbows, and under a "
                "perspective camera also the root's position and the camera's scale per frame and the focal length "
                "per video, with the hand estimator's 16 hand landmarks as targets too; operators/fit/arm_fit.py), "
                "`shoulders` (the paper's: shoulders only, pose keypoints of shoulders, elbows, wrists) or "
                "`shoulders_elbows` (shoulders and elbows, with the hand estimator's 2D wrist and knuckles as "
                "targets too; operators/refine.py)")
    arms_iterations: int = opt(5, "arms: Levenberg-Marquardt iterations (converged in 5 on the shared clips and the "
                                  "synthetic round trip; operators/fit/arm_fit.py)", min=0, max=1000)
    estimate_focal: bool = opt(True, "arms + body.camera = perspective: estimate one focal length per video (prior: "
                                     "the body table's, from body.fov_deg)")
    estimate_shape: bool = opt(True, "arms: fit one body shape per video (a step on its 10 betas, its prior as wide "
                                     "as the body estimator's own shape uncertainty, the body table's betas_std, "
                                     "around its betas, clamped to +-3) to the 2D "
                                     "evidence, so that the avatar's upper arms, forearms and hands have the lengths "
                                     "the image shows (operators/fit/arm_fit.py)")
    weight_shape: float = opt(1.0, "arms + estimate_shape: weight of the shape step's prior |d beta / betas_std|^2 "
                                   "(per video; betas_std the body estimator's shape uncertainty, schemas/body.py) "
                                   "against the 2D terms (metres at the signer, summed over the video's frames); "
                                   "lower lets the image move the shape further from the body estimator's. 1 takes "
                                   "the estimator at its word; the embedded backend's betas_std was chosen by "
                                   "benchmarks/shape_prior.py (docs/decisions.md)", min=0)
    depth_flips: bool = opt(True, "arms + perspective: on each run of frames where the depth operator finds a hand "
                                  "touching the face, the other hand or the body, also fit the arm from its other "
                                  "depth configurations (the forearm, the upper arm or both turned to the other point "
                                  "of their far joint's viewing ray: the same image), each with the body estimator's "
                                  "pose flipped the same way as its prior, and keep for the run the one with the "
                                  "lowest objective (operators/fit/arm_fit.py)")
    head_depth: bool = opt(True, "arms + perspective: the avatar's head follows, from frame to frame, the depth the "
                                 "face's 2D size gives it (the depth operator's head, at the face fit's own "
                                 "uncertainty), moving the camera's scale; each video's depth level stays the torso's "
                                 "(operators/fit/depth_terms.py `head_depth_targets`)")
    weight_hand_2d: float = opt(1.0, "shoulders_elbows and arms: weight of each hand-estimator target (wrist and 4 "
                                     "knuckles, or the 16 hand joints; times the hand score) relative to a pose "
                                     "keypoint", min=0)
    iterations: int = opt(50, "Adam iterations", min=0, max=10000)
    learning_rate: float = opt(1e-2, "Adam learning rate", min=0)
    weight_reg: float = opt(1.0, "regulariser towards the initial shoulder rotation", min=0)
    weight_2d: float = opt(1.0, "confidence-weighted L1 reprojection of shoulders, elbows, wrists (px divided by the "
                                "camera scale s px/m, i.e. metres at the signer)",
                           min=0)
    weight_pose_prior: float = opt(1e-3, "VPoser |z|^2 (only with vposer_checkpoint)", min=0)
    weight_joint_limits: float = opt(10.0, "penalty on shoulder swing/twist beyond anatomical limits", min=0)
    shoulder_swing_limit_deg: float = opt(150.0, "shoulder swing (from the T-pose) beyond this is penalised",
                                          min=0, max=180)
    shoulder_twist_limit_deg: float = opt(90.0, "shoulder twist about the upper arm beyond this is penalised",
                                          min=0, max=180)
    min_keypoint_confidence: float = opt(0.3, "keypoints below this confidence are ignored", min=0, max=1)
    off_image_keypoints: bool = opt(False, "also fit pose keypoints that lie outside the frame (MediaPipe's guesses "
                                           "for body parts the frame cuts off; operators/keypoints.py); default: "
                                           "they count 0, in refine and in the smoother's image pass")
    vposer_checkpoint: str | None = opt(None, "VPoser v2 checkpoint (.ckpt or .pt); unset: no learned prior")


RefineJoints = Literal["shoulders", "shoulders_elbows", "arms"]
REFINE_JOINTS: tuple[str, ...] = ("shoulders", "shoulders_elbows", "arms")


@dataclass(frozen=True)
class RefineSettings:
    """What the refinement reads, built from the run's sections (`from_config`) and nowhere else: its defaults are
    the sections' own, so a setting has one default."""
    iterations: int
    learning_rate: float
    weight_reg: float
    weight_2d: float
    weight_pose_prior: float
    weight_joint_limits: float
    min_keypoint_confidence: float
    off_image_keypoints: bool
    shoulder_swing_limit_deg: float
    shoulder_twist_limit_deg: float
    method: ForearmMethod
    forearm_twist_limit_deg: float
    joints: RefineJoints
    weight_hand_2d: float
    min_hand_score: float
    camera: CameraModel
    estimate_focal: bool
    estimate_shape: bool
    weight_shape: float
    depth_flips: bool
    head_depth: bool
    arms_iterations: int
    depth_size_std: float
    depth_finger_radius_m: float
    depth_contact_z_score: float
    face_neck_share: float

    @classmethod
    def from_config(cls, r: RefineConfig | None = None, align: AlignConfig | None = None,
                    camera: CameraModel | None = None, depth: DepthConfig | None = None,
                    face: FaceConfig | None = None) -> RefineSettings:
        """The [refine] section, plus align's forearm method, twist limit and hand score threshold (the re-solve
        and the hand targets use them), the run's camera model ([body] camera), the [depth] section's size
        std, finger radius and contact z-score (the depth, contact and non-penetration rows) and the [face]
        section's neck share (the head under the fitted focal length); each one's default when None."""
        r = r if r is not None else RefineConfig()
        align = align if align is not None else AlignConfig()
        camera = camera if camera is not None else DEFAULT_CAMERA
        depth = depth if depth is not None else DepthConfig()
        face = face if face is not None else FaceConfig()
        return cls(iterations=r.iterations, learning_rate=r.learning_rate, weight_reg=r.weight_reg,
                   weight_2d=r.weight_2d, weight_pose_prior=r.weight_pose_prior,
                   weight_joint_limits=r.weight_joint_limits, min_keypoint_confidence=r.min_keypoint_confidence,
                   off_image_keypoints=r.off_image_keypoints, shoulder_swing_limit_deg=r.shoulder_swing_limit_deg,
                   shoulder_twist_limit_deg=r.shoulder_twist_limit_deg, method=align.forearm,
                   forearm_twist_limit_deg=align.forearm_twist_limit_deg, joints=r.joints,
                   weight_hand_2d=r.weight_hand_2d, min_hand_score=align.min_hand_score, camera=camera,
                   estimate_focal=r.estimate_focal, estimate_shape=r.estimate_shape,
                   weight_shape=r.weight_shape, depth_flips=r.depth_flips, head_depth=r.head_depth,
                   arms_iterations=r.arms_iterations,
                   depth_size_std=depth.size_std, depth_finger_radius_m=depth.finger_radius_m,
                   depth_contact_z_score=depth.contact_z_score, face_neck_share=face.neck_share)


def supervision(keypoints: pa.Table, body_valid: np.ndarray, cam: np.ndarray, min_conf: float,
                off_image: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(keypoints_2d (N, 6, 2) px, conf (N, 6)) of the supervised joints; conf 0 where unusable: below min_conf,
    not finite, frames without a pose, a body or a camera, and (unless off_image) keypoints outside the frame.

    Why leave the off-frame ones out: MediaPipe still places a wrist the frame cuts off, from the visible body, and
    its visibility there can pass min_conf; fitted, such a guess pulls the arm with the weight of a seen joint
    (docs/decisions.md)."""
    kp = schemas.column_to_numpy(keypoints, "keypoints_2d", np.float64)[:, list(SUPERVISED_MEDIAPIPE)]
    conf = schemas.column_to_numpy(keypoints, "keypoints_conf", np.float64)[:, list(SUPERVISED_MEDIAPIPE)]
    detected = keypoints.column("pose_detected").to_numpy(zero_copy_only=False).astype(bool)
    seen = (np.ones(conf.shape, bool) if off_image
            else landmarks_in_image(kp, keypoints.column("image_width").to_numpy(),
                                    keypoints.column("image_height").to_numpy()))
    return pose_targets(kp, conf, detected, seen, body_valid, cam, min_conf)


def vposer_prior(vposer: Any) -> PosePrior | None:
    """The pose prior of a loaded VPoser (|z|^2 of its encoder mean per body pose), or None without one."""
    if vposer is None:
        return None
    from .vposer import prior_energy
    return functools.partial(prior_energy, vposer)


def refine_tables(aligned: pa.Table, keypoints: pa.Table, body_model: Any, settings: RefineSettings,
                  vposer: Any = None, hands: pa.Table | None = None,
                  hand_depth: pa.Table | None = None) -> dict[str, Any]:
    """The columns of the `refined` table (the operator's work, callable without an operator).

    hands: the hand table (its 2D landmarks are targets of `joints = "shoulders_elbows"`; unused by "shoulders").
    hand_depth: the depth operator's table (`joints = "arms"` under the perspective camera: the wrists' and the
    head's depths and the hands' contacts as targets; operators/fit/depth_terms.py).
    """
    if settings.joints not in REFINE_JOINTS:
        raise ValueError(f"unknown refine.joints {settings.joints!r}; choose one of {REFINE_JOINTS}")
    params = read_params(aligned)
    if not finite_rows(*params.values()).all():
        raise ValueError("the aligned table holds non-finite SMPL-X parameters; `align` never writes them, so the "
                         "table was produced or edited elsewhere; re-run align")
    body_valid = aligned.column("body_valid").to_numpy(zero_copy_only=False).astype(bool)
    cam, focal, principal = table_camera(aligned)
    kp, conf = supervision(keypoints, body_valid, cam, settings.min_keypoint_confidence,
                           settings.off_image_keypoints)
    focal_t, principal_t = (torch.from_numpy(a) for a in (focal, principal))
    rest = rest_joints_of(body_model, params["betas"])
    go = torch.from_numpy(params["global_orient"])
    rest_t, transl_t, cam_t = torch.from_numpy(rest), torch.from_numpy(params["transl"]), torch.from_numpy(cam)
    kp_t, conf_t = torch.from_numpy(kp), torch.from_numpy(conf)
    err_initial = reprojection_error_px(arm_points(go, torch.from_numpy(params["body_pose"]), rest_t, transl_t),
                                        cam_t, kp_t, conf_t, focal_t, principal_t, settings.camera)
    # The hand estimator's wrist rotations, which the re-solved forearm must keep.
    targets = wrist_glob_rotmats(go, torch.from_numpy(params["body_pose"]))
    if settings.joints == "shoulders":
        body_pose = refine_shoulders(params, rest, cam, kp, conf, settings, vposer_prior(vposer), focal, principal)
    elif settings.joints == "arms":
        focal_aligned = focal
        body_pose, cam, focal = _refine_arms(aligned, hands, params, rest, cam, focal, principal, kp, conf,
                                             body_model, settings, hand_depth)
        body_pose = _head_onto_fitted_focal(aligned, go, body_pose, focal_aligned, focal, principal, body_valid,
                                            settings)
        if settings.estimate_shape:                               # the video's fitted shape
            rest = rest_joints_of(body_model, params["betas"])
            rest_t = torch.from_numpy(rest)
        transl_t, cam_t = torch.from_numpy(params["transl"]), torch.from_numpy(cam)
        focal_t = torch.from_numpy(focal)
    else:
        hand_targets, hand_weights = hand_supervision(hands, aligned, cam, settings.min_hand_score)
        body_pose = refine_shoulders_elbows(params, rest, cam, kp, conf, hand_targets, hand_weights,
                                            targets.numpy(), settings, vposer_prior(vposer), focal, principal)
    # Hands the forearm must keep: the estimator's and the interpolated ones (align gave both the same treatment).
    use = torch.from_numpy(np.stack([np.isin(aligned.column(f"{s}_hand_source").to_numpy(zero_copy_only=False),
                                             ("hand_estimator", "interpolated")) for s in SIDES], axis=1))
    axes = arm_rest_bones(rest_t)["forearm_axes"]
    body_pose_t, twist = realign_forearms(go, torch.from_numpy(body_pose), targets, axes, use, settings.method,
                                          math.radians(settings.forearm_twist_limit_deg))
    err_final = reprojection_error_px(arm_points(go, body_pose_t, rest_t, transl_t), cam_t, kp_t, conf_t, focal_t,
                                      principal_t, settings.camera)
    out: dict[str, Any] = {name: aligned.column(name) for name in aligned.schema.names}
    out["body_pose"] = body_pose_t.numpy().astype(np.float32)
    if settings.joints == "arms":
        out["transl"] = params["transl"].astype(np.float32)
        out["betas"] = params["betas"].astype(np.float32)
        out["camera_weak_perspective"] = cam.astype(np.float32)
        if settings.camera == "perspective":
            out["camera_focal_px"] = focal.astype(np.float32)
    for k, side in enumerate(SIDES):
        out[f"{side}_wrist_twist_rad"] = twist[:, k].numpy().astype(np.float32)
    for name, err in (("reproj_error_initial_px", err_initial), ("reproj_error_px", err_final)):
        e = err.numpy()
        out[name] = pa.array(e.astype(np.float32), type=pa.float32(), mask=~np.isfinite(e))
    return out


def _head_onto_fitted_focal(aligned: pa.Table, global_orient: torch.Tensor, body_pose: np.ndarray,
                            focal_from: np.ndarray, focal_to: np.ndarray, principal: np.ndarray,
                            body_valid: np.ndarray, settings: RefineSettings) -> np.ndarray:
    """body_pose (N, 21, 3) rad with the head that align turned onto the face's viewing ray under the body table's
    focal length turned again for the fitted one (`face_align.head_onto_focal`), on the frames with a face fit;
    unchanged without a focal estimate or a face fit (the aligned table's face_fit_transl_px)."""
    if settings.camera != "perspective" or not settings.estimate_focal \
            or "face_fit_transl_px" not in aligned.column_names:
        return body_pose
    head_px = schemas.column_to_numpy(aligned, "face_fit_transl_px", np.float64)
    use = (aligned.column("face_valid").to_numpy(zero_copy_only=False).astype(bool) & body_valid
           & np.isfinite(head_px).all(-1))
    if not use.any():
        return body_pose
    out = head_onto_focal(global_orient, torch.from_numpy(np.asarray(body_pose, np.float64).reshape(-1, 21, 3)),
                          torch.from_numpy(np.where(use[:, None], head_px, 0.0)), torch.from_numpy(focal_from),
                          torch.from_numpy(focal_to), torch.from_numpy(principal), torch.from_numpy(use),
                          settings.face_neck_share)
    return out.numpy().reshape(np.shape(body_pose))


def arm_fit_weights(settings: RefineSettings) -> ArmFitWeights:
    """The `arms` fit's weights from the refinement's settings (the fit's own constants as they are)."""
    return ArmFitWeights(hand=settings.weight_hand_2d, reg=settings.weight_reg,
                         joint_limits=settings.weight_joint_limits,
                         shoulder_swing_limit_deg=settings.shoulder_swing_limit_deg,
                         shoulder_twist_limit_deg=settings.shoulder_twist_limit_deg,
                         iterations=settings.arms_iterations,
                         estimate_focal=settings.estimate_focal, estimate_shape=settings.estimate_shape,
                         shape=settings.weight_shape, depth_flips=settings.depth_flips,
                         head_depth=settings.head_depth)


def _refine_arms(aligned: pa.Table, hands: pa.Table | None, params: dict[str, np.ndarray], rest: np.ndarray,
                 cam: np.ndarray, focal: np.ndarray, principal: np.ndarray, kp: np.ndarray, conf: np.ndarray,
                 body_model: Any, settings: RefineSettings, hand_depth: pa.Table | None = None,
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`refine.joints = "arms"` (operators/fit/arm_fit.py). Updates params["transl"] and (estimate_shape)
    params["betas"] in place; returns (body_pose (N, 21, 3), cam (N, 3) with the fitted scale, focal (N, 2) px)."""
    hand_uv, hand_w = hand_targets(hands, aligned, settings.min_hand_score, cam)
    ok = finite_rows(cam) & (cam[:, 0] > 0)
    # The hands as aligned: their offsets from the wrist depend only on the wrist's global rotation, the finger pose
    # and the shape (rest joints taken with the expression, as smplx and image_agreement.table_joints do).
    rest_expr = body_model.rest_joints(torch.from_numpy(params["betas"]), torch.from_numpy(params["expression"]))
    glob, joints = body_model.joints_forward(table_rotmats(aligned, body_model), rest_expr)
    offsets = hand_offsets(joints.numpy())
    num_betas = params["betas"].shape[1]
    shape_dirs = offsets_shape = None
    if settings.estimate_shape:
        dirs = np.array(body_model.J_shapedirs[..., :num_betas], np.float64)              # (55, 3, K)
        shape_dirs, offsets_shape = torch.from_numpy(dirs), hand_offsets_shape_jacobian(glob, dirs)
    videos = aligned.column("video_id").to_numpy(zero_copy_only=False)
    _, groups = np.unique(videos, return_inverse=True)
    f = focal[:, 0]
    focal0 = np.array([np.median(f[groups == g]) for g in range(int(groups.max()) + 1)]) if len(f) else np.ones(0)
    weights = arm_fit_weights(settings)
    fit = fit_arm_chains(torch.from_numpy(params["global_orient"]), torch.from_numpy(params["body_pose"]),
                         torch.from_numpy(rest), torch.from_numpy(params["transl"]),
                         torch.from_numpy(np.where(ok, cam[:, 0], 1.0)),
                         torch.from_numpy(np.ascontiguousarray(principal if settings.camera == "perspective"
                                                               else cam[:, 1:])),
                         torch.from_numpy(f), settings.camera, kp, conf, hand_uv, hand_w, offsets, groups, focal0,
                         weights, shape_dirs, offsets_shape, params["betas"],
                         fit_depth_targets(hand_depth, params, joints.numpy(), body_model, focal, principal,
                                           settings) if settings.camera == "perspective" else None,
                         schemas.column_to_numpy(aligned, "betas_std", np.float64))
    params["transl"] = fit["transl"]
    if settings.estimate_shape:
        params["betas"] = params["betas"] + fit["betas_delta"]
    cam = cam.copy()
    cam[ok, 0] = fit["scale"][ok]
    return fit["body_pose"], cam, np.stack([fit["focal"], fit["focal"]], -1)


def fit_depth_targets(hand_depth: pa.Table | None, params: dict[str, np.ndarray], joints: np.ndarray,
                      body_model: Any, focal: np.ndarray, principal: np.ndarray, settings: RefineSettings,
                      ) -> DepthTargets | None:
    """The arm fit's depth targets (operators/fit/depth_terms.py) from the hand_depth table, or None without one.

    params: the table's SMPL-X parameters (N rows); joints (N, 55, 3) m: the avatar's posed joints without transl;
    focal, principal (N, 2) px."""
    if hand_depth is None:
        return None
    contact, penetration = surface_samples(body_model, params, joints + np.asarray(params["transl"])[:, None],
                                           hand_depth, focal, principal, settings.depth_finger_radius_m,
                                           settings.depth_contact_z_score)
    return read_depth_targets(hand_depth, joints[:, HEAD], settings.depth_size_std, contact, penetration)


class RefineOperator(GeometryOperator):
    """Aligned + keypoints -> refined (see the module docstring).

    `align`: the run's [align] section, whose forearm method, twist limit and hand score threshold the re-solve and
    the hand targets use (its defaults when None); the camera model is the context's ([body] camera)."""

    name = "refine"
    inputs = ("aligned", "keypoints")
    optional_inputs = ("hands", "hand_depth")
    output = "refined"
    config_section = "refine"

    def __init__(self, config: RefineConfig, context: OperatorContext | None = None, *,
                 align: AlignConfig | None = None, depth: DepthConfig | None = None, face: FaceConfig | None = None):
        super().__init__(config, context)
        self.settings = RefineSettings.from_config(config, align, self.context.camera, depth, face)
        self.enabled = bool(config.enabled)
        self.vposer_checkpoint = config.vposer_checkpoint

    @classmethod
    def from_run_config(cls, run_config: Any) -> RefineOperator:
        return cls(run_config.refine, OperatorContext.of(run_config), align=run_config.align,
                   depth=run_config.depth, face=run_config.face)

    def setup(self) -> None:
        super().setup()
        self._heavy_vposer = None
        if self.vposer_checkpoint:
            from .vposer import load_vposer
            self._heavy_vposer = load_vposer(self.vposer_checkpoint)

    def identity(self) -> dict[str, Any]:
        return {"operator": self.name, "enabled": self.enabled, "joints": self.settings.joints,
                "camera": self.settings.camera,
                "weight_hand_2d": self.settings.weight_hand_2d, "iterations": self.settings.iterations,
                "arms_iterations": self.settings.arms_iterations, "estimate_focal": self.settings.estimate_focal,
                "estimate_shape": self.settings.estimate_shape, "depth_flips": self.settings.depth_flips,
                "head_depth": self.settings.head_depth,
                "off_image_keypoints": self.settings.off_image_keypoints,
                "learning_rate": self.settings.learning_rate, "vposer": self.vposer_checkpoint or None,
                "depth_size_std": self.settings.depth_size_std,
                "depth_finger_radius_m": self.settings.depth_finger_radius_m,
                "depth_contact_z_score": self.settings.depth_contact_z_score,
                "face_neck_share": self.settings.face_neck_share}

    def compute(self, inputs: dict[str, pa.Table]) -> dict[str, Any]:
        settings = self.settings if self.enabled else RefineSettings(**{**self.settings.__dict__, "iterations": 0,
                                                                           "arms_iterations": 0})
        hands, hand_depth = inputs.get("hands"), inputs.get("hand_depth")
        for name, table in (("hands", hands), ("hand_depth", hand_depth)):
            if table is not None:
                check_same_keys(inputs["aligned"], table, "aligned", name)
        return refine_tables(inputs["aligned"], inputs["keypoints"], self._heavy_body_model, settings,
                             self._heavy_vposer, hands, hand_depth)
