"""[hand] backend = "onnx": a WiLoR/HaMeR-style MANO regressor exported to ONNX.

What the network sees (as WiLoR's/HaMeR's ViTDetDataset): per hand box of the detections table, a square crop
centred on the box, side b = max(4/3 w, h) x `[hand] crop_scale` (the box expanded to the 192:256 aspect the ViT
backbone sees, then squared), resized to 256 x 256 (Gaussian anti-aliasing first where the crop shrinks by more
than 2.2x), RGB, ImageNet mean/std; LEFT hands are flipped horizontally, so the network only ever sees right hands.

    input   img            (N, 3, 256, 256) float32
    outputs global_orient  (N, 1, 3, 3)  MANO wrist rotation, crop camera (mirrored for a left hand)
            hand_pose      (N, 15, 3, 3) MANO finger rotations, relative to the flat hand
            betas          (N, 10)
            pred_cam       (N, 3)        weak perspective (s, tx, ty) in the normalised crop ([-1, 1] across b)
            keypoints_3d   (N, 21, 3)    optional: MANO joints + tips, OpenPose/MediaPipe order, metres

Conventions declared (the operator writes them into the table): hand_pose_convention "flat"; left_hand_mirrored
"true": rotations, betas and keypoints_3d of a left hand are stored as the network gives them, i.e. as the
mirrored right hand in the YZ-mirrored camera frame, and `align` un-mirrors them (R -> M R M, M = diag(-1, 1, 1)).
Image-space fields are always in true image pixels: `box` is the crop box, and `keypoints_2d` projects
keypoints_3d with the full-image perspective camera of WiLoR's demo (cam_crop_to_full), after un-mirroring a left
hand's points (x -> -x) and camera (tx -> -tx):
    f = 5000 / 256 * max(W, H);  tz = 2 f / (b s);  tx' = tx + 2 (cx - W/2) / (b s);  ty' = ty + 2 (cy - H/2) / (b s)
    u = f (x + tx') / (z + tz) + W/2,  v = f (y + ty') / (z + tz) + H/2.
Without keypoints_3d the 21 keypoints come from forward kinematics of the predicted rotations on the body model's
hand (hand_ik.hand_keypoints_fk; mirrored for a left hand, so the field keeps its meaning).
The score is the detection's hand score (the networks give no confidence).
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Mapping

import numpy as np
import torch

from tamaththul3d import schemas
from tamaththul3d.kinematics.rotations import rotmat_to_rotvec
from tamaththul3d.operators.base import FrameBatch, ModelTimer, OperatorContext, OperatorStats
from tamaththul3d.operators.fit.indices import SIDES

from .onnx_common import (IMAGENET_MEAN, IMAGENET_STD, ModelSpec, affine_for_boxes, crop_patches, make_session,
                          onnx_identity, run_batched)

if TYPE_CHECKING:
    import pyarrow as pa

    from ..hand import HandConfig

PATCH = 256
FOCAL_LENGTH = 5000.0          # the networks' training focal length, for a 256 px crop
BBOX_ASPECT = (192, 256)       # (w, h) the ViT backbone sees; boxes are expanded to it before squaring


HAND_SPEC = ModelSpec(
    what="a WiLoR/HaMeR-style hand network",
    config_key="[hand] model_path",
    inputs={"img": ("N", 3, PATCH, PATCH)},
    outputs={"global_orient": ("N", 1, 3, 3), "hand_pose": ("N", 15, 3, 3), "betas": ("N", 10), "pred_cam": ("N", 3)},
    optional_outputs={"keypoints_3d": ("N", 21, 3)},
)


def hand_crop_sides(boxes: np.ndarray, crop_scale: float) -> np.ndarray:
    """Crop side b (N,) px of hand boxes (N, 4): WiLoR's expand_to_aspect_ratio(192:256).max() x crop_scale."""
    w = boxes[:, 2] - boxes[:, 0]
    h = boxes[:, 3] - boxes[:, 1]
    aspect_w, aspect_h = BBOX_ASPECT
    return crop_scale * np.maximum(w * aspect_h / aspect_w, h)


def normalise_patches(patches: np.ndarray) -> np.ndarray:
    """(N, h, w, 3) uint8 RGB -> (N, 3, h, w) float32 with ImageNet mean/std."""
    x = patches.astype(np.float32) / 255.0
    x = (x - IMAGENET_MEAN) / IMAGENET_STD
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))


def anti_aliased_crops(images: np.ndarray, image_ids: np.ndarray, centers: np.ndarray, sides: np.ndarray,
                       flip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Square crops (N, 256, 256, 3) uint8 and their maps (N, 2, 3), blurring first where WiLoR does: when the
    crop shrinks by more than 2.2x, a Gaussian of sigma (b / 256 / 2 - 1) / 2 (b = crop side, px)."""
    import cv2

    maps = affine_for_boxes(centers, np.stack([sides, sides], axis=1), (PATCH, PATCH), flip)
    sigmas = (sides / PATCH / 2.0 - 1.0) / 2.0
    blur = sides / PATCH / 2.0 > 1.1
    if not blur.any():
        return crop_patches(images, image_ids, maps, (PATCH, PATCH)), maps
    out = np.empty((len(maps), PATCH, PATCH, 3), np.uint8)
    for k in range(len(maps)):  # a blur is per crop (its sigma depends on the crop's size)
        src = images[image_ids[k]]
        if blur[k]:
            src = cv2.GaussianBlur(src, (0, 0), sigmaX=float(sigmas[k]))
        out[k] = crop_patches(src[None], np.zeros(1, int), maps[k:k + 1], (PATCH, PATCH))[0]
    return out, maps


def project_full_image(points: np.ndarray, pred_cam: np.ndarray, centers: np.ndarray, sides: np.ndarray,
                       width: int, height: int) -> np.ndarray:
    """WiLoR's cam_crop_to_full then a pinhole projection, for UN-mirrored points and cameras.

    points: (N, K, 3) metres, crop-camera axes; pred_cam: (N, 3) (s, tx, ty); centers: (N, 2) px box centres in
    the full image; sides: (N,) crop side b px; width, height: full image px. Returns (N, K, 2) px.
    """
    focal = FOCAL_LENGTH / PATCH * max(width, height)
    bs = sides * pred_cam[:, 0] + 1e-9
    tz = 2.0 * focal / bs
    tx = pred_cam[:, 1] + 2.0 * (centers[:, 0] - width / 2.0) / bs
    ty = pred_cam[:, 2] + 2.0 * (centers[:, 1] - height / 2.0) / bs
    cam_t = np.stack([tx, ty, tz], axis=-1)[:, None, :]
    p = points + cam_t
    return focal * p[..., :2] / p[..., 2:3] + np.array([width / 2.0, height / 2.0])


class OnnxHandBackend:
    """[hand] backend = "onnx" (see the module docstring)."""

    name = "onnx"
    hand_pose_convention = "flat"
    left_hand_mirrored = "true"

    def __init__(self, config: "HandConfig", context: OperatorContext):
        self.hand_config = config
        self.context = context
        self._heavy: dict[str, Any] = {}

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_heavy": {}}

    def setup(self) -> None:
        cfg = self.hand_config
        session = make_session(cfg.model_path, HAND_SPEC, cfg.providers, cfg.intra_op_threads or None)
        self._heavy = {"session": session, "identity": onnx_identity(cfg.model_path, session),
                       "has_keypoints": "keypoints_3d" in {o.name for o in session.get_outputs()}}
        if not self._heavy["has_keypoints"]:
            from .hand_ik import hand_skeleton
            body_model = self.context.body_model_instance()
            self._heavy["right_skeleton"] = hand_skeleton(body_model, "right")

    def resources(self) -> dict[str, float]:
        from .onnx_common import provider_resources
        return provider_resources(self.hand_config.providers)

    def identity(self) -> dict[str, Any]:
        return {**self._heavy.get("identity", {}), "crop_scale": self.hand_config.crop_scale,
                "hand_pose_convention": self.hand_pose_convention, "left_hand_mirrored": self.left_hand_mirrored}

    def predict(self, frames: FrameBatch, inputs: Mapping[str, "pa.Table"], stats: OperatorStats) -> dict[str, Any]:
        from tamaththul3d.operators.keypoints import rows_for_frames

        if not self._heavy:
            self.setup()
        n = len(frames)
        det = rows_for_frames(inputs["detections"], frames, "detections")
        boxes = np.concatenate([schemas.column_to_numpy(det, f"{s}_hand_box", np.float64) for s in SIDES])
        scores = np.concatenate([schemas.column_to_numpy(det, f"{s}_hand_score", np.float64) for s in SIDES])
        is_left = np.repeat([True, False], n)
        frame_of = np.tile(np.arange(n), 2)
        valid = np.isfinite(boxes).all(axis=1) & (scores > 0)
        valid &= (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
        rows = np.flatnonzero(valid)

        centers = (boxes[rows, :2] + boxes[rows, 2:]) / 2.0          # original px
        sides = hand_crop_sides(boxes[rows], self.hand_config.crop_scale)
        patches, _ = anti_aliased_crops(frames.images, frame_of[rows], centers * frames.scale, sides * frames.scale,
                                        is_left[rows])
        with ModelTimer(stats):
            raw = run_batched(self._heavy["session"], {"img": normalise_patches(patches)},
                              self.hand_config.batch_size)
        global_orient = rotmat_to_rotvec(torch.from_numpy(raw["global_orient"][:, 0].astype(np.float64))).numpy()
        hand_pose = rotmat_to_rotvec(torch.from_numpy(raw["hand_pose"].astype(np.float64))).numpy()
        if self._heavy["has_keypoints"]:
            kp3d = raw["keypoints_3d"].astype(np.float64)
        else:
            from .hand_ik import hand_keypoints_fk
            # The network's frame is a right hand's, mirrored or not, so the right template applies to both.
            kp3d = hand_keypoints_fk(torch.from_numpy(global_orient), torch.from_numpy(hand_pose),
                                     self._heavy["right_skeleton"]).numpy()
        # Un-mirror a left hand for the image projection only: points x -> -x, camera tx -> -tx.
        sign = np.where(is_left[rows], -1.0, 1.0)
        points = kp3d * np.stack([sign, np.ones_like(sign), np.ones_like(sign)], axis=-1)[:, None, :]
        cam = raw["pred_cam"].astype(np.float64) * np.stack([np.ones_like(sign), sign, np.ones_like(sign)], -1)
        kp2d = project_full_image(points, cam, centers, sides, frames.original_width, frames.original_height)

        out: dict[str, Any] = {}
        for side in SIDES:
            pick = (is_left[rows] == (side == "left"))
            frame_rows = frame_of[rows][pick]
            present = np.zeros(n, bool)
            present[frame_rows] = True

            def fill(values: np.ndarray, shape: tuple[int, ...], empty: float) -> np.ndarray:
                col = np.full((n,) + shape, empty, np.float32)
                col[frame_rows] = values[pick].reshape((-1,) + shape)
                return col

            out.update({
                f"{side}_present": present,
                f"{side}_score": fill(scores[rows], (), 0.0),
                f"{side}_global_orient": fill(global_orient, (3,), 0.0),
                f"{side}_hand_pose": fill(hand_pose, (15, 3), 0.0),
                f"{side}_betas": fill(raw["betas"], (10,), 0.0),
                f"{side}_keypoints_3d": fill(kp3d - kp3d[:, :1], (21, 3), np.nan),
                f"{side}_keypoints_2d": fill(kp2d, (21, 2), np.nan),
                f"{side}_box": fill(np.concatenate([centers - sides[:, None] / 2, centers + sides[:, None] / 2], 1),
                                    (4,), np.nan),
            })
        return out
