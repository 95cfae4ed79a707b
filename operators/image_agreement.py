"""Image agreement of the avatar: how far the final SMPL-X joints, projected with the table's own camera,
land from the pipeline's OWN 2D detections.

For any stage table that carries SMPL-X parameters and a camera (body, aligned, refined, smoothed, release):
- arms: the shoulders, elbows and wrists (SMPL-X 16..21) against MediaPipe Pose landmarks 11..16 (the subject's
  own sides), over keypoints with confidence >= `min_conf` (0.5: MediaPipe's own "visible" threshold) that lie
  inside the frame (`in_image_only`, default; MediaPipe's guesses for joints the frame cuts off are not
  detections, operators/keypoints.py), in px and as a share of the frame's signer box height (detections
  `person_box`), so that figures compare across resolutions and distances;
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
from .fit.noise import MIN_NOISE_WINDOWS, hand_landmark_noise
from .keypoints import landmarks_in_image

#: SMPL-X arm joints and their MediaPipe Pose landmarks, per side: (shoulder, elbow, wrist).
ARM_JOINTS = {"left": (L_SHOULDER, L_ELBOW, L_WRIST), "right": (R_SHOULDER, R_ELBOW, R_WRIST)}
ARM_LANDMARKS = {"left": (11, 13, 15), "right": (12, 14, 16)}
ARM_NAMES = ("shoulder", "elbow", "wrist")
#: Pose keypoints below this confidence are not judged (MediaPipe's visibility threshold for "seen").
MIN_KEYPOINT_CONF = 0.5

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

    arm_px: (N, 2, 3) px, (left, right) x (shoulder, elbow, wrist); arm_share: the same / signer box height;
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
    kp = schemas.column_to_numpy(keypoints, "keypoints_2d", np.float64)
    conf = schemas.column_to_numpy(keypoints, "keypoints_conf", np.float64)
    box = schemas.column_to_numpy(detections, "person_box", np.float64)
    height = box[:, 3] - box[:, 1]
    height = np.where(np.isfinite(height) & (height > 0), height, np.nan)
    arm_px = np.full((n, 2, 3), np.nan)
    inside = landmarks_in_image(kp, keypoints.column("image_width").to_numpy(),
                                keypoints.column("image_height").to_numpy()) if in_image_only else None
    for k, side in enumerate(SIDES):
        lm = list(ARM_LANDMARKS[side])
        d = np.linalg.norm(uv[:, list(ARM_JOINTS[side])] - kp[:, lm], axis=-1)
        seen = (conf[:, lm] >= min_conf) & np.isfinite(d)
        if in_image_only:
            seen &= inside[:, lm]
        arm_px[:, k] = np.where(seen, d, np.nan)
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
    return Agreement(arm_px, arm_share, hand_px, hand_sizes, hand_pa, size_px, used)


def _mean(values: np.ndarray) -> float | None:
    v = values[np.isfinite(values)]
    return float(v.mean()) if v.size else None


def summarise(agreement: Agreement) -> dict[str, Any]:
    """Means over frames, per side: arm joints (px and % of the signer box height, per joint and the worst joint's
    mean), hands (px, hand sizes, Procrustes-aligned hand sizes, mean hand size px, frames judged)."""
    out: dict[str, Any] = {}
    for k, side in enumerate(SIDES):
        arm = {name: {"px": _round(_mean(agreement.arm_px[:, k, j])),
                      "box_percent": _round(_scale(_mean(agreement.arm_share[:, k, j]), 100.0))}
               for j, name in enumerate(ARM_NAMES)}
        shares = [a["box_percent"] for a in arm.values() if a["box_percent"] is not None]
        out[side] = {
            "arm": arm,
            "arm_worst_box_percent": max(shares) if shares else None,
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
