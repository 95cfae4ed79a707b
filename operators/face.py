"""face: MediaPipe Face Mesh landmarks per frame (478 points with the iris, the subject's own sides).

Backends (chosen by `[face] backend`):
- `mediapipe` (default, embedded): the legacy Face Mesh solution (refine_landmarks=True) in tracking mode on a face
  crop derived from the pose landmarks (backends/mediapipe_face.py);
- `litert`: the wheel's face_landmark (468 points) and iris_landmark networks run directly under LiteRT on a
  pose-derived face region, tracked from frame to frame, irises and eye contours as MediaPipe's iris graph adds them
  (backends/litert_face.py);
- `pose_file`: the FACE_LANDMARKS of MediaPipe Holistic `.pose` files (backends/face_pose_file.py), as the
  keypoints operator's pose_file backend reads the body;
- `synthetic`: landmarks of the synthetic ground truth's SMPL-X face (backends/synthetic_face.py), for tests.
With `[face] enabled = false` no backend runs: every frame is "no face".

Every backend returns per frame of the batch: `face_detected` (N,) bool, `face_score` (N,) float32 in [0, 1],
`face_landmarks_3d` (N, 468 | 478, 3) float32 (x, y pixels of the ORIGINAL frame, z = relative depth x image width
in px). The operator pads 468-point meshes to 478 (iris NaN), enforces the table's invariant (NaN landmarks and
score 0 where no face), adds the face box and the model-independent non-manual features (face_features.py).
The SMPL-X face fit itself runs in `align` (it needs the body's shape and head).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, Mapping

import numpy as np
import pyarrow as pa

from tamaththul3d.settings import opt

from .backends.litert_runtime import RuntimeChoice, landmark_runtime_opt
from .base import FrameBatch, ImageOperator, OperatorContext, OperatorStats
from .face_features import REQUIRED_POINTS, nmm_features
from .keypoints import frame_key_columns


#: The [face] config section; owned here, composed into the run's Config by workflow/config.py.
@dataclass(frozen=True)
class FaceConfig:
    """[face]: the face operator (MediaPipe Face Mesh) and the SMPL-X face fit (operators/face.py,
    kinematics/face_fit.py)."""
    enabled: bool = opt(True, "run the face operator; off: every frame releases neutral face values, face_source "
                              "'disabled'")
    source: Literal["face", "body"] = opt("face", "where jaw/expression/eyes come from: `face` = the face operator's "
                                                  "fit, `body` = the body estimator's own (e.g. SMPLer-X's)")
    backend: Literal["mediapipe", "litert", "pose_file", "synthetic"] = opt(
        "mediapipe", "face landmark backend: `mediapipe` (Face Mesh with the iris, the solution), `litert` (the "
                     "wheel's face_landmark + iris_landmark networks under LiteRT, tracked; no face detector)")
    landmark_runtime: RuntimeChoice = landmark_runtime_opt("the face and iris networks")
    providers: list[str] = opt([], "litert backend, onnxruntime runtime: ONNX Runtime providers in order; empty: "
                                   "CUDA if present, else CPU")
    pose_dir: str | None = opt(None, "pose_file backend: folder with <video_id>.pose files (MediaPipe Holistic "
                                     "layout); unset: [keypoints] pose_dir, then <stem>.pose next to the video")
    min_detection_confidence: float = opt(0.5, "MediaPipe Face Mesh detection threshold", min=0, max=1)
    min_tracking_confidence: float = opt(0.5, "MediaPipe Face Mesh tracking threshold", min=0, max=1)
    crop_scale: float = opt(2.2, "face crop side = this x the ear-to-ear (or 2.5 x eye-to-eye) distance of the pose "
                                 "landmarks", min=1, max=8)
    crop_size: int = opt(256, "the face crop is resampled to this many pixels a side before Face Mesh", min=64,
                         max=1024)
    num_expression: int = opt(10, "expression coefficients the fit solves for (the release carries the first 10)",
                              min=1, max=100)
    iterations: int = opt(6, "Gauss-Newton iterations of the face fit (it converges in 4 on the synthetic tests and "
                                "the shared clips; the step is capped at 0.3 rad, so a far-turned first guess needs "
                                "more)",
                          min=1, max=100)
    landmark_noise_m: float = opt(0.003, "assumed landmark noise on the face (m): the data term's scale against "
                                         "the priors", min=1e-5)
    expression_prior_std: float = opt(1.0, "prior standard deviation of each expression coefficient", min=1e-3)
    jaw_prior_std_deg: list[float] = opt([20.0, 3.0, 3.0], "prior standard deviation of the jaw rotation (deg): "
                                                           "opening (x), yaw (y), roll (z)")
    contour_weight: float = opt(0.3, "weight of the face contour's sides (iBUG 0-5, 11-16) against the inner "
                                     "points; MediaPipe's contour is a mesh line, SMPL-X's follows the silhouette",
                                min=0, max=1)
    depth_weight: float = opt(0.0, "weight of MediaPipe's relative depth in the fit (0: 2D only; depth still "
                                   "starts the head rotation)", min=0, max=1)
    max_fit_error: float = opt(0.08, "a fit whose mean landmark error exceeds this fraction of the face box is "
                                     "poor: neutral values, face_source 'poor_fit'", min=0)
    neck_share: float = opt(0.5, "share of the head-rotation correction (to match the face) given to the neck; the "
                                 "rest goes to the head joint", min=0, max=1)
    eyeball_radius_m: float = opt(0.012, "eyeball radius for gaze from the iris offset (m)", min=0.005, max=0.02)
    max_gaze_deg: float = opt(40.0, "eye rotations are clamped to this angle", min=0, max=90)


NUM_POINTS = 478


class NoFaceBackend:
    """`[face] enabled = false`: nothing runs, every frame is "no face"."""
    name = "disabled"

    def __init__(self, config: "FaceConfig", context: OperatorContext | None = None):
        pass

    def setup(self) -> None:
        pass

    def identity(self) -> dict[str, Any]:
        return {"model": "none ([face] enabled = false)"}

    def predict(self, frames: FrameBatch, inputs: Mapping[str, pa.Table], stats: OperatorStats) -> dict[str, Any]:
        n = len(frames)
        return dict(face_detected=np.zeros(n, bool), face_score=np.zeros(n, np.float32),
                    face_landmarks_3d=np.full((n, NUM_POINTS, 3), np.nan, np.float32))


class FaceOperator(ImageOperator):
    name = "face"
    inputs = ("keypoints",)
    output = "faces"
    config_section = "face"
    BACKENDS = {
        "mediapipe": "tamaththul3d.operators.backends.mediapipe_face:MediapipeFaceBackend",
        "litert": "tamaththul3d.operators.backends.litert_face:LiteRTFaceBackend",
        "pose_file": "tamaththul3d.operators.backends.face_pose_file:FacePoseFileBackend",
        "synthetic": "tamaththul3d.operators.backends.synthetic_face:SyntheticFaceBackend",
    }

    def __init__(self, config: "FaceConfig", context: OperatorContext | None = None):
        if config.enabled:
            super().__init__(config, context)
        else:  # no backend to load: ImageOperator's constructor would import it
            super(ImageOperator, self).__init__(config, context)
            self.backend_name = "disabled"
            self.backend = NoFaceBackend(config)
        self.eyeball_radius_m = float(config.eyeball_radius_m)

    @classmethod
    def from_run_config(cls, run_config: Any) -> "FaceOperator":
        """[face], with [keypoints] pose_dir as the .pose folder when [face] pose_dir is unset."""
        import dataclasses
        face = run_config.face
        if face.pose_dir is None and run_config.keypoints.pose_dir is not None:
            face = dataclasses.replace(face, pose_dir=run_config.keypoints.pose_dir)
        return cls(face, OperatorContext.of(run_config))

    def postprocess(self, out: Any, frames: FrameBatch, inputs: Mapping[str, pa.Table]) -> Any:
        return face_columns(frames, out["face_detected"], out["face_score"], out["face_landmarks_3d"],
                            self.eyeball_radius_m)


def face_columns(frames: FrameBatch, detected: np.ndarray, score: np.ndarray, landmarks_3d: np.ndarray,
                 eyeball_radius_m: float = 0.012) -> dict[str, Any]:
    """The `faces` table's columns from a backend's output (see the module docstring)."""
    n = len(frames)
    lm = np.asarray(landmarks_3d, np.float32).reshape(n, -1, 3)
    if lm.shape[1] not in (468, NUM_POINTS):
        raise ValueError(f"a face backend returned {lm.shape[1]} points per face; MediaPipe Face Mesh has 468 or 478")
    if lm.shape[1] == 468:
        lm = np.concatenate([lm, np.full((n, NUM_POINTS - 468, 3), np.nan, np.float32)], axis=1)
    # A face needs the points the fit and the features read (a full mesh has them all).
    detected = np.asarray(detected, bool).reshape(n) & np.isfinite(lm[:, REQUIRED_POINTS, :2]).all(axis=(1, 2))
    lm[~detected] = np.nan
    score = np.where(detected, np.clip(np.nan_to_num(np.asarray(score, np.float32).reshape(n)), 0, 1), 0)
    box = np.full((n, 4), np.nan, np.float32)
    if detected.any():
        mesh = lm[detected, :468, :2]
        box[detected] = np.concatenate([np.nanmin(mesh, axis=1), np.nanmax(mesh, axis=1)], axis=1)
    return {**frame_key_columns(frames), "face_detected": detected, "face_score": score.astype(np.float32),
            "face_landmarks_2d": lm[..., :2], "face_landmarks_3d": lm, "face_box": box.astype(np.float32),
            **nmm_features(lm, detected, eyeball_radius_m)}


def face_crop_boxes(keypoints_2d: np.ndarray, keypoints_conf: np.ndarray, crop_scale: float,
                    min_conf: float = 0.3) -> np.ndarray:
    """Square face crops (N, 4) px (x1, y1, x2, y2) from MediaPipe Pose landmarks (N, 33, 2) px and confidences.

    Centre: mean of the confident face landmarks (nose, eyes, ears, mouth: pose 0-10). Side: crop_scale x the
    ear-to-ear distance, or 2.5 x eye-to-eye, or 4 x mouth-to-nose (the largest seen). NaN where no face landmark
    is confident (the backend then looks at the whole frame)."""
    face = keypoints_2d[:, :11]
    ok = (keypoints_conf[:, :11] >= min_conf) & np.isfinite(face).all(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        centre = np.where(ok[..., None], face, 0).sum(1) / ok.sum(1, keepdims=True)

        def dist(a, b, factor):
            d = np.linalg.norm(keypoints_2d[:, a] - keypoints_2d[:, b], axis=-1) * factor
            return np.where(ok[:, a] & ok[:, b], d, 0.0)

        size = crop_scale * np.maximum.reduce([dist(7, 8, 1.0), dist(2, 5, 2.5), dist(0, 9, 4.0), dist(0, 10, 4.0)])
    box = np.concatenate([centre - size[:, None] / 2, centre + size[:, None] / 2], axis=1)
    box[(ok.sum(1) < 2) | ~(size > 0)] = np.nan
    return box
