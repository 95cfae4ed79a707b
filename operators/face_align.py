"""The face part of `align`: jaw, expression and eyes from the face operator, and a head consistent with the face.

For every frame of a shard at once (`align_face`):
1. the SMPL-X face is fitted to the face operator's landmarks (kinematics/face_fit.py: 68 iBUG points from the
   MediaPipe mesh, the body estimator's betas), giving jaw_pose, expression and the head's global rotation;
2. a fit counts (face_valid, face_source "face_operator") where a face was found and its landmarks reproject
   within `[face] max_fit_error` of the face box; elsewhere jaw, expression and eyes are NEUTRAL (zeros) and
   face_source says why ("missing", "poor_fit", or "disabled" with `[face] enabled = false`), never noise;
3. eye poses from the iris: the non-manual gaze angles (face_features.py) as rotations of the eye joints
   (`kinematics.face_fit.eye_rotvecs`), zero where no iris was seen;
4. the fit's head rotation, which a weak-perspective camera measures relative to the head's viewing ray, is turned
   into the camera frame (`kinematics.rotations.viewing_ray_rotmats` at the fitted head joint's pixel, with the
   body table's pinhole; a weak-only body camera stands for the pinhole at the pelvis's depth,
   `operators.fit.camera.table_camera`);
5. the head and neck are made consistent with the face: the correction C = R_face G_head^T is split between the neck
   (C^a, a = `[face] neck_share`, applied to the neck's global rotation) and the head (the rest), so that the head's
   global rotation equals the face fit's exactly while the torso stays where the body estimator put it.
With `[face] source = "body"` the body estimator's own jaw and expression are kept (face_source "body_estimator").
"""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import torch

from tamaththul3d import schemas
from tamaththul3d.schemas.faces import neutral_face_columns  # noqa: F401  (align and tests use it from here)
from tamaththul3d.kinematics.face_fit import (
    FaceFit, FaceFitSettings, eye_rotvecs, face_model_from_body_model, fit_face_in_chunks, reprojection_error,
)
from tamaththul3d.kinematics.face_landmarks import mediapipe_to_ibug68
from tamaththul3d.kinematics.fk import local_to_global
from tamaththul3d.kinematics.rotations import rotmat_to_rotvec, rotvec_to_rotmat, viewing_ray_rotmats
from tamaththul3d.kinematics.skeleton import HEAD, NECK, PELVIS, SPINE1, SPINE2, SPINE3

from .face_features import NMM_SCALARS, NMM_VECTORS
from .fit.temporal import segment_groups

if TYPE_CHECKING:
    from .face import FaceConfig

#: pelvis -> spine1 -> spine2 -> spine3 -> neck -> head, and their parents within that chain.
HEAD_CHAIN = (PELVIS, SPINE1, SPINE2, SPINE3, NECK, HEAD)
HEAD_CHAIN_PARENTS = (-1, 0, 1, 2, 3, 4)


def fit_settings(face: "FaceConfig") -> FaceFitSettings:
    return FaceFitSettings(num_expression=face.num_expression, iterations=face.iterations,
                           landmark_noise_m=face.landmark_noise_m, expression_std=face.expression_prior_std,
                           jaw_std_rad=tuple(float(np.deg2rad(v)) for v in face.jaw_prior_std_deg),
                           contour_weight=face.contour_weight, depth_weight=face.depth_weight)


def head_rotmats(global_orient: torch.Tensor, body_pose: torch.Tensor) -> torch.Tensor:
    """Global rotations (N, 6, 3, 3) of HEAD_CHAIN (camera frame) from global_orient (N, 3), body_pose (N, 21, 3)."""
    local = rotvec_to_rotmat(torch.cat([global_orient[:, None], body_pose[:, [j - 1 for j in HEAD_CHAIN[1:]]]], 1))
    return local_to_global(local, HEAD_CHAIN_PARENTS)


def match_head(global_orient: torch.Tensor, body_pose: torch.Tensor, target: torch.Tensor, use: torch.Tensor,
               neck_share: float) -> torch.Tensor:
    """body_pose (N, 21, 3) with new neck and head rotations where `use` (N,) so that the head's global rotation
    equals target (N, 3, 3) (camera frame); the correction is split neck_share : 1 - neck_share (module docstring)."""
    glob = head_rotmats(global_orient, body_pose)
    spine3, neck, head = glob[:, 3], glob[:, 4], glob[:, 5]
    correction = target @ head.transpose(-1, -2)
    neck_new = rotvec_to_rotmat(neck_share * rotmat_to_rotvec(correction)) @ neck
    neck_local = spine3.transpose(-1, -2) @ neck_new
    head_local = neck_new.transpose(-1, -2) @ target
    out = body_pose.clone()
    keep = use[:, None]
    out[:, NECK - 1] = torch.where(keep, rotmat_to_rotvec(neck_local), body_pose[:, NECK - 1])
    out[:, HEAD - 1] = torch.where(keep, rotmat_to_rotvec(head_local), body_pose[:, HEAD - 1])
    return out


def align_face(params: dict[str, np.ndarray], body_valid: np.ndarray, faces: pa.Table | None, body_model: Any,
               face: "FaceConfig", camera: tuple[np.ndarray, np.ndarray] | None = None,
               segments: np.ndarray | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The face part of align (module docstring).

    params: `operators.align.read_params` arrays (float64; global_orient (N, 3), body_pose (N, 21, 3), jaw_pose (N, 3),
    betas (N, 10), expression (N, 10), ...); body_valid (N,); faces: the face operator's table for the same frames
    (None: no face operator ran; the body estimator's face is kept, as before the face operator existed).
    camera: (focal (N, 2), principal (N, 2)) px of the frames' pinhole; None, or a row that is not finite, keeps
    the fit's rotation as the camera's (a face on the optical axis). segments (N,) int: the signer segment within
    each video (one face shape per segment; None: one per video).
    Returns (params with jaw_pose, expression and body_pose replaced, the face columns of the aligned table).
    """
    n = len(body_valid)
    params = dict(params)
    if faces is None or face.source == "body":
        cols = {**neutral_face_columns(n, "body_estimator"), **face_fit_columns(None, np.zeros(n, bool))}
        cols["face_valid"] = np.asarray(body_valid, bool).copy()
        if faces is not None:
            cols.update(_copied_face_columns(faces))
        return params, cols
    if not face.enabled:
        params["jaw_pose"] = np.zeros_like(params["jaw_pose"])
        params["expression"] = np.zeros_like(params["expression"])
        return params, {**neutral_face_columns(n, "disabled"), **face_fit_columns(None, np.zeros(n, bool))}

    detected = faces.column("face_detected").to_numpy(zero_copy_only=False).astype(bool)
    score = faces.column("face_score").to_numpy(zero_copy_only=False).astype(np.float64)
    lm = schemas.column_to_numpy(faces, "face_landmarks_3d", np.float64)                  # (N, 478, 3) px
    observed = torch.from_numpy(mediapipe_to_ibug68(lm))
    conf = torch.from_numpy(np.where(detected, np.clip(score, 0, 1), 0.0)[:, None].repeat(68, 1))
    fm = face_model_from_body_model(body_model, num_expression=face.num_expression)
    betas = per_segment_median(params["betas"], faces.column("video_id").to_numpy(zero_copy_only=False),
                               np.asarray(body_valid, bool), segments)
    fit = fit_face_in_chunks(fm, observed, conf, torch.from_numpy(betas), fit_settings(face))
    if camera is not None:
        fit = dataclasses.replace(fit, head_rotmats=camera_frame_head(fit, *camera))
    box = schemas.column_to_numpy(faces, "face_box", np.float64)
    box_size = np.sqrt(np.clip(box[:, 2] - box[:, 0], 0, None) * np.clip(box[:, 3] - box[:, 1], 0, None))
    error = reprojection_error(fit.landmarks_2d, observed[..., :2], conf, torch.from_numpy(box_size)).numpy()
    finite = np.isfinite(error) & torch.isfinite(fit.expression).all(1).numpy() \
        & torch.isfinite(fit.jaw_rotvecs).all(1).numpy()
    valid = detected & finite & (error <= face.max_fit_error)
    source = np.where(valid, "face_operator", np.where(detected & finite, "poor_fit", "missing"))

    expression = np.zeros_like(params["expression"])
    e = min(fit.expression.shape[1], expression.shape[1])
    expression[:, :e] = np.where(valid[:, None], fit.expression[:, :e].numpy(), 0.0)
    params["expression"] = expression
    params["jaw_pose"] = np.where(valid[:, None], fit.jaw_rotvecs.numpy(), 0.0)
    use_head = torch.from_numpy(valid & np.asarray(body_valid, bool))
    params["body_pose"] = match_head(torch.from_numpy(params["global_orient"]),
                                     torch.from_numpy(params["body_pose"]), fit.head_rotmats.to(torch.float64),
                                     use_head, face.neck_share).numpy()

    cols = neutral_face_columns(n, "missing")
    cols.update(_copied_face_columns(faces))
    max_angle = float(np.deg2rad(face.max_gaze_deg))
    for side, key in (("left", "leye_pose"), ("right", "reye_pose")):
        gaze = cols[f"nmm_gaze_{side}"].astype(np.float64)                               # (N, 2) yaw, pitch
        ok = valid & np.isfinite(gaze).all(1)
        offsets = torch.from_numpy(np.sin(np.nan_to_num(gaze)) * face.eyeball_radius_m)
        rv = eye_rotvecs(offsets, face.eyeball_radius_m, max_angle).numpy()
        cols[key] = np.where(ok[:, None], rv, 0.0).astype(np.float32)
    cols["face_source"] = source.tolist()
    cols["face_valid"] = valid
    cols["face_fit_error"] = pa.array(np.where(detected & finite, error, np.nan).astype(np.float32),
                                      mask=~(detected & finite))
    cols.update(face_fit_columns(fit, detected & finite))
    return params, cols


def camera_frame_head(fit: FaceFit, focal: np.ndarray, principal: np.ndarray) -> torch.Tensor:
    """(N, 3, 3) the fit's head rotations in the camera frame: R_ray R_fit, R_ray the rotation onto the viewing ray
    of the fitted head joint's pixel (fit.transl x, y) under the pinhole focal, principal (N, 2) px; R_fit where
    the pixel or the camera is not finite."""
    focal_t, principal_t = torch.from_numpy(np.asarray(focal, np.float64)), torch.from_numpy(np.asarray(principal,
                                                                                                   np.float64))
    pixel = fit.transl[:, :2].to(torch.float64)
    ok = torch.isfinite(pixel).all(-1) & torch.isfinite(focal_t).all(-1) & torch.isfinite(principal_t).all(-1) \
        & (focal_t > 0).all(-1)
    ray = viewing_ray_rotmats(torch.where(ok[:, None], pixel, 0.0), torch.where(ok[:, None], focal_t, 1.0),
                              torch.where(ok[:, None], principal_t, 0.0))
    rot = fit.head_rotmats.to(torch.float64)
    return torch.where(ok[:, None, None], ray @ rot, rot).to(fit.head_rotmats.dtype)


def head_onto_focal(global_orient: torch.Tensor, body_pose: torch.Tensor, head_px: torch.Tensor,
                    focal_from: torch.Tensor, focal_to: torch.Tensor, principal: torch.Tensor, use: torch.Tensor,
                    neck_share: float) -> torch.Tensor:
    """body_pose (N, 21, 3) with the head's global rotation carried from one pinhole to another where `use` (N,):
    R_ray(focal_to) R_ray(focal_from)^T G_head, the viewing rays at head_px (N, 2) px (the face fit's head joint,
    `camera_frame_head`), split between neck and head as `match_head` splits it. focal_from, focal_to,
    principal (N, 2) px. A fit that re-estimates the focal length keeps the head where the face fit saw it."""
    turn = viewing_ray_rotmats(head_px, focal_to, principal) @ viewing_ray_rotmats(head_px, focal_from,
                                                                                   principal).transpose(-1, -2)
    head = head_rotmats(global_orient, body_pose)[:, 5]
    return match_head(global_orient, body_pose, turn @ head, use, neck_share)


def face_fit_columns(fit: FaceFit | None, keep: np.ndarray) -> dict[str, np.ndarray]:
    """The aligned table's face-fit columns (schemas/aligned.py FACE_FIT_FIELDS): the fit's head rotation (N, 3)
    rad, scale (N,) px/m and image translation (N, 2) px where `keep` (N,) bool, NaN elsewhere (and everywhere
    without a fit)."""
    n = len(keep)
    if fit is None:
        return {"face_fit_head_orient": np.full((n, 3), np.nan, np.float32),
                "face_fit_scale": np.full(n, np.nan, np.float32),
                "face_fit_transl_px": np.full((n, 2), np.nan, np.float32)}
    ok = keep & torch.isfinite(fit.head_rotmats).all((-1, -2)).numpy() & torch.isfinite(fit.scale).numpy() \
        & torch.isfinite(fit.transl[:, :2]).all(-1).numpy()
    orient = rotmat_to_rotvec(torch.nan_to_num(fit.head_rotmats.to(torch.float64))).numpy()
    return {"face_fit_head_orient": np.where(ok[:, None], orient, np.nan).astype(np.float32),
            "face_fit_scale": np.where(ok, fit.scale.numpy(), np.nan).astype(np.float32),
            "face_fit_transl_px": np.where(ok[:, None], fit.transl[:, :2].numpy(), np.nan).astype(np.float32)}


def per_segment_median(betas: np.ndarray, video_ids: np.ndarray, valid: np.ndarray,
                       segments: np.ndarray | None = None) -> np.ndarray:
    """(N, B) betas replaced by their median over the valid frames of each video's segment (all its frames where
    none is valid); segments (N,) int the signer segment within each video (aligned's signer_segment; None: one
    per video).

    The face's geometry (jaw length, face size) depends on the shape, and a body estimator's per-frame betas jitter;
    one shape per signer is what the smoother ends with too. The loop is over segments, not frames."""
    out = np.array(betas, np.float64)
    groups = segment_groups(video_ids, segments)
    for g in np.unique(groups):
        rows = groups == g
        use = rows & valid if (rows & valid).any() else rows
        out[rows] = np.median(betas[use], axis=0)
    return out


def _copied_face_columns(faces: pa.Table) -> dict[str, Any]:
    """Score and non-manual features of the faces table, as aligned-table columns."""
    out: dict[str, Any] = {"face_score": faces.column("face_score").to_numpy(zero_copy_only=False).astype(np.float32)}
    for k in NMM_SCALARS:
        out[k] = faces.column(k).to_numpy(zero_copy_only=False).astype(np.float32)
    for k in NMM_VECTORS:
        out[k] = schemas.column_to_numpy(faces, k, np.float32)
    return out
