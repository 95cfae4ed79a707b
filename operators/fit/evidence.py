"""2D evidence of the fits: the targets and their weights (pose keypoints, hand landmarks) and the rules that decide
which detections count (confidence, hand score, hand source, in-frame, a usable camera)."""
from __future__ import annotations

import numpy as np
import pyarrow as pa
import torch

from tamaththul3d import schemas

from .indices import HAND_TARGET_LANDMARKS, MANO_FROM_MEDIAPIPE, SIDES


def pose_targets(keypoints_2d: np.ndarray, conf: np.ndarray, pose_detected: np.ndarray, in_image: np.ndarray,
                 body_valid: np.ndarray, cam: np.ndarray, min_conf: float) -> tuple[np.ndarray, np.ndarray]:
    """(keypoints_2d (N, J, 2) px, conf (N, J)) with conf 0 and the keypoint 0 where a keypoint is unusable: below
    min_conf, not finite, outside the frame (in_image (N, J) False), or its frame has no pose (pose_detected (N,)),
    no body (body_valid (N,)) or no camera (cam (N, 3) not finite or s <= 0)."""
    has_camera = np.isfinite(cam.reshape(len(cam), -1)).all(axis=1) & (cam[:, 0] > 0)
    usable = (np.isfinite(keypoints_2d).all(-1) & np.isfinite(conf) & (conf >= min_conf) & in_image
              & (pose_detected & body_valid & has_camera)[:, None])
    return np.where(usable[..., None], keypoints_2d, 0.0), np.where(usable, conf, 0.0)


def landmark_targets(hands: pa.Table | None, aligned: pa.Table, min_score: float, landmarks: tuple[int, ...],
                     cam: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(targets (N, 2, K, 2) px, weights (N, 2, K)): the hand estimator's 2D landmarks `landmarks` (MediaPipe hand
    indices, K of them) per side and landmark.

    A side counts where the final hand came from the hand estimator, its score is at least `min_score` and (with
    `cam` (N, 3)) the frame has a camera; of its landmarks, each one that is finite and inside the frame (the
    aligned table's image_width / image_height: `landmarks_in_image`) gets the score as its weight. The hand
    estimator still places the landmarks the frame cuts off, from the hand it sees; fitted, such a guess would
    pull with the weight of a seen point. Weight 0 elsewhere; targets are the landmarks wherever the side counts
    and all K are finite (so a hand's 2D size can be taken from them), else 0."""
    n = aligned.num_rows
    targets, weights = np.zeros((n, 2, len(landmarks), 2)), np.zeros((n, 2, len(landmarks)))
    if hands is None:
        return targets, weights
    has_camera = np.ones(n, bool) if cam is None else (np.isfinite(cam).all(-1) & (cam[:, 0] > 0))
    width = aligned.column("image_width").to_numpy(zero_copy_only=False).astype(np.float64)
    height = aligned.column("image_height").to_numpy(zero_copy_only=False).astype(np.float64)
    for k, side in enumerate(SIDES):
        lm = schemas.column_to_numpy(hands, f"{side}_keypoints_2d", np.float64)[:, list(landmarks)]
        score = np.nan_to_num(hands.column(f"{side}_score").to_numpy(zero_copy_only=False).astype(np.float64))
        used = aligned.column(f"{side}_hand_source").to_numpy(zero_copy_only=False) == "hand_estimator"
        ok = used & (score >= min_score) & has_camera
        seen = ok[:, None] & landmarks_in_image(lm, width, height)
        targets[ok, k] = np.nan_to_num(lm[ok])
        weights[:, k] = np.where(seen, score[:, None], 0.0)
    return targets, weights


def landmarks_in_image(points_2d: np.ndarray, image_width: np.ndarray, image_height: np.ndarray) -> np.ndarray:
    """Which 2D points lie inside their frame: 0 <= x < width and 0 <= y < height (pixels of the original frame,
    origin at the top-left pixel's corner, as keypoints_2d).

    points_2d: (N, ..., 2) px; image_width, image_height: (N,) px, one frame size per row. Returns (N, ...) bool;
    False where a point is not finite (NaN landmarks of frames without a pose) or the size is unknown (<= 0).
    """
    pts = np.asarray(points_2d, np.float64)
    extra = (1,) * (pts.ndim - 2)
    w = np.asarray(image_width, np.float64).reshape((-1,) + extra)
    h = np.asarray(image_height, np.float64).reshape((-1,) + extra)
    x, y = pts[..., 0], pts[..., 1]
    with np.errstate(invalid="ignore"):
        return (x >= 0) & (x < w) & (y >= 0) & (y < h) & (w > 0) & (h > 0)


def per_landmark(weights: np.ndarray | torch.Tensor, num_landmarks: int) -> np.ndarray | torch.Tensor:
    """Hand weights as (..., 2, K): (..., 2, K) as they are, one weight per side (..., 2) repeated over its K
    landmarks."""
    if weights.shape[-1] == num_landmarks and weights.ndim >= 3:
        return weights
    if isinstance(weights, torch.Tensor):
        return weights[..., None].expand(*weights.shape, num_landmarks)
    return np.repeat(np.asarray(weights)[..., None], num_landmarks, axis=-1)


def hand_targets(hands: pa.Table | None, aligned: pa.Table, min_score: float, cam: np.ndarray | None = None,
                 ) -> tuple[np.ndarray, np.ndarray]:
    """`landmark_targets` of the 16 hand joints (MANO order, `image_agreement.MANO_FROM_MEDIAPIPE`):
    (N, 2, 16, 2) px and (N, 2, 16)."""
    return landmark_targets(hands, aligned, min_score, MANO_FROM_MEDIAPIPE, cam)


def hand_targets_at_scale(hand_uv: torch.Tensor, hand_off: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Weak perspective only: the hand landmarks (..., 2, K, 2) px scaled about their wrist (landmark 0) to the
    avatar hand's own 2D size, the 2D Procrustes scale of its projected offsets hand_off (..., 2, K, 3) m at the
    camera scale `scale` (...,) px/m onto the landmarks (clamped to [1/4, 4]).

    Weak perspective draws every joint at the root's scale, so a hand nearer the camera than the torso (the
    close-range case: 2.3x on shared/selfie_signing) is drawn smaller than it is seen, and no placement fixes that.
    Matched to the scaled landmarks, the hand is put where its wrist was seen and turned as it was seen, the camera
    keeps the torso's scale, and the arm is not dragged towards the fingers of a hand drawn too small.
    """
    proj = hand_off[..., :2] * scale[..., None, None, None]
    a = proj - proj.mean(-2, keepdim=True)
    b = hand_uv - hand_uv.mean(-2, keepdim=True)
    ratio = torch.sqrt((a * a).sum((-1, -2)) / (b * b).sum((-1, -2)).clamp_min(1e-12)).clamp(0.25, 4.0)
    wrist_uv = hand_uv[..., :1, :]
    return wrist_uv + (hand_uv - wrist_uv) * ratio[..., None, None]


def hand_supervision(hands: pa.Table | None, aligned: pa.Table, cam: np.ndarray, min_score: float,
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(targets (N, 2, 5, 2) px, weights (N, 2, 5)): `landmark_targets` of the hand estimator's wrist and
    knuckles (HAND_TARGET_LANDMARKS)."""
    return landmark_targets(hands, aligned, min_score, HAND_TARGET_LANDMARKS, cam)


