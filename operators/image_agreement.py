"""Image agreement of the avatar: how far the final SMPL-X joints, projected with the table's own camera,
land from the pipeline's OWN 2D detections.

For any stage table that carries SMPL-X parameters and a camera (body, aligned, refined, smoothed, release):
- arms: the shoulders and elbows (SMPL-X 16..19) against MediaPipe Pose landmarks 11..14 (the subject's own
  sides), over keypoints with confidence >= `min_conf` (0.5: MediaPipe's own "visible" threshold) that lie inside
  the frame (`in_image_only`, default; MediaPipe's guesses for joints the frame cuts off are not detections,
  operators/keypoints.py); the wrists (20, 21) against the hand estimator's wrist landmark where it found that
  hand (the more repeatable of the two detections of the wrist), against the pose wrist (15, 16; same rules) only
  where it did not; in px and as a share of the frame's signer box height (detections `person_box`), so that
  figures compare across resolutions and distances. `arm_pose_px` / `arm_pose_share` keep all three joints
  against the pose keypoints;
- hands: the wrist and the 15 finger joints of each hand (SMPL-X wrist + MANO order) against the hand
  estimator's 21 2D landmarks (hands table `*_keypoints_2d`, MediaPipe order, mapped by
  `hand_ik.MANO_FROM_MEDIAPIPE`), over frames whose final hand came from the hand estimator
  (`*_hand_source == "hand_estimator"`), in px and in HAND SIZES (the detection's 2D wrist -> middle-knuckle
  length, landmarks 0 -> 9: a figure that does not depend on how close the hand is to the camera);
- hand articulation: the same hand error after a 2D similarity Procrustes (rotation, uniform scale, translation)
  of the projected hand onto the landmarks, in hand sizes: what is left when placement, in-plane rotation and
  scale are factored out (the handshape).

Projection (`project_points`): the run's camera (config `body.camera`, operators/fit/camera.py) of camera-frame points
with `transl` applied: `weak_perspective` u = s x + tx, v = s y + ty with `camera_weak_perspective` (s, tx, ty), or
`perspective` u = fx x / z + cx, v = fy y / z + cy with `camera_focal_px` and `camera_principal_px`.

Smoothing bound (`smoothing_bound`): the smoother may move a joint group away from the clip's own detections by
what their noise explains: smooth <= max(refine + `SMOOTH_NOISE_FACTOR` sigma, `SMOOTH_RATIO` refine +
`SMOOTH_SLACK_PX`), sigma the clip's white-noise estimate of that group's detections per coordinate in px
(`detection_noise_px`: `fit.noise.third_difference_noise` of the pose keypoints, `fit.noise.hand_landmark_noise` of the
hand landmarks as the finger pass measures them).

Everything is vectorised over frames; joints come from the project's joints-only FK (`BodyModel.joints_forward`),
which equals the first 55 joints of smplx's forward.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import pyarrow as pa
import torch

from tamaththul3d import schemas
from tamaththul3d.kinematics.skeleton import L_ELBOW, L_SHOULDER, L_WRIST, R_ELBOW, R_SHOULDER, R_WRIST

from .fit.camera import project, table_camera
from .fit.indices import HAND_JOINTS, HAND_SIZE_LANDMARKS, MANO_FROM_MEDIAPIPE, SIDES
from .fit.noise import MIN_NOISE_WINDOWS, hand_landmark_noise, third_difference_noise
from .fit.temporal import sampling_times
from .keypoints import landmarks_in_image, table_landmarks_in_image

#: SMPL-X arm joints and their MediaPipe Pose landmarks, per side: (shoulder, elbow, wrist).
ARM_JOINTS = {"left": (L_SHOULDER, L_ELBOW, L_WRIST), "right": (R_SHOULDER, R_ELBOW, R_WRIST)}
ARM_LANDMARKS = {"left": (11, 13, 15), "right": (12, 14, 16)}
ARM_NAMES = ("shoulder", "elbow", "wrist")
#: Pose keypoints below this confidence are not judged (MediaPipe's visibility threshold for "seen").
MIN_KEYPOINT_CONF = 0.5
#: The smoothing bound (module docstring): noise factor on sigma, ratio on the refined error, and slack px.
SMOOTH_NOISE_FACTOR = 1.25
SMOOTH_RATIO = 1.1
SMOOTH_SLACK_PX = 1.0
#: Joint groups of the smoothing bound, each the arm joint index into ARM_NAMES, or "hand" (the 16 hand joints).
BOUND_GROUPS = ("shoulder", "elbow", "wrist", "hand")
#: Swivel angles `best_elbow_on_circle_px` tries at each of its two steps (coarse, then around the best).
ELBOW_CIRCLE_SAMPLES = 360

_PARAMS = ("global_orient", "body_pose", "jaw_pose", "left_hand_pose", "right_hand_pose", "betas", "expression",
           "transl")


def _table_params(table: pa.Table) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(schemas.column_to_numpy(table, k, np.float64).reshape(table.num_rows, -1))
            for k in _PARAMS}


def table_rotmats(table: pa.Table, body_model: Any) -> torch.Tensor:
    """(N, 55, 3, 3) float64: the local rotations of a table's full SMPL-X pose (hands_mean included)."""
    p = _table_params(table)
    return body_model.full_pose_rotmats(p["global_orient"], p["body_pose"], p["jaw_pose"], p["left_hand_pose"],
                                        p["right_hand_pose"])


def table_joints(table: pa.Table, body_model: Any) -> np.ndarray:
    """(N, 55, 3) float64 metres, camera frame (transl applied): joints-only FK of a table's SMPL-X parameters.

    Shape is taken with the expression as smplx does (`rest_joints(betas, expression)`).
    """
    p = _table_params(table)
    _, joints = body_model.joints_forward(table_rotmats(table, body_model),
                                          body_model.rest_joints(p["betas"], p["expression"]), p["transl"])
    return joints.numpy()


def project_points(points: np.ndarray, table: pa.Table, camera: str = "weak_perspective") -> np.ndarray:
    """(N, J, 2) px: camera-frame points (N, J, 3) metres projected with each row's camera (module docstring);
    camera: the run's model (config body.camera; operators/fit/camera.py)."""
    weak, focal, principal = (torch.from_numpy(a) for a in table_camera(table))
    return project(torch.from_numpy(np.asarray(points, np.float64)), weak, focal, principal, camera).numpy()


def judged_keypoints(keypoints: pa.Table, min_conf: float = MIN_KEYPOINT_CONF, in_image_only: bool = True
                     ) -> np.ndarray:
    """(N, 33, 2) px: the pose keypoints the image agreement judges the avatar against, NaN elsewhere: confidence
    >= min_conf and (in_image_only) inside the frame (`keypoints.table_landmarks_in_image`)."""
    kp = schemas.column_to_numpy(keypoints, "keypoints_2d", np.float64)
    seen = schemas.column_to_numpy(keypoints, "keypoints_conf", np.float64) >= min_conf
    if in_image_only:
        seen &= table_landmarks_in_image(keypoints)
    return np.where(seen[..., None], kp, np.nan)


def reach_deficit_m(anchors_m: np.ndarray, lengths_m: np.ndarray, targets_px: np.ndarray, table: pa.Table,
                    camera: str = "weak_perspective") -> np.ndarray:
    """(N,) m: how far a bone hanging from a joint falls short of a 2D target's viewing ray: the joint's distance
    from the ray minus the bone's length. <= 0 where some point of the ray is within the bone's reach (a rotation of
    the bone alone can put its far end on the target); > 0 where no rotation can, because the bone is too short or
    its joint sits too far from the ray (its depth, the camera). NaN where the target is not finite.

    anchors_m (N, 3) m, camera frame (transl applied): the bone's proximal joint; lengths_m (N,) m: the bone's length;
    targets_px (N, 2) px: the detection of its distal joint; table: the rows' cameras (`table_camera`); camera: the
    run's model. Perspective: the ray from the camera centre through the pixel, direction ((u - cx) / fx,
    (v - cy) / fy, 1), only in front of the camera; weak perspective: the line along the optical axis through
    ((u - tx) / s, (v - ty) / s)."""
    anchors = np.asarray(anchors_m, np.float64)
    targets = np.asarray(targets_px, np.float64)
    weak, focal, principal = table_camera(table)
    if camera == "weak_perspective":
        foot = (targets - weak[:, 1:]) / weak[:, :1]                                    # (N, 2) m in the x-y plane
        distance = np.linalg.norm(anchors[:, :2] - foot, axis=-1)
    elif camera == "perspective":
        ray = np.concatenate(((targets - principal) / focal, np.ones((len(targets), 1))), axis=-1)
        ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
        along = np.maximum((anchors * ray).sum(-1), 0.0)                               # the ray starts at the camera
        distance = np.linalg.norm(anchors - along[:, None] * ray, axis=-1)
    else:
        raise ValueError(f"unknown camera model {camera!r}; choose 'weak_perspective' or 'perspective'")
    return np.where(np.isfinite(targets).all(-1), distance - np.asarray(lengths_m, np.float64), np.nan)


def elbow_reach_deficit_m(table: pa.Table, keypoints: pa.Table, joints: np.ndarray, camera: str = "weak_perspective",
                          min_conf: float = MIN_KEYPOINT_CONF, in_image_only: bool = True
                          ) -> tuple[np.ndarray, np.ndarray]:
    """(deficit (N, 2) m, upper_arm (N, 2) m), (left, right): `reach_deficit_m` of each upper arm, from the table's
    shoulder joint, to the pose keypoints' elbow, judged as `image_agreement` judges it (confidence >= min_conf,
    inside the frame unless in_image_only is False; NaN elsewhere), and the upper arm's length. > 0: no rotation of
    that upper arm puts the elbow on its keypoint, only another shoulder position or depth, or another arm length.

    joints: (N, 55, 3) m, the table's `table_joints`; keypoints: the pose table of the same frames."""
    kp = judged_keypoints(keypoints, min_conf, in_image_only)
    deficit, upper_arm = np.full((len(kp), 2), np.nan), np.full((len(kp), 2), np.nan)
    for k, side in enumerate(SIDES):
        shoulder, elbow, _ = ARM_JOINTS[side]
        upper_arm[:, k] = np.linalg.norm(joints[:, elbow] - joints[:, shoulder], axis=-1)
        deficit[:, k] = reach_deficit_m(joints[:, shoulder], upper_arm[:, k], kp[:, ARM_LANDMARKS[side][1]], table,
                                        camera)
    return deficit, upper_arm


def elbow_circle_best_px(table: pa.Table, keypoints: pa.Table, joints: np.ndarray, camera: str = "weak_perspective",
                         min_conf: float = MIN_KEYPOINT_CONF, in_image_only: bool = True) -> np.ndarray:
    """(N, 2) px, (left, right): `best_elbow_on_circle_px` of each arm of the table to the pose keypoints' elbow,
    judged as `image_agreement` judges it (NaN elsewhere): the least elbow error the avatar's bone lengths allow with
    its shoulder and wrist where they are. joints: (N, 55, 3) m, the table's `table_joints`; keypoints: the pose
    table of the same frames."""
    kp = judged_keypoints(keypoints, min_conf, in_image_only)
    best = np.full((len(kp), 2), np.nan)
    for k, side in enumerate(SIDES):
        shoulder, elbow, wrist = (joints[:, j] for j in ARM_JOINTS[side])
        best[:, k] = best_elbow_on_circle_px(shoulder, np.linalg.norm(elbow - shoulder, axis=-1), wrist,
                                             np.linalg.norm(wrist - elbow, axis=-1), kp[:, ARM_LANDMARKS[side][1]],
                                             table, camera)
    return best


def elbow_circle_m(shoulder_m: np.ndarray, upper_arm_m: np.ndarray, wrist_m: np.ndarray, forearm_m: np.ndarray,
                   swivel_rad: np.ndarray) -> np.ndarray:
    """(N, A, 3) m: elbows that keep both bones' lengths with the shoulder and the wrist where they are.

    They form a circle about the shoulder -> wrist axis (the swivel of a two-bone chain); swivel_rad (A,) or (N, A)
    picks points of it by angle about the axis, from a direction across it that depends only on the axis (so only
    differences of angle mean something). Where the wrist is beyond the arm's reach, or nearer the shoulder than
    the bones allow, no elbow keeps both lengths; the circle then shrinks to one point that keeps the upper arm's:
    on the axis, towards the wrist (out of reach) or the side the forearm's sphere lies nearer (too near). NaN
    where the shoulder and the wrist coincide.

    shoulder_m, wrist_m: (N, 3) m, camera frame (transl applied); upper_arm_m, forearm_m: (N,) m, the bone lengths."""
    shoulder, wrist = np.asarray(shoulder_m, np.float64), np.asarray(wrist_m, np.float64)
    upper, fore = np.asarray(upper_arm_m, np.float64), np.asarray(forearm_m, np.float64)
    axis = wrist - shoulder
    span = np.linalg.norm(axis, axis=-1)
    span = np.where(span > 0.0, span, np.nan)
    axis = axis / span[:, None]
    # The circle's centre along the axis; beyond +-upper where the spheres about the two joints do not meet.
    along = np.clip((upper ** 2 - fore ** 2 + span ** 2) / (2.0 * span), -upper, upper)
    radius = np.sqrt(np.clip(upper ** 2 - along ** 2, 0.0, None))
    # Two unit vectors across the axis: its cross with whichever camera axis is least parallel to it, and a third.
    helper = np.eye(3)[np.argmin(np.abs(np.nan_to_num(axis)), axis=-1)]
    across_1 = np.cross(axis, helper)
    across_1 /= np.linalg.norm(across_1, axis=-1, keepdims=True)
    across_2 = np.cross(axis, across_1)
    angle = np.broadcast_to(np.asarray(swivel_rad, np.float64), (len(shoulder), np.shape(swivel_rad)[-1]))
    offset = np.cos(angle)[..., None] * across_1[:, None] + np.sin(angle)[..., None] * across_2[:, None]
    return (shoulder + along[:, None] * axis)[:, None] + radius[:, None, None] * offset


def best_elbow_on_circle_px(shoulder_m: np.ndarray, upper_arm_m: np.ndarray, wrist_m: np.ndarray,
                            forearm_m: np.ndarray, targets_px: np.ndarray, table: pa.Table,
                            camera: str = "weak_perspective") -> np.ndarray:
    """(N,) px: how close to a 2D elbow detection any elbow of `elbow_circle_m` comes in the image: the least elbow
    error an arm of these bone lengths can have with its shoulder and wrist where they are. Where it equals the
    avatar's own elbow error, the fit's elbow is already the best these three allow, and only another shoulder,
    wrist or bone length can bring it nearer. NaN where the target is not finite.

    targets_px: (N, 2) px; table: the rows' cameras (`table_camera`); camera: the run's model; other arguments as
    `elbow_circle_m`. The swivel is searched on ELBOW_CIRCLE_SAMPLES equal angles, then on as many again within one
    step each side of the best (the angle found to within 2 pi / ELBOW_CIRCLE_SAMPLES^2 rad)."""
    weak, focal, principal = (torch.from_numpy(a) for a in table_camera(table))
    targets = np.asarray(targets_px, np.float64)

    def distances(angles: np.ndarray) -> np.ndarray:
        circle = elbow_circle_m(shoulder_m, upper_arm_m, wrist_m, forearm_m, angles)
        uv = project(torch.from_numpy(circle), weak, focal, principal, camera).numpy()
        d = np.linalg.norm(uv - targets[:, None], axis=-1)
        return np.where(np.isfinite(d), d, np.inf)

    step = 2.0 * math.pi / ELBOW_CIRCLE_SAMPLES
    coarse = np.arange(ELBOW_CIRCLE_SAMPLES) * step
    best_angle = coarse[np.argmin(distances(coarse), axis=-1)]
    fine = best_angle[:, None] + np.linspace(-step, step, ELBOW_CIRCLE_SAMPLES + 1)
    least = distances(fine).min(axis=-1)
    return np.where(np.isfinite(targets).all(-1) & np.isfinite(least), least, np.nan)


def reach_summary(deficit_m: np.ndarray, upper_arm_m: np.ndarray, errors: Mapping[str, np.ndarray],
                  scale: float = 1.0) -> dict[str, Any]:
    """One side's reach figures: the frames with a finite deficit, those out of reach (deficit > 0), the deficits
    there (mm and % of the upper arm, median and 90th percentile), and each error's mean over the out-of-reach
    frames and over the reachable ones, times `scale` (e.g. 100 / a reference length for a percentage).

    deficit_m, upper_arm_m: (N,) m (`elbow_reach_deficit_m`, one side); errors: name -> (N,) per-frame errors of
    the elbow (NaN where not judged)."""
    judged = np.isfinite(deficit_m)
    short = judged & (deficit_m > 0)

    def percentiles(values: np.ndarray) -> list[float] | None:
        return [round(float(v), 1) for v in np.percentile(values, [50, 90])] if values.size else None

    def mean(values: np.ndarray, frames: np.ndarray) -> float | None:
        return _round(_scale(_mean(np.where(frames, values, np.nan)), scale), 3)

    return {"frames": int(judged.sum()), "short_frames": int(short.sum()),
            "deficit_mm_p50_p90": percentiles(1000.0 * deficit_m[short]),
            "deficit_upper_arm_percent_p50_p90": percentiles(100.0 * deficit_m[short] / upper_arm_m[short]),
            **{name: {"short": mean(values, short), "reachable": mean(values, judged & ~short)}
               for name, values in errors.items()}}


def procrustes_2d(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Similarity-aligned src (..., K, 2): s R src + t minimising |. - dst|^2 (R a proper 2D rotation).

    src, dst: (..., K, 2) finite. Closed form: with centred points, the optimal rotation angle is
    atan2(sum(a x b), sum(a . b)) and s = (sum a.b cos + sum a x b sin) / sum |a|^2 (2D Umeyama).
    """
    a = src - src.mean(-2, keepdims=True)
    b = dst - dst.mean(-2, keepdims=True)
    dot = (a * b).sum((-1, -2))
    cross = (a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]).sum(-1)
    angle = np.arctan2(cross, dot)
    c, s = np.cos(angle), np.sin(angle)
    scale = (dot * c + cross * s) / np.maximum((a * a).sum((-1, -2)), 1e-12)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)           # (..., 2, 2)
    return scale[..., None, None] * np.einsum("...ij,...kj->...ki", rot, a) + dst.mean(-2, keepdims=True)


@dataclass
class Agreement:
    """Per-frame image agreement of one table (N frames). NaN where not judged.

    arm_px: (N, 2, 3) px, (left, right) x (shoulder, elbow, wrist), the wrist against the hand landmark where the
    hand was found; arm_share: the same / signer box height; arm_pose_px, arm_pose_share: the same with the wrist
    against the pose keypoint; wrist_on_hand: (N, 2) bool, the wrist was scored against the hand landmark;
    hand_px, hand_sizes, hand_pa_sizes: (N, 2) mean over the 16 hand joints (px; hand sizes; after 2D Procrustes,
    hand sizes); hand_size_px: (N, 2) the detection's hand size; hand_used: (N, 2) bool, the hand was judged.
    """
    arm_px: np.ndarray
    arm_share: np.ndarray
    hand_px: np.ndarray
    hand_sizes: np.ndarray
    hand_pa_sizes: np.ndarray
    hand_size_px: np.ndarray
    hand_used: np.ndarray
    arm_pose_px: np.ndarray
    arm_pose_share: np.ndarray
    wrist_on_hand: np.ndarray


def signer_box_height_px(detections: pa.Table) -> np.ndarray:
    """(N,) px: the height of each frame's signer box (detections `person_box`), the unit of the arm figures' share;
    NaN where the frame has no box."""
    box = schemas.column_to_numpy(detections, "person_box", np.float64)
    height = box[:, 3] - box[:, 1]
    return np.where(np.isfinite(height) & (height > 0), height, np.nan)


def image_agreement(table: pa.Table, keypoints: pa.Table, hands: pa.Table, detections: pa.Table, body_model: Any,
                    min_conf: float = MIN_KEYPOINT_CONF, joints: np.ndarray | None = None,
                    camera: str = "weak_perspective", in_image_only: bool = True) -> Agreement:
    """Per-frame image agreement of a stage table with the run's own 2D detections (module docstring).

    All four tables hold the same frames in the same order. joints: precomputed `table_joints` (optional).
    camera: the run's camera model (config body.camera). in_image_only: arm keypoints outside the frame are not
    scored (False: they are, as they were before this option; benchmarks/realvideo.py prints both).
    """
    n = table.num_rows
    if joints is None:
        joints = table_joints(table, body_model)
    uv = project_points(joints, table, camera)                                            # (N, 55, 2)
    kp = judged_keypoints(keypoints, min_conf, in_image_only)
    height = signer_box_height_px(detections)
    width, image_height = keypoints.column("image_width").to_numpy(), keypoints.column("image_height").to_numpy()
    arm_pose_px = np.full((n, 2, 3), np.nan)
    for k, side in enumerate(SIDES):
        arm_pose_px[:, k] = np.linalg.norm(uv[:, list(ARM_JOINTS[side])] - kp[:, list(ARM_LANDMARKS[side])], axis=-1)
    arm_px = arm_pose_px.copy()
    wrist_on_hand = np.zeros((n, 2), bool)
    for k, side in enumerate(SIDES):
        wrist_2d = schemas.column_to_numpy(hands, f"{side}_keypoints_2d", np.float64)[:, 0]     # (N, 2)
        found = hands.column(f"{side}_present").to_numpy(zero_copy_only=False).astype(bool)
        found &= np.isfinite(wrist_2d).all(-1)
        if in_image_only:
            found &= landmarks_in_image(wrist_2d[:, None], width, image_height)[:, 0]
        d = np.linalg.norm(uv[:, ARM_JOINTS[side][2]] - wrist_2d, axis=-1)
        arm_px[:, k, 2] = np.where(found, d, arm_pose_px[:, k, 2])
        wrist_on_hand[:, k] = found
    arm_share = arm_px / height[:, None, None]

    hand_px = np.full((n, 2), np.nan)
    hand_sizes = np.full((n, 2), np.nan)
    hand_pa = np.full((n, 2), np.nan)
    size_px = np.full((n, 2), np.nan)
    used = np.zeros((n, 2), bool)
    for k, side in enumerate(SIDES):
        lm2d = schemas.column_to_numpy(hands, f"{side}_keypoints_2d", np.float64)     # (N, 21, 2)
        size = np.linalg.norm(lm2d[:, HAND_SIZE_LANDMARKS[1]] - lm2d[:, HAND_SIZE_LANDMARKS[0]], axis=-1)
        source = np.asarray(table.column(f"{side}_hand_source").to_pylist()) if f"{side}_hand_source" in \
            table.schema.names else np.full(n, "hand_estimator")
        target = lm2d[:, list(MANO_FROM_MEDIAPIPE)]                                   # (N, 16, 2)
        ok = (source == "hand_estimator") & np.isfinite(target).all((-1, -2)) & (size > 1e-6)
        used[:, k] = ok
        size_px[:, k] = np.where(ok, size, np.nan)
        if not ok.any():
            continue
        pred = uv[ok][:, list(HAND_JOINTS[side])]
        err = np.linalg.norm(pred - target[ok], axis=-1).mean(-1)
        hand_px[ok, k] = err
        hand_sizes[ok, k] = err / size[ok]
        aligned = procrustes_2d(pred, target[ok])
        hand_pa[ok, k] = np.linalg.norm(aligned - target[ok], axis=-1).mean(-1) / size[ok]
    return Agreement(arm_px, arm_share, hand_px, hand_sizes, hand_pa, size_px, used, arm_pose_px,
                     arm_pose_px / height[:, None, None], wrist_on_hand)


def _mean(values: np.ndarray) -> float | None:
    v = values[np.isfinite(values)]
    return float(v.mean()) if v.size else None


def _arm_summary(px: np.ndarray, share: np.ndarray) -> tuple[dict[str, Any], float | None]:
    """({joint: {px, box_percent}}, the worst joint's box_percent) of one side's (N, 3) px and box shares."""
    arm = {name: {"px": _round(_mean(px[:, j])), "box_percent": _round(_scale(_mean(share[:, j]), 100.0))}
           for j, name in enumerate(ARM_NAMES)}
    shares = [a["box_percent"] for a in arm.values() if a["box_percent"] is not None]
    return arm, (max(shares) if shares else None)


def summarise(agreement: Agreement) -> dict[str, Any]:
    """Means over frames, per side: arm joints (px and % of the signer box height, per joint and the worst joint's
    mean; the wrist against the hand landmark where the hand was found, `wrist_on_hand_frames` of them; `arm_pose`
    and `arm_pose_worst_box_percent`: every joint against the pose keypoints), hands (px, hand sizes,
    Procrustes-aligned hand sizes, mean hand size px, frames judged)."""
    out: dict[str, Any] = {}
    for k, side in enumerate(SIDES):
        arm, worst = _arm_summary(agreement.arm_px[:, k], agreement.arm_share[:, k])
        arm_pose, worst_pose = _arm_summary(agreement.arm_pose_px[:, k], agreement.arm_pose_share[:, k])
        out[side] = {
            "arm": arm,
            "arm_worst_box_percent": worst,
            "wrist_on_hand_frames": int(agreement.wrist_on_hand[:, k].sum()),
            "arm_pose": arm_pose,
            "arm_pose_worst_box_percent": worst_pose,
            "hand_px": _round(_mean(agreement.hand_px[:, k])),
            "hand_sizes": _round(_mean(agreement.hand_sizes[:, k])),
            "hand_procrustes_sizes": _round(_mean(agreement.hand_pa_sizes[:, k])),
            "hand_size_px": _round(_mean(agreement.hand_size_px[:, k])),
            "hand_frames": int(agreement.hand_used[:, k].sum()),
        }
    return out


def _scale(v: float | None, f: float) -> float | None:
    return None if v is None else v * f


def _round(v: float | None, digits: int = 4) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), digits)


def quality_columns(agreement: Agreement) -> dict[str, float | None]:
    """The per-video, per-side image-agreement fields of the video_quality table (schemas.video_quality)."""
    out: dict[str, float | None] = {}
    for k, side in enumerate(SIDES):
        worst = [_mean(agreement.arm_share[:, k, j]) for j in range(3)]
        worst = [w for w in worst if w is not None]
        out[f"{side}_arm_image_error_px"] = _mean(agreement.arm_px[:, k])
        out[f"{side}_arm_image_error_box_share"] = max(worst) if worst else None
        out[f"{side}_hand_image_error_px"] = _mean(agreement.hand_px[:, k])
        out[f"{side}_hand_image_error_hand_sizes"] = _mean(agreement.hand_sizes[:, k])
        out[f"{side}_hand_articulation_error_hand_sizes"] = _mean(agreement.hand_pa_sizes[:, k])
    return out


def detection_noise_px(keypoints: pa.Table, hands: pa.Table, min_conf: float = MIN_KEYPOINT_CONF,
                       ) -> dict[str, dict[str, float | None]]:
    """Per side and joint group (`BOUND_GROUPS`): the clip's white-noise estimate of the detections that group is
    scored against, px per coordinate (None with fewer than smooth.MIN_NOISE_WINDOWS windows).

    One video's tables (same frames, same order). Shoulders and elbows: `fit.noise.third_difference_noise` of the
    pose keypoints over frames where they are seen (confidence >= min_conf, inside the frame); the wrist: of the
    hand estimator's wrist landmark over the frames it found the hand, the pose wrist's where that has too few
    windows (the targets `image_agreement` scores the wrist against); the hand: `fit.noise.hand_landmark_noise` (the
    finger pass's estimate, in hand sizes) times the clip's median hand size. Differences are taken at the frames'
    times (`fit.temporal.sampling_times`)."""

    n = keypoints.num_rows
    video = np.zeros(n, np.int64)
    times = sampling_times(video, keypoints.column("timestamp_s").to_numpy().astype(np.float64))
    kp = judged_keypoints(keypoints, min_conf)
    seen = np.isfinite(kp).all(-1)

    def noise(values: np.ndarray, detected: np.ndarray) -> float | None:
        sigma, windows = third_difference_noise(np.where(detected[:, None], values, 0.0), detected, video,
                                                times_s=times)
        return float(sigma[0]) if n and windows[0] >= MIN_NOISE_WINDOWS else None

    out: dict[str, dict[str, float | None]] = {}
    for k, side in enumerate(SIDES):
        lm2d = schemas.column_to_numpy(hands, f"{side}_keypoints_2d", np.float64)
        found = hands.column(f"{side}_present").to_numpy(zero_copy_only=False).astype(bool)
        found &= np.isfinite(lm2d).all((-1, -2))
        group = {name: noise(kp[:, lm], seen[:, lm]) for name, lm in zip(ARM_NAMES, ARM_LANDMARKS[side])}
        wrist = noise(lm2d[:, 0], found)
        group["wrist"] = wrist if wrist is not None else group["wrist"]
        sigma, windows = hand_landmark_noise(lm2d, found, video, HAND_SIZE_LANDMARKS, times_s=times)
        size = np.linalg.norm(lm2d[:, HAND_SIZE_LANDMARKS[1]] - lm2d[:, HAND_SIZE_LANDMARKS[0]], axis=-1)[found]
        group["hand"] = float(sigma[0] * np.median(size)) if n and windows[0] >= MIN_NOISE_WINDOWS else None
        out[side] = group
    return out


def smoothing_bound(refine_px: float | None, sigma_px: float | None) -> float | None:
    """The largest error after smoothing that a joint group's error after refinement allows (px; module docstring):
    max(refine + SMOOTH_NOISE_FACTOR sigma, SMOOTH_RATIO refine + SMOOTH_SLACK_PX); without a noise estimate the
    second alone. None without a refined error."""
    if refine_px is None:
        return None
    ratio = SMOOTH_RATIO * refine_px + SMOOTH_SLACK_PX
    return ratio if sigma_px is None else max(refine_px + SMOOTH_NOISE_FACTOR * sigma_px, ratio)


def smoothing_within_bound(refine: Mapping[str, Any], smooth: Mapping[str, Any],
                           noise_px: Mapping[str, Mapping[str, float | None]]) -> dict[str, Any]:
    """Per side and joint group: {refine_px, smooth_px, sigma_px, bound_px, within} from two `summarise` results
    (refined and smoothed table, same detections) and `detection_noise_px`; `all_within`: every group with both
    figures within its bound."""
    out: dict[str, Any] = {}
    ok = True
    for side in SIDES:
        out[side] = {}
        for group in BOUND_GROUPS:
            key = (lambda f: f[side]["hand_px"]) if group == "hand" else (lambda f: f[side]["arm"][group]["px"])
            r, s_px, sigma = key(refine), key(smooth), noise_px[side][group]
            bound = smoothing_bound(r, sigma)
            within = None if bound is None or s_px is None else bool(s_px <= bound)
            ok &= within is not False
            out[side][group] = {"refine_px": r, "smooth_px": s_px, "sigma_px": _round(sigma),
                                "bound_px": _round(bound), "within": within}
    out["all_within"] = ok
    return out


def stage_inputs(tables: Mapping[str, pa.Table]) -> tuple[pa.Table, pa.Table, pa.Table]:
    """(keypoints, hands, detections) of a ShardWorker result (tables by name)."""
    return tables["keypoints"], tables["hands"], tables["detections"]


def landmark_noise(landmarks_2d: np.ndarray, detected: np.ndarray) -> dict[str, float | None]:
    """The hand estimator's own frame-to-frame landmark noise on one video and side, in hand sizes, and the image
    error that noise alone gives a noise-free avatar: what a hand error measured against these landmarks cannot go
    below, however right the avatar.

    landmarks_2d: (N, 21, 2) px, MediaPipe order (anything where not detected); detected: (N,) bool. sigma per
    coordinate is `noise.hand_landmark_noise` (the robust scale of the landmarks' third differences over runs of
    detected frames, in the video's median hand size, normalised to white noise), with the second and fourth
    differences as a check: white noise gives the same sigma at every order, while real motion, which higher
    differences cancel better, makes it fall with the order. A noise-free avatar is then on average sqrt(pi / 2)
    sigma from each landmark (the mean length of a 2D Gaussian error). Returns {"sigma_k2", "sigma", "sigma_k4",
    "noise_only_error"} in hand sizes (None with fewer than noise.MIN_NOISE_WINDOWS windows)."""
    out: dict[str, float | None] = {"sigma_k2": None, "sigma": None, "sigma_k4": None, "noise_only_error": None}
    one_video = np.zeros(len(detected), np.int64)
    for key, order in (("sigma_k2", 2), ("sigma", 3), ("sigma_k4", 4)):
        sigma, windows = hand_landmark_noise(landmarks_2d, detected, one_video, HAND_SIZE_LANDMARKS, order)
        if len(windows) and windows[0] >= MIN_NOISE_WINDOWS:
            out[key] = float(sigma[0])
    if out["sigma"] is not None:
        out["noise_only_error"] = math.sqrt(math.pi / 2.0) * out["sigma"]
    return out
