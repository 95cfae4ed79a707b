"""Estimator-like observations of a synthetic sequence: what MediaPipe, a detector, SMPLer-X and WiLoR would say.

`observe(seq, body_model, seed)` poses the ground truth with the body model and derives four tables in their
declared schemas (validated), each with errors shaped like the real estimator's:

- `keypoints` (MediaPipe Pose, 33 landmarks): joints and approximate surface points (head points from the head's
  rotation, hand points from finger joints) projected with the nominal PERSPECTIVE camera, pixel noise,
  visibility ~0.9-1 in the image and low outside it, occasional low-confidence outliers.
- `detections`: the signer's box (track id = segment) and square hand boxes; a hand box is missing exactly where
  the hand estimator misses that hand.
- `body` (SMPLer-X-like): every rotation jittered per frame (so the smoother has work), shoulders with a per-segment
  bias (loose clothing) plus noise, the forearm twist UNDER-estimated (its elbow carries a fraction `twist_gain` of
  the arm's whole pronation, elbow and wrist parts together: the source of "broken wrists" when the hand
  estimator's wrist rotation is substituted naively), a wrist that keeps the true flexion/deviation but not the
  true wrist twist (its own twist is noise, `wrist_twist_deg`), the forearm's direction off by a swing of the elbow
  (`forearm_direction_deg` per frame, `forearm_direction_bias_deg` per segment), coarse hands near the mean hand
  (`hand_gt_weight` of the true stored pose plus noise: 17-19 mm hand PA-MPVPE on the stand-in model, "poor"
  19-21 mm), noisy shape, depth and a weak-perspective camera fitted to the image of its own joints.
- `hands` (WiLoR-like MANO): fingers (~6 mm hand PA-MPVPE) and the GLOBAL wrist rotation (~5 degrees mean error)
  accurate up to small noise, plus palm flips (`HandNoise.flip_rate` of the frames: the hand turned by 180 deg
  about its own long axis, wrist to middle knuckle, the front/back ambiguity of a hand crop). Conventions are
  written from ../shared/notes/method.md, not from the align step: WiLoR gives MANO rotations relative to the
  FLAT hand (smplx adds hands_mean in axis-angle before Rodrigues, so R_flat = exp(stored + hands_mean)) and a
  left hand as a mirrored right hand, R -> M R M^T with M = diag(-1, 1, 1) for the wrist and all 15 fingers,
  points x -> -x (`hand_pose_convention = flat`, `left_hand_mirrored = true`); `observe(hand_convention=...)`
  also gives the SMPL-X-like `mean_relative` convention and/or an unmirrored left hand. Each hand is missing in
  bursts for ~`hand_miss_rate` of the frames (present false, score 0, zeros / NaN).

`ground_truth_table(seq)` gives the ground truth itself as a `smoothed` table, for metrics.

All randomness comes from `synthetic.motion.rng_for(seed, "observe", video_id, <stream>)`: the same (sequence, seed,
settings) gives identical tables in any process. Noise levels are the fields of `BodyNoise`, `HandNoise`,
`KeypointNoise` (documented defaults); `BODY_QUALITIES` holds the two body estimators of the modularity benchmark.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Literal, Mapping

import numpy as np
import pyarrow as pa
import torch
from scipy.spatial.transform import Rotation

from tamaththul3d import schemas
from tamaththul3d.schemas.faces import NUM_POINTS as FACE_MESH_POINTS
from tamaththul3d.kinematics.rotations import (project_perspective, rotmat_to_rotvec, rotvec_to_rotmat, twist_angle,
                                               viewing_ray_rotmats)
from tamaththul3d.kinematics.skeleton import (
    HEAD, L_ELBOW, L_EYE, L_HIP, L_SHOULDER, L_WRIST, LEFT_HAND_JOINTS, R_ELBOW, R_EYE, R_HIP, R_SHOULDER, R_WRIST,
    RIGHT_HAND_JOINTS,
)

from .motion import SyntheticSequence, rng_for

__all__ = [
    "BodyNoise", "HandNoise", "KeypointNoise", "BODY_QUALITIES", "HANDS_METADATA", "PosedJoints", "observe",
    "ground_truth_table", "pose_parameters", "pose_ground_truth", "hand_keypoints_21", "mediapipe_points",
    "resolve_body_noise", "MEDIAPIPE_LIKE_DEPTH", "depth_errors", "face_mesh_observation", "ibug_to_face_mesh",
]

TABLES = ("keypoints", "detections", "body", "hands")
#: The conventions the synthetic hand estimator declares (as WiLoR does).
HANDS_METADATA = {"hand_pose_convention": "flat", "left_hand_mirrored": "true"}


# ---------------------------------------------------------------------------------------------------------------
# Noise levels
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BodyNoise:
    """Errors of the synthetic whole-body estimator. Angles are standard deviations per rotation-vector component
    (degrees) of a perturbation composed on the right (R_est = R_true exp(n)); `*_bias_*` are drawn once per segment.

    global_orient_deg: pelvis jitter. joint_deg: jitter of every body joint (spine, legs, collars, neck, head...).
    shoulder_bias_deg: magnitude of a constant per-segment shoulder offset (loose clothing hides the shoulder);
    shoulder_deg: extra shoulder jitter. twist_gain: fraction of the arm's whole forearm twist (elbow + wrist parts
    of the truth) the estimator reports, all of it at the elbow. wrist_deg: wrist jitter. wrist_twist_deg: the
    estimator's own wrist twist (std, degrees; the true wrist twist is not seen). forearm_direction_deg /
    forearm_direction_bias_deg: the forearm's direction error, a swing of the elbow about an axis orthogonal to the
    forearm, per frame (std) and per segment (magnitude).
    hand_gt_weight / hand_deg: the estimator's stored hand pose = weight * true stored pose + N(0, hand_deg), i.e.
    a coarse hand near the mean hand. jaw_deg: jaw jitter. betas_bias / betas_std: per-segment and per-frame shape
    error; expression_std. transl_m: lateral jitter (x, y); depth_m / depth_bias_m: depth jitter and per-segment
    depth bias (monocular depth is the least certain). camera_scale_rel / camera_offset_px: error of the fitted
    weak-perspective camera (relative scale, pixels).
    """
    global_orient_deg: float = 1.5
    joint_deg: float = 1.5
    shoulder_bias_deg: float = 6.0
    shoulder_deg: float = 3.0
    twist_gain: float = 0.2
    wrist_deg: float = 5.0
    wrist_twist_deg: float = 8.0
    forearm_direction_deg: float = 3.0
    forearm_direction_bias_deg: float = 4.0
    hand_gt_weight: float = 0.2
    hand_deg: float = 11.5
    jaw_deg: float = 2.0
    betas_bias: float = 0.15
    betas_std: float = 0.03
    expression_std: float = 0.1
    transl_m: float = 0.004
    depth_m: float = 0.02
    depth_bias_m: float = 0.05
    camera_scale_rel: float = 0.004
    camera_offset_px: float = 1.0

    def scaled(self, factor: float) -> "BodyNoise":
        """Every noise level times `factor` (twist_gain and hand_gt_weight, which are not noise, unchanged)."""
        if factor < 0:
            raise ValueError(f"a body noise factor must be >= 0, got {factor}")
        keep = {"twist_gain", "hand_gt_weight"}
        return replace(self, **{k: v * factor for k, v in asdict(self).items() if k not in keep})


#: The two body estimators of the modularity benchmark: "good" (SMPLer-X-like) and "poor" (an older, noisier
#: backbone that sees no forearm twist at all).
BODY_QUALITIES: dict[str, BodyNoise] = {
    "good": BodyNoise(),
    "poor": BodyNoise(global_orient_deg=4.0, joint_deg=4.0, shoulder_bias_deg=12.0, shoulder_deg=6.0, twist_gain=0.0,
                      wrist_deg=10.0, wrist_twist_deg=15.0, forearm_direction_deg=6.0, forearm_direction_bias_deg=8.0,
                      hand_gt_weight=0.1, hand_deg=14.0, jaw_deg=4.0, betas_bias=0.4, betas_std=0.08,
                      expression_std=0.2, transl_m=0.01, depth_m=0.05, depth_bias_m=0.12, camera_scale_rel=0.01,
                      camera_offset_px=3.0),
}


def resolve_body_noise(body_quality: str | float | BodyNoise) -> BodyNoise:
    """"good" / "poor", a factor on the "good" noise levels, or a BodyNoise."""
    if isinstance(body_quality, BodyNoise):
        return body_quality
    if isinstance(body_quality, str):
        if body_quality not in BODY_QUALITIES:
            raise ValueError(f"body_quality {body_quality!r} is not one of {sorted(BODY_QUALITIES)}; or pass a "
                             f"number (a factor on the 'good' noise levels) or a BodyNoise")
        return BODY_QUALITIES[body_quality]
    if isinstance(body_quality, (int, float)) and not isinstance(body_quality, bool):
        return BODY_QUALITIES["good"].scaled(float(body_quality))
    raise TypeError(f"body_quality must be 'good', 'poor', a number or a BodyNoise, got {body_quality!r}")


@dataclass(frozen=True)
class HandNoise:
    """Errors of the synthetic MANO hand estimator.

    wrist_deg / finger_deg: std per rotvec component (degrees) of the global wrist rotation and of each finger
    joint. keypoints_3d_m: 3D keypoint noise (metres); keypoints_2d_px / box_px: image noise (pixels).
    miss_burst_frames: mean length of a run of missed frames (occlusions last a few frames).
    score_range: confidence of a found hand. flip_rate: share of found hands whose wrist rotation comes out turned
    by 180 deg about the hand's long axis (palm for back; an assumption, no published rate: 1%).
    """
    wrist_deg: float = 3.0
    finger_deg: float = 7.0
    keypoints_3d_m: float = 0.003
    keypoints_2d_px: float = 2.0
    box_px: float = 3.0
    miss_burst_frames: float = 3.0
    score_range: tuple[float, float] = (0.85, 0.99)
    flip_rate: float = 0.01


@dataclass(frozen=True)
class KeypointNoise:
    """Errors of the synthetic MediaPipe Pose.

    pixel_px: 2D noise; low_conf_rate: share of landmark-frames that come out as low-confidence outliers, with
    outlier_px noise and confidence in low_conf_range; world_m: noise of the world landmarks (metres);
    person_box_px: noise of the signer box corners.
    World-landmark depth errors like MediaPipe's (off by default, so default observations stay as they were):
    each landmark's depth (camera z) relative to the torso plane (the mean depth of the shoulders and hips,
    landmarks 11, 12, 23, 24) is pulled towards that plane by `world_depth_pull` (0: kept, 1: flattened onto it),
    plus Gaussian depth noise of `world_depth_noise_per_m` metres per metre of the true distance from the plane
    (a hand 0.4 m in front of the chest at 0.25 gets 0.1 m of depth noise). `MEDIAPIPE_LIKE_DEPTH` holds a set.
    """
    pixel_px: float = 2.0
    low_conf_rate: float = 0.03
    outlier_px: float = 12.0
    low_conf_range: tuple[float, float] = (0.05, 0.35)
    world_m: float = 0.01
    person_box_px: float = 3.0
    world_depth_pull: float = 0.0
    world_depth_noise_per_m: float = 0.0


#: World-landmark depth errors of the kind MediaPipe Pose shows: depth pulled halfway to the torso plane, noise a
#: quarter of the distance from it. A modelling choice (depth flattening and distance-dependent depth noise are
#: the qualitative behaviour of monocular world landmarks); no clip chose these values.
MEDIAPIPE_LIKE_DEPTH = {"world_depth_pull": 0.5, "world_depth_noise_per_m": 0.25}
#: MediaPipe Pose landmarks whose mean depth is the torso plane of the depth-error model: shoulders and hips.
TORSO_PLANE_LANDMARKS = (11, 12, 23, 24)


def depth_errors(world: np.ndarray, pull: float, noise_per_m: float, rng: np.random.Generator) -> np.ndarray:
    """(T, P, 3) world landmarks with KeypointNoise's depth errors (its docstring): z relative to the torso plane
    (mean z of TORSO_PLANE_LANDMARKS per frame) times (1 - pull), plus N(0, noise_per_m |z - plane|) noise.
    world: (T, P, 3) metres, camera-aligned axes (z away from the camera)."""
    out = np.array(world, np.float64, copy=True)
    plane = out[:, list(TORSO_PLANE_LANDMARKS), 2].mean(-1, keepdims=True)             # (T, 1)
    offset = out[..., 2] - plane
    out[..., 2] = plane + (1.0 - pull) * offset + rng.normal(0.0, 1.0, offset.shape) * noise_per_m * np.abs(offset)
    return out


# ---------------------------------------------------------------------------------------------------------------
# Posing the ground truth
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PosedJoints:
    """SMPL-X parameters posed by a body model (float64 numpy).

    rest_joints (T, 55, 3) model frame, metres; glob_rotmats (T, 55, 3, 3) joint rotations in the camera frame;
    rel_rotmats (T, 55, 3, 3) local rotations (full pose: hands_mean included); joints (T, 55, 3) camera frame,
    metres (transl applied).
    """
    rest_joints: np.ndarray
    rel_rotmats: np.ndarray
    glob_rotmats: np.ndarray
    joints: np.ndarray


def pose_parameters(body_model, params: Mapping[str, np.ndarray]) -> PosedJoints:
    """Joints-only forward kinematics of table-layout parameters with `body_model` (a BodyModel).

    params: numpy float arrays with T rows: global_orient (T, 3), body_pose (T, 63), jaw_pose (T, 3),
    left_hand_pose / right_hand_pose (T, 45) STORED (mean-relative), betas (T, B), transl (T, 3) metres.
    """
    t = {k: torch.as_tensor(np.asarray(params[k], dtype=np.float64)) for k in
         ("global_orient", "body_pose", "jaw_pose", "left_hand_pose", "right_hand_pose", "betas", "transl")}
    rest = body_model.rest_joints(t["betas"])
    rel = body_model.full_pose_rotmats(t["global_orient"], t["body_pose"], t["jaw_pose"], t["left_hand_pose"],
                                       t["right_hand_pose"])
    glob, joints = body_model.joints_forward(rel, rest, t["transl"])
    return PosedJoints(rest.numpy(), rel.numpy(), glob.numpy(), joints.numpy())


def pose_ground_truth(seq: SyntheticSequence, body_model) -> PosedJoints:
    """Pose `seq` with `body_model` (a kinematics.body_model.BodyModel): joints and rotations per frame."""
    return pose_parameters(body_model, seq.arrays())


def _project(points: np.ndarray, seq: SyntheticSequence) -> np.ndarray:
    """Perspective projection of camera-frame points (T, N, 3) metres with the sequence's camera -> (T, N, 2) px."""
    return project_perspective(torch.from_numpy(points), torch.from_numpy(seq.camera_focal_px),
                               torch.from_numpy(seq.camera_principal_px)).numpy()


# ---------------------------------------------------------------------------------------------------------------
# Landmark sets
# ---------------------------------------------------------------------------------------------------------------

#: Offsets (metres) from the head joint in the head's rest frame (canonical: x subject's left, y up, z forward)
#: of MediaPipe's face points; the eye points are the SMPL-X eye joints +-1.5 cm sideways.
_HEAD_OFFSETS = {0: (0.0, 0.02, 0.105), 7: (0.075, 0.04, 0.0), 8: (-0.075, 0.04, 0.0),
                 9: (0.025, -0.015, 0.09), 10: (-0.025, -0.015, 0.09)}
#: MediaPipe eye landmark -> (SMPL-X eye joint, sideways offset in the head frame); inner = towards the midline.
_EYE_POINTS = {1: (L_EYE, -0.015), 2: (L_EYE, 0.0), 3: (L_EYE, 0.015),
               4: (R_EYE, 0.015), 5: (R_EYE, 0.0), 6: (R_EYE, -0.015)}
#: MediaPipe landmark -> SMPL-X joint for the points that are joints (pinky/index = the knuckle joint, thumb = its
#: last joint; legs: knees, ankles).
_JOINT_POINTS = {11: L_SHOULDER, 12: R_SHOULDER, 13: L_ELBOW, 14: R_ELBOW, 15: L_WRIST, 16: R_WRIST,
                 17: LEFT_HAND_JOINTS[6], 18: RIGHT_HAND_JOINTS[6], 19: LEFT_HAND_JOINTS[0], 20: RIGHT_HAND_JOINTS[0],
                 21: LEFT_HAND_JOINTS[14], 22: RIGHT_HAND_JOINTS[14], 23: L_HIP, 24: R_HIP, 25: 4, 26: 5, 27: 7,
                 28: 8}
#: Heels (from the ankles) and foot tips (from the foot joints), offsets in the joint's rest frame.
_FOOT_POINTS = {29: (7, (0.0, -0.06, -0.06)), 30: (8, (0.0, -0.06, -0.06)),
                31: (10, (0.0, -0.02, 0.08)), 32: (11, (0.0, -0.02, 0.08))}
HAND_LANDMARKS = (17, 18, 19, 20, 21, 22)
#: The top of the head, for the signer box (head frame offset).
_HEAD_TOP = (0.0, 0.16, 0.02)


def mediapipe_points(pose: PosedJoints) -> np.ndarray:
    """The 33 MediaPipe Pose landmarks (T, 33, 3) in the camera frame, metres, from posed joints and rotations."""
    joints, glob = pose.joints, pose.glob_rotmats
    out = np.empty(joints.shape[:1] + (33, 3))
    head_pos, head_rot = joints[:, HEAD], glob[:, HEAD]
    for k, offset in _HEAD_OFFSETS.items():
        out[:, k] = head_pos + head_rot @ np.asarray(offset)
    for k, (eye, side) in _EYE_POINTS.items():
        out[:, k] = joints[:, eye] + head_rot @ np.array([side, 0.0, 0.0])
    for k, j in _JOINT_POINTS.items():
        out[:, k] = joints[:, j]
    for k, (j, offset) in _FOOT_POINTS.items():
        out[:, k] = joints[:, j] + glob[:, j] @ np.asarray(offset)
    return out


#: SMPL-X joints of one hand in MediaPipe hand order; -1 marks a fingertip (extrapolated, SMPL-X has no tip joint).
def _hand_order(side: str) -> list[int]:
    fingers = LEFT_HAND_JOINTS if side == "left" else RIGHT_HAND_JOINTS
    wrist = L_WRIST if side == "left" else R_WRIST
    index, middle, pinky, ring, thumb = (fingers[3 * f:3 * f + 3] for f in range(5))
    order = [wrist]
    for finger in (thumb, index, middle, ring, pinky):  # MediaPipe: thumb 1-4, index 5-8, middle, ring, pinky
        order += list(finger) + [-1]
    return order


#: Distal phalanx length as a fraction of the middle one (tip = last joint + this x (last - previous)).
_TIP_EXTENSION = 0.85


def hand_keypoints_21(pose: PosedJoints, side: Literal["left", "right"]) -> np.ndarray:
    """The 21 hand keypoints (T, 21, 3), camera frame, metres, MediaPipe/OpenPose order; tips extrapolated."""
    order = _hand_order(side)
    out = np.empty(pose.joints.shape[:1] + (21, 3))
    for k, j in enumerate(order):
        if j >= 0:
            out[:, k] = pose.joints[:, j]
        else:
            out[:, k] = out[:, k - 1] + _TIP_EXTENSION * (out[:, k - 1] - out[:, k - 2])
    return out


# ---------------------------------------------------------------------------------------------------------------
# Noise helpers
# ---------------------------------------------------------------------------------------------------------------


def _perturb(rotmats: np.ndarray, rng: np.random.Generator, deg: float | np.ndarray) -> np.ndarray:
    """R exp(n) with n ~ N(0, deg) per rotvec component: (..., 3, 3) -> (..., 3, 3)."""
    noise = rng.normal(0.0, 1.0, rotmats.shape[:-2] + (3,)) * np.deg2rad(deg)
    return rotmats @ rotvec_to_rotmat(torch.from_numpy(noise)).numpy()


def _rotvecs(rotmats: np.ndarray) -> np.ndarray:
    return rotmat_to_rotvec(torch.from_numpy(np.ascontiguousarray(rotmats))).numpy()


def _swing_twist_scipy(rotmats: np.ndarray, axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(swing (T, 3, 3), twist angle (T,) rad) with R = swing exp(angle f): scipy quaternions (x, y, z, w), the twist
    quaternion normalize((v.f) f, w) (method.md step 3), written here so the ground truth does not use the code
    it tests. rotmats (T, 3, 3), axes (T, 3) unit."""
    q = Rotation.from_matrix(rotmats).as_quat()
    q = np.where(q[:, 3:] < 0, -q, q)
    along = (q[:, :3] * axes).sum(-1)
    angle = 2.0 * np.arctan2(along, q[:, 3])
    swing = (Rotation.from_matrix(rotmats) * Rotation.from_rotvec(-angle[:, None] * axes)).as_matrix()
    return swing, angle


def _orthogonal(vectors: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """The part of vectors (T, 3) orthogonal to unit axes (T, 3)."""
    return vectors - (vectors * axes).sum(-1, keepdims=True) * axes


#: M = diag(-1, 1, 1): WiLoR's left hand is a right hand in the YZ-mirrored frame, R -> M R M^T (method.md).
_MIRROR = np.diag([-1.0, 1.0, 1.0])


def _mirror_rotvecs_by_matrix(rotvecs: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) -> those of M R M^T, through matrices (method.md's definition)."""
    r = Rotation.from_rotvec(rotvecs.reshape(-1, 3)).as_matrix()
    return Rotation.from_matrix(_MIRROR @ r @ _MIRROR.T).as_rotvec().reshape(rotvecs.shape)


def _miss_mask(rng: np.random.Generator, num_frames: int, rate: float, burst: float) -> np.ndarray:
    """(T,) bool: frames in runs of misses with mean length `burst`, covering ~`rate` of the frames.

    Runs start independently with probability p per frame and last Geometric(1/burst) frames; a frame is covered
    with probability 1 - prod_k (1 - p q^k) ~ 1 - exp(-p burst), q = 1 - 1/burst, hence p = -ln(1 - rate) / burst.
    """
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"hand_miss_rate must be in [0, 1), got {rate}")
    if rate == 0.0:
        return np.zeros(num_frames, bool)
    burst = max(burst, 1.0)
    p_start = min(1.0, -np.log1p(-rate) / burst)
    starts = np.flatnonzero(rng.random(num_frames) < p_start)
    lengths = rng.geometric(1.0 / burst, size=starts.size)
    # Frame indices covered by each run: start + 0..length-1, all runs at once.
    offsets = np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    covered = np.repeat(starts, lengths) + offsets
    mask = np.zeros(num_frames, bool)
    mask[covered[covered < num_frames]] = True
    return mask


def _square_box(points_2d: np.ndarray, scale: float, min_side: float) -> np.ndarray:
    """(T, N, 2) px -> (T, 4) square boxes (x1, y1, x2, y2) around the points' extent, side x `scale`."""
    lo, hi = points_2d.min(axis=1), points_2d.max(axis=1)
    centre = (lo + hi) / 2
    half = np.maximum((hi - lo).max(axis=1) * scale, min_side)[:, None] / 2
    return np.concatenate([centre - half, centre + half], axis=1)


def _clip_boxes(boxes: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(T, 4) boxes (x1, y1, x2, y2) px clipped to an image of `size` (width, height), as detectors report them."""
    return np.concatenate([np.clip(boxes[:, :2], 0, size), np.clip(boxes[:, 2:], 0, size)], axis=1)


def _keys(seq: SyntheticSequence) -> dict[str, object]:
    return {"video_id": [seq.video_id] * seq.num_frames, "frame_index": seq.frame_indices.astype(np.int32),
            "timestamp_s": seq.timestamps_s.astype(np.float64)}


def _image_size(seq: SyntheticSequence) -> dict[str, np.ndarray]:
    n = seq.num_frames
    return {"image_width": np.full(n, seq.image_width, np.int32),
            "image_height": np.full(n, seq.image_height, np.int32)}


# ---------------------------------------------------------------------------------------------------------------
# The four estimators
# ---------------------------------------------------------------------------------------------------------------


def _keypoints(seq: SyntheticSequence, pose: PosedJoints, rng_stream, noise: KeypointNoise) -> pa.Table:
    n = seq.num_frames
    points = mediapipe_points(pose)
    true_2d = _project(points, seq)
    rng = rng_stream("keypoints")
    inside = ((true_2d[..., 0] >= 0) & (true_2d[..., 0] < seq.image_width) & (true_2d[..., 1] >= 0)
              & (true_2d[..., 1] < seq.image_height))
    conf = np.where(inside, rng.uniform(0.9, 0.995, (n, 33)), rng.uniform(0.02, 0.2, (n, 33)))
    conf[:, HAND_LANDMARKS] *= np.where(inside[:, HAND_LANDMARKS], 0.9, 1.0)  # small, fast parts: less sure
    outlier = rng.random((n, 33)) < noise.low_conf_rate
    conf = np.where(outlier, rng.uniform(*noise.low_conf_range, (n, 33)), conf)
    sigma = np.where(outlier, noise.outlier_px, noise.pixel_px)[..., None]
    kp2d = true_2d + rng.normal(0.0, 1.0, true_2d.shape) * sigma
    mid_hip = (points[:, 23] + points[:, 24]) / 2
    world = points - mid_hip[:, None] + rng.normal(0.0, noise.world_m, points.shape)
    if noise.world_depth_pull or noise.world_depth_noise_per_m:   # its own stream: the draws above stay the same
        world = depth_errors(world, noise.world_depth_pull, noise.world_depth_noise_per_m,
                             rng_stream("keypoints", "world_depth"))
    return schemas.build_table("keypoints", {
        **_keys(seq), **_image_size(seq), "pose_detected": np.ones(n, bool), "keypoints_2d": kp2d,
        "keypoints_conf": conf, "world_landmarks": world})


def _detections(seq: SyntheticSequence, pose: PosedJoints, missing: dict[str, np.ndarray], rng_stream,
                kp_noise: KeypointNoise, hand_noise: HandNoise) -> pa.Table:
    n = seq.num_frames
    rng = rng_stream("detections")
    points = mediapipe_points(pose)[:, :25]
    head_top = pose.joints[:, HEAD] + pose.glob_rotmats[:, HEAD] @ np.asarray(_HEAD_TOP)
    body_2d = _project(np.concatenate([points, head_top[:, None]], axis=1), seq)
    lo, hi = body_2d.min(axis=1), body_2d.max(axis=1)
    pad = 0.08 * (hi - lo)
    size = np.array([seq.image_width, seq.image_height], float)
    person = np.concatenate([lo - pad, hi + pad], axis=1) + rng.normal(0.0, kp_noise.person_box_px, (n, 4))
    person = _clip_boxes(person, size)
    cols = {**_keys(seq), **_image_size(seq), "person_box": person,
            "person_score": rng.uniform(0.9, 0.99, n).astype(np.float32), "track_id": seq.segment_ids.astype(np.int32)}
    for side in ("left", "right"):
        hand_2d = _project(hand_keypoints_21(pose, side), seq)
        box = _clip_boxes(_square_box(hand_2d, 1.3, 16.0) + rng.normal(0.0, hand_noise.box_px, (n, 4)), size)
        score = rng.uniform(0.8, 0.98, n)
        box[missing[side]] = np.nan
        score[missing[side]] = 0.0
        cols[f"{side}_hand_box"], cols[f"{side}_hand_score"] = box, score.astype(np.float32)
    return schemas.build_table("detections", cols)


def _hands(seq: SyntheticSequence, pose: PosedJoints, body_model, missing: dict[str, np.ndarray], rng_stream,
           noise: HandNoise, convention: str = "flat", left_mirrored: bool = True) -> pa.Table:
    n = seq.num_frames
    cols: dict[str, object] = dict(_keys(seq))
    for side, wrist, stored, mean, middle in (
            ("left", L_WRIST, seq.left_hand_pose, body_model.hands_mean_left, LEFT_HAND_JOINTS[3]),
            ("right", R_WRIST, seq.right_hand_pose, body_model.hands_mean_right, RIGHT_HAND_JOINTS[3])):
        rng = rng_stream("hands", side)
        present = ~missing[side]
        orient = _perturb(pose.glob_rotmats[:, wrist], rng, noise.wrist_deg)
        # Palm flips: 180 deg about the hand's long axis (wrist -> middle knuckle, the wrist's own rest frame).
        long_axis = pose.rest_joints[:, middle] - pose.rest_joints[:, wrist]
        long_axis = long_axis / np.linalg.norm(long_axis, axis=-1, keepdims=True)
        flipped = rng.random(n) < noise.flip_rate
        flip = Rotation.from_rotvec(np.where(flipped[:, None], np.pi * long_axis, 0.0)).as_matrix()
        global_orient = Rotation.from_matrix(orient @ flip).as_rotvec()
        # MANO (WiLoR) poses are relative to the FLAT hand: aa_flat = stored + hands_mean (as smplx adds it).
        finger_noise = rng.normal(0.0, np.deg2rad(noise.finger_deg), (n, 15, 3))
        pose_out = stored.reshape(n, 15, 3) + (mean.reshape(15, 3) if convention == "flat" else 0.0) + finger_noise
        keypoints_3d = hand_keypoints_21(pose, side)
        keypoints_2d = _project(keypoints_3d, seq) + rng.normal(0.0, noise.keypoints_2d_px, (n, 21, 2))
        keypoints_3d = keypoints_3d - keypoints_3d[:, :1] + rng.normal(0.0, noise.keypoints_3d_m, (n, 21, 3))
        box = _square_box(keypoints_2d, 1.3, 16.0) + rng.normal(0.0, noise.box_px, (n, 4))
        betas = np.tile(rng.normal(0.0, 0.3, 10), (n, 1))
        score = rng.uniform(*noise.score_range, n)
        if side == "left" and left_mirrored:
            # WiLoR sees a left hand as a mirrored right hand: rotations M R M^T and points M p.
            global_orient = _mirror_rotvecs_by_matrix(global_orient)
            pose_out = _mirror_rotvecs_by_matrix(pose_out)
            keypoints_3d = keypoints_3d @ _MIRROR.T
        for values in (global_orient, pose_out, betas, score):
            values[~present] = 0.0
        for values in (keypoints_3d, keypoints_2d, box):
            values[~present] = np.nan
        cols.update({f"{side}_present": present, f"{side}_score": score.astype(np.float32),
                     f"{side}_global_orient": global_orient, f"{side}_hand_pose": pose_out.reshape(n, 45),
                     f"{side}_betas": betas, f"{side}_keypoints_3d": keypoints_3d,
                     f"{side}_keypoints_2d": keypoints_2d, f"{side}_box": box})
    meta = {"hand_pose_convention": convention, "left_hand_mirrored": "true" if left_mirrored else "false"}
    return schemas.build_table("hands", cols, metadata=meta)


#: Joints whose image positions the body estimator's weak-perspective camera is fitted to (torso, head, arms).
_CAMERA_FIT_JOINTS = np.array([0, 1, 2, 3, 6, 9, 12, 15, L_SHOULDER, R_SHOULDER, L_ELBOW, R_ELBOW, L_WRIST, R_WRIST])


def _fit_weak_perspective(points: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Least-squares (s, tx, ty) per frame with s*x + tx ~ u, s*y + ty ~ v: points (T, N, 3) m, pixels (T, N, 2)."""
    p_c = points[..., :2] - points[..., :2].mean(axis=1, keepdims=True)
    q_c = pixels - pixels.mean(axis=1, keepdims=True)
    scale = (p_c * q_c).sum(axis=(1, 2)) / (p_c ** 2).sum(axis=(1, 2))
    offset = pixels.mean(axis=1) - scale[:, None] * points[..., :2].mean(axis=1)
    return np.column_stack([scale, offset])


def _body(seq: SyntheticSequence, pose: PosedJoints, body_model, rng_stream, noise: BodyNoise) -> pa.Table:
    n = seq.num_frames
    rng = rng_stream("body")
    segments = seq.segment_ids
    num_segments = int(segments.max()) + 1
    rel = pose.rel_rotmats[:, :22].copy()  # pelvis + body joints 1..21 (local, full pose)

    # The forearm as this estimator sees it: the elbow carries `twist_gain` of the arm's whole pronation (elbow and
    # wrist parts of the truth together), its direction is off by a swing orthogonal to the forearm, and the wrist
    # keeps the true flexion/deviation (its swing) with a twist of its own (noise), not the true wrist twist.
    for elbow, wrist in ((L_ELBOW, L_WRIST), (R_ELBOW, R_WRIST)):
        f = pose.rest_joints[:, wrist] - pose.rest_joints[:, elbow]
        f = f / np.linalg.norm(f, axis=-1, keepdims=True)
        swing_e, twist_e = _swing_twist_scipy(rel[:, elbow], f)
        swing_w, twist_w = _swing_twist_scipy(rel[:, wrist], f)
        tilt = _orthogonal(rng.normal(0.0, 1.0, (num_segments, 3))[segments], f)
        tilt = tilt / np.linalg.norm(tilt, axis=-1, keepdims=True) * np.deg2rad(noise.forearm_direction_bias_deg)
        tilt = tilt + _orthogonal(rng.normal(0.0, np.deg2rad(noise.forearm_direction_deg), (n, 3)), f)
        seen_twist = noise.twist_gain * (twist_e + twist_w)
        rel[:, elbow] = (Rotation.from_matrix(swing_e) * Rotation.from_rotvec(seen_twist[:, None] * f)
                         * Rotation.from_rotvec(tilt)).as_matrix()
        own_twist = rng.normal(0.0, np.deg2rad(noise.wrist_twist_deg), n)
        rel[:, wrist] = (Rotation.from_rotvec(own_twist[:, None] * f) * Rotation.from_matrix(swing_w)).as_matrix()

    deg = np.full(22, noise.joint_deg)
    deg[0] = noise.global_orient_deg
    deg[[L_WRIST, R_WRIST]] = noise.wrist_deg
    rel = _perturb(rel, rng, deg[None, :, None])
    for shoulder in (L_SHOULDER, R_SHOULDER):
        direction = rng.normal(0.0, 1.0, (num_segments, 3))
        bias = direction / np.linalg.norm(direction, axis=1, keepdims=True) * np.deg2rad(noise.shoulder_bias_deg)
        bias_rotmats = rotvec_to_rotmat(torch.from_numpy(bias[segments])).numpy()
        rel[:, shoulder] = _perturb(rel[:, shoulder] @ bias_rotmats, rng, noise.shoulder_deg)
    rotvecs = _rotvecs(rel)

    hands = {}
    for side in ("left", "right"):
        true_stored = getattr(seq, f"{side}_hand_pose")
        hands[side] = noise.hand_gt_weight * true_stored + rng.normal(0.0, np.deg2rad(noise.hand_deg), (n, 45))
    jaw = _rotvecs(_perturb(rotvec_to_rotmat(torch.from_numpy(seq.jaw_pose)).numpy(), rng, noise.jaw_deg))
    betas = (seq.betas + rng.normal(0.0, noise.betas_bias, (num_segments, 10))[segments]
             + rng.normal(0.0, noise.betas_std, (n, 10)))
    expression = seq.expression + rng.normal(0.0, noise.expression_std, (n, 10))
    transl = seq.transl + rng.normal(0.0, 1.0, (n, 3)) * np.array([noise.transl_m, noise.transl_m, noise.depth_m])
    transl[:, 2] += rng.normal(0.0, noise.depth_bias_m, num_segments)[segments]

    params = {"global_orient": rotvecs[:, 0], "body_pose": rotvecs[:, 1:].reshape(n, 63), "jaw_pose": jaw,
              "left_hand_pose": hands["left"], "right_hand_pose": hands["right"], "betas": betas,
              "expression": expression, "transl": transl}
    # The estimator's camera makes ITS joints land on the image of the true joints (as a network trained on
    # image evidence does), with a little error of its own.
    estimated = pose_parameters(body_model, params)
    image = _project(pose.joints[:, _CAMERA_FIT_JOINTS], seq)
    camera = _fit_weak_perspective(estimated.joints[:, _CAMERA_FIT_JOINTS], image)
    camera[:, 0] *= 1.0 + rng.normal(0.0, noise.camera_scale_rel, n)
    camera[:, 1:] += rng.normal(0.0, noise.camera_offset_px, (n, 2))
    return schemas.build_table("body", {
        **_keys(seq), **_image_size(seq), **params, "camera_weak_perspective": camera,
        "camera_focal_px": seq.camera_focal_px, "camera_principal_px": seq.camera_principal_px,
        "body_valid": np.ones(n, bool), "body_score": rng.uniform(0.85, 0.98, n).astype(np.float32),
        # A calibrated estimator: its declared shape uncertainty is the error it draws (bias and noise together).
        "betas_std": np.full(n, np.hypot(noise.betas_bias, noise.betas_std), np.float32)})


def observe(seq: SyntheticSequence, body_model, seed: int = 0, *,
            body_quality: Literal["good", "poor"] | float | BodyNoise = "good", hand_miss_rate: float = 0.05,
            hand_noise: HandNoise = HandNoise(), keypoint_noise: KeypointNoise = KeypointNoise(),
            hand_convention: Literal["flat", "mean_relative"] = "flat", left_hand_mirrored: bool = True,
            faces: bool = False) -> dict[str, pa.Table]:
    """The four estimator tables of `seq`: {"keypoints", "detections", "body", "hands"} -> pa.Table (validated),
    and with `faces` a fifth, "faces" (Face-Mesh-like landmarks, `face_mesh_observation`). Off by default: a
    pipeline given a faces table fits the face in align, which moves every later stage's figures.

    body_model: a kinematics.body_model.BodyModel (its hands_mean, rest joints and tree).
    seed: the observation noise stream (independent of the motion's seed).
    body_quality: "good" / "poor" (BODY_QUALITIES), a factor on the "good" noise levels, or a BodyNoise.
    hand_miss_rate: share of frames in which each hand is missed (bursts of ~hand_noise.miss_burst_frames).
    hand_convention / left_hand_mirrored: the hand estimator's conventions (default WiLoR's: flat, mirrored), which
    the hands table declares in its metadata.
    """
    body_noise = resolve_body_noise(body_quality)
    video_id = seq.video_id

    def rng_stream(*names: object) -> np.random.Generator:
        return rng_for(seed, "observe", video_id, *names)

    pose = pose_ground_truth(seq, body_model)
    missing = {side: _miss_mask(rng_stream("miss", side), seq.num_frames, hand_miss_rate, hand_noise.miss_burst_frames)
               for side in ("left", "right")}
    provenance = {"synthetic": {"seed": seed, "video_id": video_id, "body_quality": str(body_quality)
                                if not isinstance(body_quality, BodyNoise) else asdict(body_quality),
                                "hand_miss_rate": hand_miss_rate, "body_model": body_model.identity}}
    tables = {
        "keypoints": _keypoints(seq, pose, rng_stream, keypoint_noise),
        "detections": _detections(seq, pose, missing, rng_stream, keypoint_noise, hand_noise),
        "body": _body(seq, pose, body_model, rng_stream, body_noise),
        "hands": _hands(seq, pose, body_model, missing, rng_stream, hand_noise, hand_convention, left_hand_mirrored),
    }
    if faces:
        tables["faces"] = _faces_table(seq, face_mesh_observation(seq, pose, body_model, rng_stream("faces")))
    return {name: schemas.with_provenance(table, provenance) for name, table in tables.items()}


# ---------------------------------------------------------------------------------------------------------------
# Face Mesh
# ---------------------------------------------------------------------------------------------------------------

#: Face Mesh jitter per coordinate, as a fraction of the face width (FACE_WIDTH_M at the head's depth), here and in
#: the synthetic face backend: ~0.3 px for the synthetic signers' ~70 px faces; a modelling choice, not fitted to
#: any clip.
FACE_NOISE_REL = 0.004
#: The face width (m) the jitter scales with: the canonical face's contour width (kinematics.face_landmarks).
FACE_WIDTH_M = 0.14
#: Face Mesh points of the face oval that no iBUG landmark gives (kinematics.face_landmarks.IBUG68_FROM_MEDIAPIPE):
#: the forehead arc from the left contour top (iBUG 16, MediaPipe 356) over the forehead top (10) to the right
#: one (iBUG 0, MediaPipe 127), in that order, and the chin points between two iBUG contour points.
OVAL_FOREHEAD_ARC = (389, 251, 284, 332, 297, 338, 10, 109, 67, 103, 54, 21, 162)
OVAL_CHIN_MIDPOINTS = {378: (379, 400), 377: (400, 152), 148: (152, 176), 149: (176, 150)}
#: How far above the brows' midpoint the forehead top sits, in multiples of the brows-to-nose-tip vector: the
#: canonical face's hairline point 10 lies about 0.6 of that distance above its brows.
FOREHEAD_RISE = 0.6


def ibug_to_face_mesh(ibug: np.ndarray) -> np.ndarray:
    """(N, 68, D) iBUG points -> (N, 478, D) Face Mesh layout with `mediapipe_to_ibug68(out) == ibug`; NaN elsewhere
    (a point shared by two iBUG landmarks is set so that both means come out right)."""
    from tamaththul3d.kinematics.face_landmarks import IBUG68_PAIRS

    out = np.full((ibug.shape[0], FACE_MESH_POINTS, ibug.shape[-1]), np.nan)
    for i, (a, b) in enumerate(IBUG68_PAIRS):
        if a == b:
            out[:, a] = ibug[:, i]
    for i, (a, b) in enumerate(IBUG68_PAIRS):  # pairs: fill the free point so that the mean is the iBUG point
        if a == b:
            continue
        if np.isnan(out[0, a, 0]) and np.isnan(out[0, b, 0]):
            out[:, a] = out[:, b] = ibug[:, i]
        elif np.isnan(out[0, a, 0]):
            out[:, a] = 2 * ibug[:, i] - out[:, b]
        elif np.isnan(out[0, b, 0]):
            out[:, b] = 2 * ibug[:, i] - out[:, a]
    return out


def _forehead_arc(local: np.ndarray) -> np.ndarray:
    """(N, 13, 3) head-frame points of OVAL_FOREHEAD_ARC from the 68 iBUG points `local` (N, 68, 3): a half
    ellipse from iBUG 16 over the forehead top (the brows' midpoint raised by FOREHEAD_RISE x brows - nose tip)
    to iBUG 0, at evenly spaced angles."""
    left, right = local[:, 16], local[:, 0]
    centre = 0.5 * (left + right)
    brows = local[:, 17:27].mean(1)
    top = brows + FOREHEAD_RISE * (brows - local[:, 30])
    angle = np.pi * np.arange(1, len(OVAL_FOREHEAD_ARC) + 1) / (len(OVAL_FOREHEAD_ARC) + 1)
    return (centre[:, None] + np.cos(angle)[None, :, None] * (left - centre)[:, None]
            + np.sin(angle)[None, :, None] * (top - centre)[:, None])


def face_mesh_observation(seq: SyntheticSequence, pose: PosedJoints, body_model,
                          rng: np.random.Generator) -> np.ndarray:
    """(T, 478, 3) Face-Mesh-like landmarks of the ground truth's face, px (face_landmarks_3d's layout).

    The body model's 68 iBUG landmarks (`kinematics.face_fit`: the truth's betas, expression, jaw and the head's
    posed rotation and position; contour by the head's yaw), projected with the nominal PERSPECTIVE camera as
    the other observations are, depth as MediaPipe gives it (focal / head depth x (z - z_head), px), plus
    Gaussian jitter of FACE_NOISE_REL x the face width. They fill the 478-point layout at the points the iBUG
    correspondence reads (`ibug_to_face_mesh`), the face oval is closed
    (OVAL_FOREHEAD_ARC, OVAL_CHIN_MIDPOINTS: the contact tests read the whole oval), the iris centres sit at
    the eye-corner midpoints (gaze straight ahead); every other point is NaN. Every frame has a face."""
    from tamaththul3d.kinematics.face_fit import contour_view, face_landmarks_local, face_model_from_body_model

    t = lambda a: torch.as_tensor(np.asarray(a, np.float64))  # noqa: E731
    head_rot, head_pos = pose.glob_rotmats[:, HEAD], pose.joints[:, HEAD]
    fm = face_model_from_body_model(body_model)
    # The contour is the silhouette seen along the head's viewing ray.
    ray = viewing_ray_rotmats(t(_project(head_pos[:, None], seq)[:, 0]), t(seq.camera_focal_px),
                              t(seq.camera_principal_px))
    local = face_landmarks_local(fm, t(seq.betas), t(seq.expression), rotvec_to_rotmat(t(seq.jaw_pose)),
                                 contour_view(ray.transpose(-1, -2) @ t(head_rot))).numpy()      # (T, 68, 3)
    local = np.concatenate([local, _forehead_arc(local)], 1)
    world = np.einsum("tij,tlj->tli", head_rot, local) + head_pos[:, None]                     # (T, 81, 3) camera
    scale = seq.camera_focal_px.mean(-1) / head_pos[:, 2]                                      # (T,) px per m
    px = np.concatenate([_project(world, seq), (scale[:, None] * (world[..., 2] - head_pos[:, None, 2]))[..., None]],
                        -1)
    px += rng.normal(0.0, 1.0, px.shape) * (FACE_NOISE_REL * FACE_WIDTH_M * scale)[:, None, None]
    mesh = ibug_to_face_mesh(px[:, :68])
    mesh[:, list(OVAL_FOREHEAD_ARC)] = px[:, 68:]
    for point, (a, b) in OVAL_CHIN_MIDPOINTS.items():
        mesh[:, point] = 0.5 * (mesh[:, a] + mesh[:, b])
    for iris, corners in ((468, (36, 39)), (473, (42, 45))):
        mesh[:, iris] = px[:, list(corners)].mean(axis=1)
    return mesh


def _faces_table(seq: SyntheticSequence, landmarks_3d: np.ndarray) -> pa.Table:
    """The `faces` table of Face Mesh landmarks (T, 478, 3) px, every frame found: as the face operator writes it
    (operators/face.py: score 1 where found, as MediaPipe's legacy Face Mesh gives none; the box of the 468 mesh
    points), but the non-manual features NaN (the face operator computes them; no synthetic test reads them)."""
    from tamaththul3d.schemas.faces import nmm_fields

    n = seq.num_frames
    box = np.concatenate([np.nanmin(landmarks_3d[:, :468, :2], 1), np.nanmax(landmarks_3d[:, :468, :2], 1)], -1)
    nmm = {}
    for f in nmm_fields():
        size = f.type.list_size if pa.types.is_fixed_size_list(f.type) else None
        nmm[f.name] = np.full((n, size) if size else n, np.nan, np.float32)
    return schemas.build_table("faces", {
        **_keys(seq), **_image_size(seq), "face_detected": np.ones(n, bool), "face_score": np.ones(n, np.float32),
        "face_landmarks_2d": landmarks_3d[..., :2].astype(np.float32),
        "face_landmarks_3d": landmarks_3d.astype(np.float32), "face_box": box.astype(np.float32), **nmm})


# ---------------------------------------------------------------------------------------------------------------
# Ground truth as a table
# ---------------------------------------------------------------------------------------------------------------

#: Rest-pose forearm directions (elbow -> wrist) when no body model is given: SMPL-X's arms lie along +-x.
_NOMINAL_FOREARM_AXES = {"left": np.array([1.0, 0.0, 0.0]), "right": np.array([-1.0, 0.0, 0.0])}


def ground_truth_table(seq: SyntheticSequence, body_model=None) -> pa.Table:
    """The ground truth of `seq` as a `smoothed` table (validated): the parameters themselves, hand sources
    "hand_estimator", scores 1, smoothing weight 1, no reprojection errors (null).

    The wrist-twist quality columns are the twist of each wrist's local rotation about the rest forearm axis:
    from `body_model`'s rest joints for the sequence's betas when given, else the nominal +-x axes.
    """
    n = seq.num_frames
    twists = {}
    for side, elbow, wrist in (("left", L_ELBOW, L_WRIST), ("right", R_ELBOW, R_WRIST)):
        local = rotvec_to_rotmat(torch.from_numpy(seq.body_pose[:, 3 * (wrist - 1):3 * wrist]))
        if body_model is not None:
            rest = body_model.rest_joints(torch.from_numpy(seq.betas))
            axis = rest[:, wrist] - rest[:, elbow]
        else:
            axis = torch.from_numpy(np.tile(_NOMINAL_FOREARM_AXES[side], (n, 1)))
        twists[side] = twist_angle(local, axis).numpy()
    ones = np.ones(n, np.float32)
    return schemas.build_table("smoothed", {
        **_keys(seq), **_image_size(seq),
        **{k: getattr(seq, k) for k in ("global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "jaw_pose",
                                        "betas", "expression", "transl", "camera_weak_perspective",
                                        "camera_focal_px", "camera_principal_px")},
        "left_hand_source": ["hand_estimator"] * n, "right_hand_source": ["hand_estimator"] * n,
        "body_valid": np.ones(n, bool), "body_score": ones, "left_hand_score": ones, "right_hand_score": ones,
        "left_wrist_twist_rad": twists["left"].astype(np.float32),
        "right_wrist_twist_rad": twists["right"].astype(np.float32),
        "lower_body_observed": np.ones(n, bool),
        "reproj_error_initial_px": pa.nulls(n, pa.float32()), "reproj_error_px": pa.nulls(n, pa.float32()),
        "segment_id": seq.segment_ids.astype(np.int32), "smoothing_weight": ones,
        **_ground_truth_face(n)})


def _ground_truth_face(n: int) -> dict:
    """Face columns of a ground-truth table: the face is the sequence's own (valid, no eye rotation, no
    landmark features, no fit error)."""
    from tamaththul3d.schemas.faces import neutral_face_columns
    cols = neutral_face_columns(n, "face_operator")
    cols.update(face_valid=np.ones(n, bool), face_score=np.ones(n, np.float32))
    return cols
