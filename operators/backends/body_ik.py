"""The embedded body backend: SMPL-X global orientation and body pose from the MediaPipe Pose WORLD landmarks by
closed-form inverse kinematics on the body model's SMPL-X tree, and a weak-perspective camera from the 2D landmarks.

Axes. MediaPipe's pose world landmarks are metres with the origin between the hips and camera-aligned axes: x to the
image's right, y down, z away from the camera, i.e. the OpenCV camera frame's axes (docs/contracts.md), so their
directions are camera-frame directions as they are. `global_orient` maps the SMPL-X canonical frame (x to the
subject's left, y up, z forward out of the body) into the camera frame: a subject facing the camera upright has
global_orient = 180 degrees about x (x -> x, y -> -y, z -> -z).

Every rotation is solved from directions, never from bone lengths, so a body model whose proportions differ from the
signer's still gets the signer's directions. Vectorised over frames; the only loops are over the two arms / legs.
0. Image-plane consistency: MediaPipe's world landmarks and its 2D landmarks come from different heads of its
   network and disagree: even the world landmarks themselves, through the best weak-perspective camera of each
   frame, land 3.1-3.8 % of the signer box height from the 2D arm landmarks on the shared clips (perspective of
   an arm reaching towards the camera; the heads' own errors). The pipeline's camera is weak perspective and its
   final joints must land on the 2D keypoints, so each landmark's x, y first moves `body.image_plane_weight` (config) of the way
   to its 2D position back-projected through that camera (depth z stays the world landmarks'). Measured on the
   shared clips (asl_house / asl_wrong_what / selfie_signing; arm MPJPE vs the world landmarks, rigid; final
   smoothed arm reprojection, % of box height):
       weight 0:    13 / 16 / 16 mm,  3.1 / 2.9 / 3.7 %
       weight 0.5:  17 / 18 / 18 mm,  2.4 / 2.5 / 3.0 %
       weight 0.75: 20 / 20 / 21 mm,  2.3 / 2.4 / 2.8 %   (the default until the perspective default, below)
       weight 1:    24 / 22 / 24 mm,  2.2 / 2.4 / 2.8 %
   Under the perspective camera (the default since refine.joints = "arms"; back-projection along each landmark's
   ray through the nominal body.fov_deg focal) the same clips give 24.0 / 21.7 / 30.3 mm at 0.75 and
   22.7 / 20.8 / 28.5 mm at 0.7, the final image agreement unchanged within 0.6 px (benchmarks/realvideo.py), so
   the default is 0.7: within the 30 mm floor under both cameras. Chosen on the shared clips, as 0.75 was.
1. Pelvis (global_orient): the torso frame x = hip line (subject's left minus right; the shoulder line when the hips
   are unseen, as in most signing videos), y = hips midpoint -> shoulders midpoint, z = x cross y, mapped from the
   same frame built on the model's rest joints.
2. Spine (spine1-3): the rotation that takes the model's shoulder frame (after the pelvis) onto the observed
   shoulder frame (x = shoulder line, y = torso up), shared equally by the three spine joints (each gets the same
   local rotation, a third of the angle).
3. Neck and head: the head frame x = ear line, z = ears midpoint -> eyes midpoint (the Frankfurt plane is about
   horizontal in a level head, so this is forward), y = z cross x; the model's rest head frame is the canonical one.
   The rotation relative to spine3 is shared equally by neck and head. At rest where ears or eyes are unseen.
4. Collars: at rest (the pose landmarks carry no collar-bone information).
5. Shoulders: the swing taking the rest upper-arm direction (shoulder -> elbow) onto the observed one in the parent
   (collar) frame, then a twist about the upper arm that puts the model's elbow hinge axis (rest upper arm x forward,
   i.e. flexion carries the forearm forward from the T-pose, palms down) onto the normal of the observed arm plane
   (upper arm x forearm), so that the elbow bends like a hinge. The twist fades to 0 (minimal twist) as the elbow
   approaches its rest angle (within ~25 degrees the plane is ill-defined), so a rest pose maps to a rest pose.
6. Elbows: the swing taking the rest forearm direction (elbow -> wrist) onto the observed one in the upper-arm frame.
7. Wrists and forearm twist, where the pose hand points (wrist, index and pinky knuckles) are seen: the hand frame
   (x = wrist -> knuckles midpoint, y = pinky -> index knuckle, orthogonalised) gives the wrist's target GLOBAL
   rotation; as in the paper's forearm alignment, its twist about the forearm axis (swing-twist decomposition) goes to
   the elbow and the remainder to the wrist, so the forearm carries the twist and the wrist's global rotation is the
   target exactly. Unseen hands: minimal twist, wrist at rest.
8. Legs: hips by the swing of the thigh (hip -> knee), knees by the swing of the shin (knee -> ankle), each only
   where both its landmarks are seen; at rest otherwise (signing videos rarely show legs).
9. Shape (betas): MediaPipe's metric skeleton is the signer's (as MediaPipe sees it), not the model's mean shape
   (on the shared clips its upper arms are ~0.22-0.26 m against the stand-in's 0.28 m), and rotations alone cannot
   make the model's joints land on it. So the first NUM_SHAPE_BETAS betas are fitted to the observed lengths of
   the shoulder line, upper arms and forearms (`SHAPE_BONES`, landmarks seen in both ends only) by regularised
   least squares on the model's joint shape space (`J_shapedirs`; Gauss-Newton on the bone lengths, Gaussian
   prior of SHAPE_BETA_SIGMA per beta, clamped to +-SHAPE_BETA_LIMIT), as a body estimator estimates shape.
   One shape per video: the backend keeps the per-frame lengths of the video seen so far and fits the median
   length of each bone, so the estimate only firms up as frames stream in (and the smooth stage's betas cut,
   1.5 in L2, is not triggered by batch-to-batch noise). Every rotation is then solved on that shape's rest
   joints, and the camera is fitted on its posed joints. align then gives each signer segment one shape, the
   median of these (`[align] shape`).
Not estimated: hand poses (zeros = the model's MEAN hand in the stored mean-relative convention; the hand operator
supplies real ones), jaw, expression.

Camera. A weak-perspective camera (s, tx', ty') is fitted in closed form (weighted least squares) so that
u = s x + tx', v = s y + ty' maps the posed model's shoulders, elbows, wrists and hips (camera-frame orientation,
before translation) onto the 2D landmarks, weighted by their visibilities, seen landmarks only (all of them, by
visibility, where fewer than two are seen). The nominal perspective camera has focal
f = max(W, H) px and principal point (cx, cy) = the image centre; the translation consistent with both is
transl = ((tx' - cx) / s, (ty' - cy) / s, f / s), so the stored camera is (s, cx, cy): u = s (x + transl_x) + cx
(docs/contracts.md). Frames without a pose get the rest pose, transl (0, 0, NOMINAL_DEPTH_M) and s = f / that depth.

body_valid = pose_detected; body_score = mean visibility of the 17 upper-body landmarks (face, shoulders, arms,
hand points: 0..22).
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np
import torch

from tamaththul3d import schemas
from tamaththul3d.kinematics.rotations import (fractional_rotation, frame_from, frame_from_xz, rotmat_between,
                                               rotmat_to_rotvec, rotvec_to_rotmat, signed_angle,
                                               swing_twist)
from tamaththul3d.kinematics.skeleton import (HEAD, L_COLLAR, L_ELBOW, L_HIP, L_SHOULDER, L_WRIST, NECK, R_COLLAR, R_ELBOW, R_HIP,
                                 R_SHOULDER, R_WRIST, SMPLX_PARENTS, SPINE1, SPINE2, SPINE3)

from ..base import FrameBatch, ModelTimer, OperatorContext, OperatorStats
from ..body import EMBEDDED_BETAS_STD
from ..fit.camera import fit_translation, fit_weak_perspective, focal_from_fov
from ..keypoints import rows_for_frames
from .body_shape import NUM_SHAPE_BETAS, SHAPE_BONES, fit_betas_to_bone_lengths, observed_bone_lengths
from .pose_landmarks import MIN_VISIBILITY, MP

if TYPE_CHECKING:
    import pyarrow as pa

    from tamaththul3d.kinematics.body_model import BodyModel
    from ..body import BodyConfig

L_KNEE, R_KNEE, L_ANKLE, R_ANKLE = 4, 5, 7, 8
L_INDEX1, L_PINKY1, R_INDEX1, R_PINKY1 = 25, 31, 40, 46
NUM_IK_JOINTS = 22  # pelvis + the 21 body joints

#: Below this elbow flexion the arm plane is ill-defined and the upper-arm twist fades to 0.
HINGE_FULL_WEIGHT_RAD = math.radians(25.0)
#: Depth of the nominal camera for frames without a pose (metres).
NOMINAL_DEPTH_M = 2.5

#: (SMPL-X joint, MediaPipe landmark) pairs the weak-perspective camera is fitted on.
CAMERA_PAIRS = ((L_SHOULDER, MP["l_shoulder"]), (R_SHOULDER, MP["r_shoulder"]), (L_ELBOW, MP["l_elbow"]),
                (R_ELBOW, MP["r_elbow"]), (L_WRIST, MP["l_wrist"]), (R_WRIST, MP["r_wrist"]),
                (L_HIP, MP["l_hip"]), (R_HIP, MP["r_hip"]))
SCORE_LANDMARKS = tuple(range(23))

#: How far the landmarks' image-plane positions move from MediaPipe's world landmarks towards its 2D landmarks
#: before the IK (step 0; 0 = world landmarks only). See the module docstring for the measured trade-off.
IMAGE_PLANE_WEIGHT = 0.7

ARMS = {  # side: (collar, shoulder, elbow, wrist, index1, pinky1) SMPL-X; (shoulder, elbow, wrist, index, pinky) MP
    "left": ((L_COLLAR, L_SHOULDER, L_ELBOW, L_WRIST, L_INDEX1, L_PINKY1),
             (MP["l_shoulder"], MP["l_elbow"], MP["l_wrist"], MP["l_index"], MP["l_pinky"])),
    "right": ((R_COLLAR, R_SHOULDER, R_ELBOW, R_WRIST, R_INDEX1, R_PINKY1),
              (MP["r_shoulder"], MP["r_elbow"], MP["r_wrist"], MP["r_index"], MP["r_pinky"])),
}
LEGS = {"left": ((L_HIP, L_KNEE, L_ANKLE), (MP["l_hip"], MP["l_knee"], MP["l_ankle"])),
        "right": ((R_HIP, R_KNEE, R_ANKLE), (MP["r_hip"], MP["r_knee"], MP["r_ankle"]))}


# ---- small vector kernels (torch, any leading batch shape) ------------------------------------------------------

def _unit(v: torch.Tensor) -> torch.Tensor:
    """v / |v| along the last axis; zero vectors stay zero (masked out by the callers)."""
    return v / torch.linalg.vector_norm(v, dim=-1, keepdim=True).clamp_min(1e-12)


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(-1)


def _apply(rotmats: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """R v for rotmats (..., 3, 3) and vectors (..., 3)."""
    return (rotmats @ v[..., None])[..., 0]


def _apply_t(rotmats: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """R^T v: a world direction in the frame whose global rotation is R."""
    return (rotmats.transpose(-1, -2) @ v[..., None])[..., 0]


def _select(mask: torch.Tensor, rotmats: torch.Tensor, otherwise: torch.Tensor | None = None) -> torch.Tensor:
    """rotmats where mask (...,) else `otherwise` (identity by default)."""
    if otherwise is None:
        otherwise = torch.eye(3, dtype=rotmats.dtype, device=rotmats.device).expand_as(rotmats)
    return torch.where(mask[..., None, None], rotmats, otherwise)


# ---- the IK -------------------------------------------------------------------------------------------------------

def lift_world_landmarks(world: torch.Tensor, visibility: torch.Tensor, rest_joints: torch.Tensor,
                         min_visibility: float = MIN_VISIBILITY) -> dict[str, torch.Tensor]:
    """Closed-form IK of the SMPL-X body from MediaPipe Pose world landmarks (steps 1-8 of the module docstring).

    world: (T, 33, 3) float, metres, MediaPipe pose world frame (= camera axes); finite (fill undetected frames
        with anything finite and mask the result).
    visibility: (T, 33) float in [0, 1].
    rest_joints: (55, 3) float, metres, the model's rest joints (SMPL-X canonical frame).
    Returns dict with
        rel_rotmats (T, 22, 3, 3): local rotations of the pelvis (= global_orient, camera frame) and joints 1..21;
        glob_rotmats (T, 22, 3, 3): their global rotations (canonical -> camera);
        hand_seen (T, 2) bool: left/right hand frame used for the forearm twist and wrist.
    """
    dtype, device = world.dtype, world.device
    T = world.shape[0]
    rest = rest_joints.to(dtype)
    eye = torch.eye(3, dtype=dtype, device=device)
    rel = eye.expand(T, NUM_IK_JOINTS, 3, 3).clone()
    glob = eye.expand(T, NUM_IK_JOINTS, 3, 3).clone()
    seen = visibility >= min_visibility

    def p(name: str) -> torch.Tensor:
        return world[:, MP[name]]

    # 1. pelvis
    hips_seen = seen[:, MP["l_hip"]] & seen[:, MP["r_hip"]]
    shoulder_line = p("l_shoulder") - p("r_shoulder")
    lateral = torch.where(hips_seen[:, None], p("l_hip") - p("r_hip"), shoulder_line)
    torso_up = (p("l_shoulder") + p("r_shoulder")) / 2 - (p("l_hip") + p("r_hip")) / 2
    rest_shoulder_line = rest[L_SHOULDER] - rest[R_SHOULDER]
    rest_up = (rest[L_SHOULDER] + rest[R_SHOULDER]) / 2 - (rest[L_HIP] + rest[R_HIP]) / 2
    # The rest frame is built from the same landmarks as the observed one (hip line, or shoulder line).
    rest_lateral = torch.where(hips_seen[:, None], rest[L_HIP] - rest[R_HIP], rest_shoulder_line)
    pelvis = frame_from(lateral, torso_up) @ frame_from(rest_lateral, rest_up.expand_as(rest_lateral)).transpose(-1, -2)
    rel[:, 0] = glob[:, 0] = pelvis

    # 2. spine: residual rotation of the shoulder frame, a third at each spine joint.
    rest_shoulders = frame_from(rest_shoulder_line, rest_up)
    target = frame_from(shoulder_line, torso_up)
    residual_world = target @ (pelvis @ rest_shoulders).transpose(-1, -2)
    residual_local = pelvis.transpose(-1, -2) @ residual_world @ pelvis   # in the pelvis frame
    spine_step = fractional_rotation(residual_local, 1.0 / 3.0)
    parent = pelvis
    for j in (SPINE1, SPINE2, SPINE3):
        rel[:, j] = spine_step
        parent = glob[:, j] = parent @ spine_step
    spine3 = parent

    # 3. neck and head
    head_seen = seen[:, [MP["l_ear"], MP["r_ear"], MP["l_eye"], MP["r_eye"]]].all(dim=1)
    head_target = frame_from_xz(p("l_ear") - p("r_ear"), (p("l_eye") + p("r_eye")) / 2 - (p("l_ear") + p("r_ear")) / 2)
    head_rel = spine3.transpose(-1, -2) @ head_target
    neck_step = _select(head_seen, fractional_rotation(head_rel, 0.5))
    rel[:, NECK] = rel[:, HEAD] = neck_step
    glob[:, NECK] = spine3 @ neck_step
    glob[:, HEAD] = glob[:, NECK] @ neck_step

    # 4. collars at rest
    for j in (L_COLLAR, R_COLLAR):
        glob[:, j] = spine3

    hand_seen = torch.zeros(T, 2, dtype=torch.bool, device=device)
    for k, (joints, marks) in enumerate(ARMS.values()):
        hand_seen[:, k] = _lift_arm(world, seen, rest, rel, glob, joints, marks)

    # 8. legs: swings where seen, else rest.
    _lift_legs(world, seen, rest, rel, glob, pelvis)
    # The ankles' and feet's own rotations stay at rest; their globals follow their parents.
    for j in (L_ANKLE, R_ANKLE, 10, 11):
        glob[:, j] = glob[:, SMPLX_PARENTS[j]] @ rel[:, j]
    return {"rel_rotmats": rel, "glob_rotmats": glob, "hand_seen": hand_seen}


def _lift_arm(world: torch.Tensor, seen: torch.Tensor, rest: torch.Tensor, rel: torch.Tensor, glob: torch.Tensor,
              joints: tuple[int, ...], marks: tuple[int, ...]) -> torch.Tensor:
    """Steps 5-7 of `lift_world_landmarks` for one arm, written into rel and glob (T, 22, 3, 3) in place: the
    shoulder (swing, then the hinge twist), the elbow (swing of the forearm) and the wrist (the hand points' frame,
    its twist given to the elbow). joints: SMPL-X (collar, shoulder, elbow, wrist, index1, pinky1); marks: MediaPipe
    (shoulder, elbow, wrist, index, pinky). Returns (T,) bool: the hand points were seen (the wrist was fitted)."""
    T, dtype, device = world.shape[0], world.dtype, world.device
    forward = torch.tensor([0.0, 0.0, 1.0], dtype=dtype, device=device)
    collar, shoulder, elbow, wrist, index1, pinky1 = joints
    m_sh, m_el, m_wr, m_ix, m_pk = marks
    parent = glob[:, collar]
    upper_rest = _unit(rest[elbow] - rest[shoulder])
    fore_rest = _unit(rest[wrist] - rest[elbow])
    upper_obs = _apply_t(parent, world[:, m_el] - world[:, m_sh])   # parent frame
    fore_obs = _apply_t(parent, world[:, m_wr] - world[:, m_el])
    # 5. shoulder: swing, then the hinge twist about the observed upper arm.
    swing = rotmat_between(upper_rest.expand_as(upper_obs), upper_obs)
    hinge_rest = _unit(torch.linalg.cross(upper_rest, _unit(forward - _dot(forward, upper_rest) * upper_rest)))
    upper_dir = _unit(upper_obs)
    plane_normal = torch.linalg.cross(upper_dir, _unit(fore_obs))
    hinge_now = _apply(swing, hinge_rest.expand_as(upper_obs))
    twist = signed_angle(hinge_now, _unit(plane_normal), upper_dir)
    # Weight by how far the elbow must bend from its REST angle (not the absolute bend), so that a rest pose
    # observed is a fixed point: sin of the angle between the swung rest forearm and the observed one.
    fore_swung = _apply(swing, fore_rest.expand_as(fore_obs))
    bend = torch.linalg.vector_norm(torch.linalg.cross(fore_swung, _unit(fore_obs)), dim=-1)
    weight = (bend / math.sin(HINGE_FULL_WEIGHT_RAD)).clamp(0.0, 1.0)
    weight = torch.where(_dot(fore_swung, _unit(fore_obs)) < 0, torch.ones_like(weight), weight)  # > 90 deg
    shoulder_rot = rotvec_to_rotmat(upper_dir * (weight * twist)[:, None]) @ swing
    rel[:, shoulder] = shoulder_rot
    glob[:, shoulder] = parent @ shoulder_rot
    # 6. elbow: swing of the forearm in the upper-arm frame.
    fore_in_upper = _apply_t(glob[:, shoulder], world[:, m_wr] - world[:, m_el])
    elbow_swing = rotmat_between(fore_rest.expand_as(fore_in_upper), fore_in_upper)
    # 7. wrist target from the hand points; twist to the elbow, remainder to the wrist.
    seen_hand = seen[:, [m_wr, m_ix, m_pk]].all(dim=1)
    knuckles = (world[:, m_ix] + world[:, m_pk]) / 2
    hand_obs = frame_from(knuckles - world[:, m_wr], world[:, m_ix] - world[:, m_pk])
    hand_rest = frame_from((rest[index1] + rest[pinky1]) / 2 - rest[wrist], rest[index1] - rest[pinky1])
    wrist_target = hand_obs @ hand_rest.T
    relative = (glob[:, shoulder] @ elbow_swing).transpose(-1, -2) @ wrist_target
    _, forearm_twist = swing_twist(relative, fore_rest.expand(T, 3))
    elbow_rot = _select(seen_hand, elbow_swing @ forearm_twist, elbow_swing)
    wrist_rot = _select(seen_hand, forearm_twist.transpose(-1, -2) @ relative)
    rel[:, elbow], rel[:, wrist] = elbow_rot, wrist_rot
    glob[:, elbow] = glob[:, shoulder] @ elbow_rot
    glob[:, wrist] = glob[:, elbow] @ wrist_rot
    return seen_hand


def _lift_legs(world: torch.Tensor, seen: torch.Tensor, rest: torch.Tensor, rel: torch.Tensor, glob: torch.Tensor,
               pelvis: torch.Tensor) -> None:
    """Step 8 of `lift_world_landmarks`, written into rel and glob in place: each hip and knee swung onto its
    observed bone where both ends are seen, else at rest; pelvis (T, 3, 3) its global rotation."""
    for side, (joints, marks) in LEGS.items():
        hip, knee, ankle = joints
        m_hip, m_knee, m_ankle = marks
        thigh_seen = seen[:, m_hip] & seen[:, m_knee]
        shin_seen = thigh_seen & seen[:, m_ankle]
        thigh_obs = _apply_t(pelvis, world[:, m_knee] - world[:, m_hip])
        hip_rot = _select(thigh_seen, rotmat_between(_unit(rest[knee] - rest[hip]).expand_as(thigh_obs), thigh_obs))
        rel[:, hip] = hip_rot
        glob[:, hip] = pelvis @ hip_rot
        shin_obs = _apply_t(glob[:, hip], world[:, m_ankle] - world[:, m_knee])
        knee_rot = _select(shin_seen, rotmat_between(_unit(rest[ankle] - rest[knee]).expand_as(shin_obs), shin_obs))
        rel[:, knee] = knee_rot
        glob[:, knee] = glob[:, hip] @ knee_rot


class MediapipeBodyBackend:
    name = "mediapipe"
    #: The body table's betas_std for this backend's shape (operators/body.py).
    betas_std = EMBEDDED_BETAS_STD

    def __init__(self, config: "BodyConfig", context: OperatorContext):
        self.config = config
        self.context = context
        self._heavy_model: "BodyModel | None" = None
        self._heavy_rest: torch.Tensor | None = None
        self._heavy_shape: dict[str, Any] = {}
        self._heavy_shape_space: tuple[torch.Tensor, torch.Tensor] | None = None

    def __getstate__(self) -> dict[str, Any]:
        state = {k: v for k, v in self.__dict__.items() if not k.startswith("_heavy")}
        state.update(_heavy_model=None, _heavy_rest=None, _heavy_shape={}, _heavy_shape_space=None)
        return state

    def setup(self) -> None:
        # The IK runs small tensor ops per batch; with torch's default (a thread per core) they are slower, and
        # torch's idle worker threads compete with MediaPipe's for the cores (measured: 4.3 s vs 5.3 s for the whole
        # pipeline on asl_house, 2 cores). A worker runs one video at a time per core: one thread is right.
        torch.set_num_threads(1)
        self._heavy_model = self.context.body_model_instance()
        self._heavy_rest = self._heavy_model.rest_joints(torch.zeros(NUM_SHAPE_BETAS, dtype=torch.float64))
        self._heavy_shape = {}
        # The joint shape space, copied once (the model's arrays are read-only): (55, 3) and (55, 3, B) metres.
        self._heavy_shape_space = (torch.tensor(self._heavy_model.J_template, dtype=torch.float64),
                                   torch.tensor(self._heavy_model.J_shapedirs[..., :NUM_SHAPE_BETAS],
                                                dtype=torch.float64))

    def identity(self) -> dict[str, Any]:
        model = self._heavy_model
        return {"model": "closed-form IK from MediaPipe Pose world landmarks (embedded)",
                "shape": f"{NUM_SHAPE_BETAS} betas from the median arm and shoulder lengths of the video so far",
                "body_model": model.identity if model is not None else None}

    def predict(self, frames: FrameBatch, inputs: Mapping[str, "pa.Table"], stats: OperatorStats) -> dict[str, Any]:
        if self._heavy_model is None:
            self.setup()
        assert self._heavy_model is not None
        rows = rows_for_frames(inputs["keypoints"], frames, "keypoints")
        with ModelTimer(stats):
            betas = self._video_betas(frames, rows)
            return body_from_keypoints(rows, self._heavy_model, betas, frames.original_width,
                                       frames.original_height, self.config.image_plane_weight,
                                       camera=self.config.camera, fov_deg=self.config.fov_deg)

    def _video_betas(self, frames: FrameBatch, keypoints: "pa.Table") -> torch.Tensor:
        """(NUM_SHAPE_BETAS,) float64: the shape fitted to the median bone lengths of this video's frames so far
        (this batch included). A new video, or frames that do not follow the last ones, start afresh."""
        assert self._heavy_model is not None
        state = self._heavy_shape
        first = int(frames.frame_indices[0]) if len(frames) else 0
        if state.get("video") != frames.video_id or first <= state.get("last_index", -1):
            state = self._heavy_shape = {"video": frames.video_id, "last_index": -1, "lengths": []}
        detected = keypoints.column("pose_detected").to_numpy(zero_copy_only=False).astype(bool)
        world = torch.from_numpy(schemas.column_to_numpy(keypoints, "world_landmarks", np.float64))
        vis = torch.from_numpy(np.where(detected[:, None],
                                        schemas.column_to_numpy(keypoints, "keypoints_conf", np.float64), 0.0))
        state["lengths"].append(observed_bone_lengths(world, torch.nan_to_num(vis)))
        if len(frames):
            state["last_index"] = int(frames.frame_indices[-1])
        lengths = torch.cat(state["lengths"])
        median = torch.nanmedian(lengths, dim=0).values if len(lengths) else \
            torch.full((len(SHAPE_BONES),), float("nan"), dtype=torch.float64)
        return fit_betas_to_bone_lengths(median, *self._heavy_shape_space)


def image_consistent_landmarks(world: torch.Tensor, keypoints_2d: torch.Tensor, visibility: torch.Tensor,
                               weight: float, min_visibility: float = MIN_VISIBILITY,
                               perspective: tuple[float, float, float] | None = None) -> torch.Tensor:
    """World landmarks moved, in the image plane, towards where the 2D landmarks put them (step 0).

    world: (T, 33, 3) metres (MediaPipe pose world frame = camera axes); keypoints_2d: (T, 33, 2) px, NaN where
    unseen; visibility: (T, 33); weight in [0, 1]: 0 keeps the world landmarks, 1 takes x, y entirely from the 2D
    landmarks back-projected through the weak-perspective camera that best maps the world landmarks onto them
    (fitted on the seen CAMERA_PAIRS landmarks). z (depth) is always the world landmarks'. Landmarks without a
    finite 2D position, and frames where no camera can be fitted, keep their world position.
    perspective: (f, cx, cy) px of a pinhole camera: back-project along each landmark's ray at its own depth
    instead (the run's `body.camera = "perspective"`).
    Returns (T, 33, 3) metres.
    """
    marks = [m for _, m in CAMERA_PAIRS]
    finite_2d = torch.isfinite(keypoints_2d).all(-1)
    weights = torch.where(finite_2d[:, marks] & (visibility[:, marks] >= min_visibility), visibility[:, marks],
                          torch.zeros_like(visibility[:, marks]))
    s, tx, ty = fit_weak_perspective(world[:, marks], keypoints_2d[:, marks], weights)
    ok = (torch.isfinite(s) & (s > 0))[:, None] & finite_2d                               # (T, 33)
    back = (torch.nan_to_num(keypoints_2d) - torch.stack([tx, ty], -1)[:, None]) / s[:, None, None]
    if perspective is not None:
        # Pinhole (f, cx, cy): the landmark's ray at its own depth. With the weak fit's root at depth Z0 = f / s and
        # lateral offset ((tx - cx) / s, (ty - cy) / s), a landmark z metres behind the root back-projects to
        # x = (u - cx) (Z0 + z) / f - (tx - cx) / s: the weak formula where z = 0.
        f, cx, cy = perspective
        centre = torch.tensor([cx, cy], dtype=world.dtype)
        depth = (f / s)[:, None] + world[..., 2]                                            # (T, 33)
        back = ((torch.nan_to_num(keypoints_2d) - centre) * (depth / f)[..., None]
                - ((torch.stack([tx, ty], -1) - centre) / s[:, None])[:, None])
    xy = torch.where(ok[..., None], world[..., :2] + weight * (back - world[..., :2]), world[..., :2])
    return torch.cat([xy, world[..., 2:]], dim=-1)


def body_from_keypoints(keypoints: "pa.Table", model: "BodyModel", betas: torch.Tensor, width: int,
                        height: int, image_plane_weight: float | None = None, *, camera: str = "weak_perspective",
                        fov_deg: float | None = None) -> dict[str, np.ndarray]:
    """The body table's parameter, camera and quality columns for the rows of a keypoints table (one video's
    frames of one size). betas: (B,) float64, the shape of these frames (B <= the model's; the table stores
    the first 10, zero-padded). image_plane_weight: see `image_consistent_landmarks` (None: IMAGE_PLANE_WEIGHT).
    camera: "weak_perspective" (the camera fit of the module docstring) or "perspective" (transl fitted in closed
    form under the pinhole of focal `operators.fit.camera.focal_from_fov(width, height, fov_deg)`, principal point the
    image centre; `operators.fit.camera.fit_translation`). fov_deg None: the nominal f = max(W, H) (53 degrees)."""
    if image_plane_weight is None:
        image_plane_weight = IMAGE_PLANE_WEIGHT
    betas = torch.as_tensor(betas, dtype=torch.float64)
    rest_joints = model.rest_joints(betas)
    detected = keypoints.column("pose_detected").to_numpy(zero_copy_only=False).astype(bool)
    world = schemas.column_to_numpy(keypoints, "world_landmarks", np.float64)
    kp2d = schemas.column_to_numpy(keypoints, "keypoints_2d", np.float64)
    vis = schemas.column_to_numpy(keypoints, "keypoints_conf", np.float64)
    n = len(detected)
    valid = detected & np.isfinite(world).all(axis=(1, 2))
    world_t = torch.from_numpy(np.where(valid[:, None, None], np.nan_to_num(world), 0.0))
    vis_t = torch.from_numpy(np.where(valid[:, None], np.nan_to_num(vis), 0.0))
    kp2d_t = torch.from_numpy(np.where(valid[:, None, None], kp2d, np.nan))
    focal = float(max(width, height)) if fov_deg is None else focal_from_fov(width, height, fov_deg)
    if image_plane_weight > 0:
        world_t = image_consistent_landmarks(world_t, kp2d_t, vis_t, image_plane_weight, perspective=(
            (focal, width / 2.0, height / 2.0) if camera == "perspective" else None))
    lifted = lift_world_landmarks(world_t, vis_t, rest_joints)
    rel = lifted["rel_rotmats"]
    rotvecs = rotmat_to_rotvec(rel)                                   # (n, 22, 3)
    valid_t = torch.from_numpy(valid)
    rotvecs = torch.where(valid_t[:, None, None], rotvecs, torch.zeros_like(rotvecs))
    global_orient, body_pose = rotvecs[:, 0], rotvecs[:, 1:].reshape(n, 63)

    # Posed joints (camera-frame orientation, no translation) for the camera fit.
    full = model.full_pose_rotmats(global_orient, body_pose)
    _, joints = model.joints_forward(full, rest_joints)
    model_idx = [j for j, _ in CAMERA_PAIRS]
    mp_idx = [m for _, m in CAMERA_PAIRS]
    pix = torch.from_numpy(kp2d[:, mp_idx])
    weights = torch.from_numpy(np.where(np.isfinite(kp2d[:, mp_idx]).all(-1), vis[:, mp_idx], 0.0))
    weights = torch.where(valid_t[:, None], weights, torch.zeros_like(weights))
    # The seen landmarks only (a half-visible hip guessed below the frame pulls the scale off); where fewer than
    # two are seen, every landmark by its visibility.
    seen_weights = torch.where(weights >= MIN_VISIBILITY, weights, torch.zeros_like(weights))
    s, tx, ty = fit_weak_perspective(joints[:, model_idx], pix, seen_weights)
    s_all, tx_all, ty_all = fit_weak_perspective(joints[:, model_idx], pix, weights)
    fallback = ~torch.isfinite(s)
    s, tx, ty = (torch.where(fallback, a, b) for a, b in ((s_all, s), (tx_all, tx), (ty_all, ty)))
    cx, cy = width / 2.0, height / 2.0
    good = valid_t & torch.isfinite(s) & (s > 0)
    s = torch.where(good, s, torch.full_like(s, focal / NOMINAL_DEPTH_M))
    transl = torch.stack([torch.where(good, (tx - cx) / s, torch.zeros_like(s)),
                          torch.where(good, (ty - cy) / s, torch.zeros_like(s)), focal / s], dim=-1)
    if camera == "perspective":
        # The translation that puts the posed joints on the 2D landmarks through the pinhole (the weak fit above
        # is its start where this one cannot be solved), and the weak camera linearised at the pelvis's depth.
        fw = torch.where(seen_weights.sum(-1, keepdim=True) > 0, seen_weights, weights)
        t_persp = fit_translation(joints[:, model_idx], pix, fw, torch.full((n, 2), focal, dtype=joints.dtype),
                                  torch.tensor([cx, cy], dtype=joints.dtype).expand(n, 2))
        ok = good & torch.isfinite(t_persp).all(-1) & (t_persp[:, 2] > 0.1)
        transl = torch.where(ok[:, None], t_persp, transl)
        s = torch.where(ok, focal / transl[:, 2], s)
    elif camera != "weak_perspective":
        raise ValueError(f"unknown camera {camera!r}; choose weak_perspective or perspective")
    camera = torch.stack([s, torch.full_like(s, cx), torch.full_like(s, cy)], dim=-1)

    score = np.where(valid, vis[:, list(SCORE_LANDMARKS)].mean(axis=1), 0.0)
    f32 = np.float32
    stored_betas = np.zeros(10, f32)
    stored_betas[:min(10, len(betas))] = betas[:10].numpy()
    return {
        "global_orient": global_orient.numpy().astype(f32),
        "body_pose": body_pose.numpy().astype(f32),
        "left_hand_pose": np.zeros((n, 45), f32), "right_hand_pose": np.zeros((n, 45), f32),
        "jaw_pose": np.zeros((n, 3), f32), "betas": np.tile(stored_betas, (n, 1)), "expression": np.zeros((n, 10), f32),
        "transl": transl.numpy().astype(f32),
        "camera_weak_perspective": camera.numpy().astype(f32),
        "camera_focal_px": np.full((n, 2), focal, f32),
        "camera_principal_px": np.tile(np.array([cx, cy], f32), (n, 1)),
        "body_valid": valid,
        "body_score": score.astype(f32),
    }
