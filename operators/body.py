"""body: the whole-body estimator's SMPL-X parameters per frame.

Backends (chosen by `[body] backend`):
- `mediapipe` (default, embedded): closed-form inverse kinematics from the MediaPipe Pose world landmarks onto the
  body model's SMPL-X tree, plus a weak-perspective camera fitted to the 2D landmarks (backends/body_ik.py);
- `onnx`: a SMPLer-X-style ONNX export (backends/onnx_body.py); `python`: a user's plugin class
  (backends/python_plugin.py); `synthetic`: the synthetic ground truth (backends/synthetic.py).

A backend's `predict(frames, inputs, stats)` returns the body table's columns (without the key columns, which the
operator adds from the FrameBatch), and may leave out `betas_std` (its shape uncertainty, schemas/body.py): the
operator then writes the backend's declared `betas_std` attribute, or UNDECLARED_BETAS_STD; `[body] betas_std`
overrides both. The operator enforces the table's invariant that a frame without a signer
(`body_valid` false) carries the rest pose (zero rotations). Hand poses are in the SMPL-X mean-relative convention
(`stored = axis_angle_flat - hands_mean`, docs/contracts.md): zeros are the model's MEAN hand, not a flat hand.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, Mapping

import numpy as np
import pyarrow as pa

from tamaththul3d.settings import opt

from .base import FrameBatch, ImageOperator
from .fit.camera import DEFAULT_CAMERA, DEFAULT_FOV_DEG
from .keypoints import frame_key_columns


#: The [body] config section; owned here, composed into the run's Config by workflow/config.py.
@dataclass(frozen=True)
class BodyConfig:
    backend: Literal["mediapipe", "onnx", "python", "synthetic"] = opt("mediapipe", "whole-body SMPL-X estimator")
    model_path: str | None = opt(None, "onnx backend: SMPLer-X-style export (.onnx), see README 'Bring your own models'")
    plugin: str | None = opt(None, "python backend: 'package.module:ClassName' implementing the body protocol")
    batch_size: int = opt(16, "inference batch", min=1)
    providers: list[str] = opt([], "ONNX Runtime providers in order; empty: CUDA if present, else CPU")
    intra_op_threads: int = opt(0, "ONNX Runtime threads per operator (0: its default, one per core)", min=0)
    image_plane_weight: float = opt(0.7, "mediapipe backend: how far each pose world landmark's x, y moves towards "
                                          "its 2D landmark before the IK (0: world landmarks as they are; see "
                                          "operators/backends/body_ik.py for the measured trade-off)", min=0, max=1)
    camera: Literal["weak_perspective", "perspective"] = opt(
        DEFAULT_CAMERA, "the run's camera (operators/fit/camera.py): `perspective` (default: pinhole u = f x / z + cx with "
                       "camera_focal_px / camera_principal_px; with refine.joints = arms the focal length is "
                       "estimated per video) or `weak_perspective` (the paper's: u = s x + tx); every stage fits "
                       "and projects with it")
    betas_std: float | None = opt(None, "the body estimator's shape uncertainty (shape-space standard deviations per "
                                        "beta; the body table's betas_std, the width of the arms' shape-step "
                                        "prior): None takes the backend's (mediapipe: EMBEDDED_BETAS_STD; onnx, "
                                        "python: UNDECLARED_BETAS_STD, operators/body.py). Measure an estimator's "
                                        "with benchmarks/shape_prior.py", min=0.01)
    fov_deg: float = opt(DEFAULT_FOV_DEG, "field of view (degrees) along the image's longer side, for the focal length when the "
                               "body estimator gives none: f = max(W, H) / (2 tan(fov / 2)); default: a phone main "
                               "camera (26 mm full-frame equivalent)", min=1, max=170)


#: The embedded backend's shape uncertainty: its betas are fitted to MediaPipe's metric bone lengths, which on real
#: signers are further off than the shape space's spread. Chosen on the three shared clips against the detections of
#: their mirrored videos (held-out keypoints; `benchmarks/shape_prior.py`, docs/decisions.md "The arms' shape-prior
#: weight"): the shape step's prior at 1 / 2^2 of the unit prior.
EMBEDDED_BETAS_STD = 2.0
#: A backend that declares no shape uncertainty (onnx, python) is taken to be as far off as the embedded one, the one
#: estimator measured on real signers here; set `[body] betas_std` to your estimator's.
UNDECLARED_BETAS_STD = EMBEDDED_BETAS_STD

POSE_COLUMNS = ("global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "jaw_pose")


class BodyOperator(ImageOperator):
    name = "body"
    inputs = ("keypoints", "detections")
    output = "body"
    config_section = "body"
    BACKENDS = {
        "mediapipe": "tamaththul3d.operators.backends.body_ik:MediapipeBodyBackend",
        "onnx": "tamaththul3d.operators.backends.onnx_body:OnnxBodyBackend",
        "python": "tamaththul3d.operators.backends.python_plugin:PythonBodyBackend",
        "synthetic": "tamaththul3d.operators.backends.synthetic:SyntheticBodyBackend",
    }

    def postprocess(self, out: Any, frames: FrameBatch, inputs: Mapping[str, pa.Table]) -> Any:
        n = len(frames)
        cols = dict(out)
        valid = np.asarray(cols["body_valid"], bool).reshape(n)
        for name in POSE_COLUMNS:
            values = np.array(cols[name], np.float32).reshape(n, -1)
            values[~valid] = 0.0
            cols[name] = values
        cols["body_valid"] = valid
        if self.config.betas_std is not None or "betas_std" not in cols:
            declared = self.config.betas_std
            if declared is None:
                declared = getattr(self.backend, "betas_std", UNDECLARED_BETAS_STD)
            cols["betas_std"] = np.full(n, declared, np.float32)
        betas_std = np.asarray(cols["betas_std"], np.float64).reshape(n)
        if not bool(np.all(np.isfinite(betas_std) & (betas_std > 0))):
            raise ValueError(f"body backend {self.backend_name!r} returned betas_std {betas_std[:5]}...: the shape "
                             f"uncertainty must be finite and > 0 (shape-space standard deviations per beta); leave "
                             f"the column out to take the backend's declared value, or set [body] betas_std")
        return {**cols, **frame_key_columns(frames)}
