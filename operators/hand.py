"""hand: MANO-format hands (wrist rotation in the camera frame + 15 finger rotations) per frame, both sides.

Backends (chosen by `[hand] backend`):
- `mediapipe` (default, embedded): MediaPipe Hands landmarks lifted by closed-form IK on the body model's hands
  (backends/mediapipe_hands.py, backends/hand_ik.py);
- `litert`: MediaPipe Holistic's hand path on the wheel's networks run directly (hand regions from the pose
  landmarks, refined by hand_recrop, tracked from frame to frame as Holistic does, then hand_landmark_full or
  _lite, both sides of a frame in one call; no palm detector), the same IK and image fits
  (backends/litert_hands.py);
- `onnx`: a WiLoR/HaMeR-style network exported to ONNX (backends/onnx_hand.py);
- `python`: a user's class, e.g. the original PyTorch WiLoR (backends/python_plugin.py);
- `synthetic`: hands from the synthetic ground truth (backends/synthetic.py).

Backends differ in convention (MANO/WiLoR rotations are relative to the flat hand and give a left hand as a
mirrored right one; others are not). Each backend DECLARES its conventions as the class attributes
`hand_pose_convention` ("flat" | "mean_relative") and `left_hand_mirrored` ("true" | "false"); this operator writes
them into the table's schema metadata, where `schemas.validate` requires them and `align` reads them to convert
once, in one place.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, Mapping

import numpy as np
import pyarrow as pa

from tamaththul3d import schemas
from tamaththul3d.settings import opt

from .backends.litert_runtime import RuntimeChoice, landmark_runtime_opt
from .base import FrameBatch, ImageOperator


#: The [hand] config section; owned here, composed into the run's Config by workflow/config.py.
@dataclass(frozen=True)
class HandConfig:
    backend: Literal["mediapipe", "litert", "onnx", "python", "synthetic"] = opt("mediapipe", "MANO hand estimator")
    model_path: str | None = opt(None, "onnx backend: WiLoR/HaMeR-style export (.onnx)")
    plugin: str | None = opt(None, "python backend: 'package.module:ClassName' implementing the hand protocol")
    crop_scale: float = opt(2.0, "hand crop side as a multiple of the hand box (WiLoR demo: 2.0)", min=1, max=4)
    min_detection_confidence: float = opt(0.5, "MediaPipe Hands threshold", min=0, max=1)
    max_gap_s: float = opt(0.3, "a hole of at most this long (s, from the frame after one detection of a hand to "
                                "the next detection of the same hand, same video) is filled by SO(3) interpolation "
                                "of the finger rotations and the wrist's global rotation (operators/align.py; "
                                "source `interpolated`); longer holes use the body fallback. 0: never fill. "
                                "Default 0.3 s (9 frames at 30 fps): a hold between two signs is longer; not tuned on clips",
                           min=0, max=5)
    fallback_blend_s: float = opt(0.1, "a fallback run next to a detection is entered and left by a geodesic blend "
                                       "over this long (s) from the detected hand to the fallback hand, so the "
                                       "handshape and wrist do not pop (0: a hard switch)", min=0, max=1)
    mediapipe_crop_fallback: bool = opt(True, "mediapipe backend: search a side the full frame missed again in a "
                                              "crop around its hand box (finds more hands, ~2x the time)")
    landmark_runtime: RuntimeChoice = landmark_runtime_opt("the wheel's hand networks")
    landmark_model: Literal["full", "lite"] = opt("full", "litert backend: the wheel's hand landmark network, "
                                                          "hand_landmark_full or the smaller hand_landmark_lite")
    landmark_tracking: bool = opt(True, "litert backend: look at a hand found in the frame before in the region of its "
                                        "last landmarks while that region agrees with the frame's re-crop region "
                                        "(Holistic's hand tracking; one landmark-network call per hand and frame); "
                                        "false: every frame from the pose's region (re-crop, then the refine pass)")
    landmark_refine: bool = opt(True, "litert backend: a hand found from the pose's region (where a track starts) is "
                                      "looked at once more in the region its own landmarks give (MediaPipe's "
                                      "tracking region): closer to MediaPipe Hands' landmarks, one more "
                                      "landmark-network call per track start")
    batch_size: int = opt(16, "inference batch", min=1)
    providers: list[str] = opt([], "ONNX Runtime providers in order; empty: CUDA if present, else CPU")
    intra_op_threads: int = opt(0, "ONNX Runtime threads per operator (0: its default, one per core)", min=0)
    orient_from_image: bool = opt(True, "mediapipe backend: re-fit each hand's wrist rotation to its 2D image "
                                        "landmarks (the 3D lift kept as the articulation and as the prior); false: "
                                        "the rotation of MediaPipe's world landmarks (operators/backends/"
                                        "hand_image_fit.py)")
    fingers_from_image: bool = opt(True, "mediapipe backend, with orient_from_image: fit the finger rotations to the "
                                         "2D image landmarks too, with the 3D lift as their prior (it decides the "
                                         "depth of a bend); false: the lift's finger rotations "
                                         "(operators/backends/hand_image_fit.py)")


CONVENTION_KEYS = tuple(schemas.REQUIRED_METADATA["hands"])   # hand_pose_convention, left_hand_mirrored


class HandOperator(ImageOperator):
    name = "hand"
    inputs = ("keypoints", "detections")
    output = "hands"
    config_section = "hand"
    BACKENDS = {
        "mediapipe": "tamaththul3d.operators.backends.mediapipe_hands:MediapipeHandsBackend",
        "litert": "tamaththul3d.operators.backends.litert_hands:LiteRTHandsBackend",
        "onnx": "tamaththul3d.operators.backends.onnx_hand:OnnxHandBackend",
        "python": "tamaththul3d.operators.backends.python_plugin:PythonHandBackend",
        "synthetic": "tamaththul3d.operators.backends.synthetic:SyntheticHandBackend",
    }

    def conventions(self) -> dict[str, str]:
        """The backend's declared conventions, checked against the allowed values."""
        out = {}
        for key in CONVENTION_KEYS:
            allowed = schemas.REQUIRED_METADATA["hands"][key]
            value = getattr(self.backend, key, None)
            if value not in allowed:
                raise ValueError(f"hand backend {self.backend_name!r} ({type(self.backend).__name__}) must declare "
                                 f"{key} as one of {allowed} (a class attribute), got {value!r}")
            out[key] = value
        return out

    def identity(self) -> dict[str, Any]:
        return {**super().identity(), **self.conventions()}

    def postprocess(self, out: Any, frames: FrameBatch, inputs: Mapping[str, pa.Table]) -> pa.Table:
        conventions = self.conventions()
        columns = dict(out)
        n = len(frames)
        for key, value in (("video_id", [frames.video_id] * n),
                           ("frame_index", np.asarray(frames.frame_indices, np.int32)),
                           ("timestamp_s", np.asarray(frames.timestamps_s, np.float64))):
            columns.setdefault(key, value)
        return schemas.build_table(self.output, columns, metadata=conventions)
