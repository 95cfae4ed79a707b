"""keypoints: MediaPipe Pose landmarks per frame (33 landmarks, the subject's own left/right).

Backends (chosen by `[keypoints] backend`):
- `mediapipe` (default, embedded): the legacy MediaPipe Pose solution run on the frames (backends/mediapipe_pose.py);
- `litert`: the same graph (detector, tracked landmark network, smoothing) run directly on the wheel's networks under
  LiteRT (backends/litert_pose.py);
- `pose_file`: landmarks read from pose-format `.pose` files of MediaPipe Holistic layout (backends/pose_file.py);
- `synthetic`: landmarks from the synthetic ground truth (backends/synthetic.py), for tests without pixels.

Every backend returns, per frame of the batch: `pose_detected` (N,) bool, `keypoints_2d` (N, 33, 2) float32 pixels of
the ORIGINAL frame, `keypoints_conf` (N, 33) float32 visibility in [0, 1], `world_landmarks` (N, 33, 3) float32 metres
in MediaPipe's pose world frame (origin between the hips, camera-aligned axes: x right, y down, z away from the
camera - the camera frame's axes, see docs/contracts.md). The operator adds the keys and enforces the table's
invariant: where no pose was detected the landmarks are NaN and the confidences 0.

This module also holds the helpers the other image operators share: `frame_key_columns` (the key columns of a
FrameBatch), `rows_for_frames` (an upstream table's rows for the frames of a batch, in batch order) and
`landmarks_in_image` (which landmarks lie inside their frame).

Landmarks outside the frame: MediaPipe Pose returns all 33 landmarks for every detected pose, also those of body
parts the frame cuts off (the elbows and wrists of a phone video framed at the chest), and their `visibility` is
not always low there (0.5-0.6 for a wrist below the frame of asl_wrong_what). Those positions are the network's
guess from the visible body, not an observation. They are kept in the table as MediaPipe gave them; the consumers
that fit or score the avatar against the image (refine's and the smoother's 2D terms, the image-agreement metric)
leave them out by default (`refine.off_image_keypoints`, `image_agreement.image_agreement(in_image_only=...)`),
and align's `lower_body_observed` counts a leg joint as seen only inside the frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from tamaththul3d import schemas
from tamaththul3d.schemas.keypoints import NUM_LANDMARKS
from tamaththul3d.settings import opt

from .backends.litert_runtime import RuntimeChoice, landmark_runtime_opt
from .base import FrameBatch, ImageOperator
from .fit.evidence import landmarks_in_image  # noqa: F401  (re-exported: the one in-frame rule)


#: The [keypoints] config section; owned here, composed into the run's Config by workflow/config.py.
@dataclass(frozen=True)
class KeypointsConfig:
    backend: Literal["mediapipe", "litert", "pose_file", "synthetic"] = opt("mediapipe", "2D keypoint backend")
    pose_dir: str | None = opt(None, "pose_file backend: folder with <video_id>.pose files (pose-format v0.x)")
    min_detection_confidence: float = opt(0.5, "MediaPipe Pose detection threshold (mediapipe, litert)", min=0, max=1)
    min_tracking_confidence: float = opt(0.5, "MediaPipe Pose tracking threshold (mediapipe, litert)", min=0, max=1)
    landmark_runtime: RuntimeChoice = landmark_runtime_opt("the pose landmark network",
                                                           "; the detector stays on LiteRT")
    providers: list[str] = opt([], "litert backend, onnxruntime runtime: ONNX Runtime providers in order; empty: "
                                   "CUDA if present, else CPU")


# MediaPipe Pose landmark indices (the subject's own left/right).
NOSE = 0
L_EYE, R_EYE = 2, 5
L_EAR, R_EAR = 7, 8
L_SHOULDER, R_SHOULDER = 11, 12
L_ELBOW, R_ELBOW = 13, 14
L_WRIST, R_WRIST = 15, 16
L_PINKY, R_PINKY = 17, 18
L_INDEX, R_INDEX = 19, 20
L_THUMB, R_THUMB = 21, 22
L_HIP, R_HIP = 23, 24
L_KNEE, R_KNEE = 25, 26
L_ANKLE, R_ANKLE = 27, 28


def frame_key_columns(frames: FrameBatch) -> dict[str, Any]:
    """The key and image-size columns every per-frame table of an image operator starts with."""
    n = len(frames)
    return {
        "video_id": [frames.video_id] * n,
        "frame_index": np.asarray(frames.frame_indices, np.int32),
        "timestamp_s": np.asarray(frames.timestamps_s, np.float64),
        "image_width": np.full(n, frames.original_width, np.int32),
        "image_height": np.full(n, frames.original_height, np.int32),
    }


def rows_for_frames(table: pa.Table, frames: FrameBatch, name: str) -> pa.Table:
    """The rows of `table` (an upstream per-frame table) for the frames of `frames`, in the batch's order.

    Raises ValueError naming the missing frames when the upstream table lacks some of them (it was produced from
    another decode or another stride/max_frames setting).
    """
    vids = table.column("video_id")
    mask = pc.equal(vids, frames.video_id)
    sub = table.filter(mask)
    have = sub.column("frame_index").to_numpy()
    order = np.argsort(have, kind="stable")
    pos = np.searchsorted(have[order], frames.frame_indices)
    pos = np.clip(pos, 0, max(len(have) - 1, 0))
    found = len(have) > 0 and np.array_equal(have[order][pos], frames.frame_indices)
    if not found:
        missing = np.setdiff1d(frames.frame_indices, have)[:8]
        raise ValueError(f"input table {name!r} has no rows for video {frames.video_id!r} frame(s) "
                         f"{missing.tolist()}...; it must come from the same decode (same [frames] settings)")
    return sub.take(pa.array(order[pos]))


def table_landmarks_in_image(keypoints: pa.Table) -> np.ndarray:
    """(N, 33) bool: `landmarks_in_image` of a keypoints table's landmarks with its own image_width/height."""
    kp = schemas.column_to_numpy(keypoints, "keypoints_2d", np.float64)
    return landmarks_in_image(kp, keypoints.column("image_width").to_numpy(),
                              keypoints.column("image_height").to_numpy())


class KeypointsOperator(ImageOperator):
    name = "keypoints"
    inputs = ()
    output = "keypoints"
    config_section = "keypoints"
    BACKENDS = {
        "mediapipe": "tamaththul3d.operators.backends.mediapipe_pose:MediapipePoseBackend",
        "litert": "tamaththul3d.operators.backends.litert_pose:LiteRTPoseBackend",
        "pose_file": "tamaththul3d.operators.backends.pose_file:PoseFileBackend",
        "synthetic": "tamaththul3d.operators.backends.synthetic:SyntheticKeypointsBackend",
    }

    def postprocess(self, out: Any, frames: FrameBatch, inputs: Mapping[str, pa.Table]) -> Any:
        n = len(frames)
        detected = np.asarray(out["pose_detected"], bool).reshape(n)
        kp2d = np.asarray(out["keypoints_2d"], np.float32).reshape(n, NUM_LANDMARKS, 2).copy()
        conf = np.asarray(out["keypoints_conf"], np.float32).reshape(n, NUM_LANDMARKS).copy()
        world = np.asarray(out["world_landmarks"], np.float32).reshape(n, NUM_LANDMARKS, 3).copy()
        kp2d[~detected] = np.nan
        world[~detected] = np.nan
        conf[~detected] = 0.0
        conf = np.clip(np.nan_to_num(conf, nan=0.0), 0.0, 1.0)
        return {**frame_key_columns(frames), "pose_detected": detected, "keypoints_2d": kp2d,
                "keypoints_conf": conf, "world_landmarks": world}
