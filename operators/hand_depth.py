"""Depth from apparent size: each hand's and the head's 3D position in the camera frame, with its uncertainty.

Under the perspective camera (docs/contracts.md), how large a rigid object of known metric size appears says how
far it is. Both objects here are metric models fitted to their landmarks by perspective-n-point
(`kinematics.pnp.solve_pnp`: rotation AND translation, Levenberg-Marquardt, covariance from the Jacobian and the
residuals):
- a hand: the body model's hand (its hand chain with the video's shape, fingertips on the distal bone lines;
  `backends.hand_ik.hand_skeleton`) posed with the hand estimator's articulation (the hands table's finger
  rotations), its 21 points against the hand estimator's 21 2D landmarks; the estimator's wrist rotation starts the
  rotation. The object's origin is the wrist joint. Solving the rotation matters: the ratio of a palm's 2D size to
  its metric size takes a palm seen edge-on for a far one (foreshortening);
- the head: the SMPL-X face (jaw, expression and head rotation from `kinematics.face_fit`, which the align operator
  runs and whose result the aligned table keeps) as its 51 inner iBUG landmarks in the head frame, against the face
  operator's landmarks; the face fit's weak-perspective scale s px/m starts the depth at f / s. The object's origin
  is the head joint.
Both use the same focal length, so the ratio of their depths does not depend on it (to first order in the
objects' depth extent over their distance: the fitted depth of an object's landmarks scales with f).

Every function is vectorised over any leading batch shape `...` (float64 torch); the slow per-frame twin (OpenCV's
solvePnP per frame) is in the tests.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from tamaththul3d.kinematics.pnp import PnPFit, ray_std, solve_pnp
from tamaththul3d.kinematics.rotations import cross_rows

from .fit.camera import fit_translation

#: The hand's 2D size: wrist (MediaPipe 0) to middle-finger knuckle (9), the project's hand-size unit.
HAND_SIZE_LANDMARKS = (0, 9)
#: MediaPipe hand landmarks of the fingertips (thumb, index, middle, ring, pinky).
FINGERTIPS = (4, 8, 12, 16, 20)
#: The hand landmarks that can touch a surface: every finger landmark (tips, and the knuckles a sign may touch
#: with, e.g. the back of bent fingers on the chin), not the wrist.
CONTACT_LANDMARKS = tuple(range(1, 21))


@dataclass
class DepthEstimate:
    """One rigid object per frame, batch shape `...`; NaN where not estimated (`valid` False).

    position_m (..., 3): the object's origin (wrist / head joint) in the camera frame, metres;
    position_cov_m2 (..., 3, 3): its covariance; ray_std_m (...,): its standard deviation along its viewing ray;
    rotmats (..., 3, 3): object -> camera; points_m (..., K, 3): the fitted model points in the camera frame;
    points_ray_std_m (..., K): each point's standard deviation along its own viewing ray;
    centroid_depth_m (...,): the weighted mean depth (z) of the fitted points (the depth the image measures best);
    size_px (...,): the object's size in the image; rms_px (...,): weighted rms reprojection error;
    sigma_px (...,): the residual noise estimate per coordinate the covariance is scaled by.
    """
    position_m: torch.Tensor
    position_cov_m2: torch.Tensor
    ray_std_m: torch.Tensor
    rotmats: torch.Tensor
    points_m: torch.Tensor
    points_ray_std_m: torch.Tensor
    centroid_depth_m: torch.Tensor
    size_px: torch.Tensor
    rms_px: torch.Tensor
    sigma_px: torch.Tensor
    valid: torch.Tensor


def point_covariances(model_points: torch.Tensor, fit: PnPFit) -> torch.Tensor:
    """(..., K, 3, 3) m^2: the covariance of each fitted point R X_k + t, propagated from the pose covariance.

    d P / d (omega, t) = [-(R X) x, I] (left increment), so cov_P = A cov A^T with A (..., K, 3, 6)."""
    rotated = model_points @ fit.rotmats.transpose(-1, -2)
    eye = torch.eye(3, dtype=rotated.dtype).expand(*rotated.shape[:-1], 3, 3)
    d_omega = -cross_rows(rotated, eye).transpose(-1, -2)
    a = torch.cat([d_omega, eye], -1)
    return a @ fit.covariance[..., None, :, :] @ a.transpose(-1, -2)


def object_depth(model_points: torch.Tensor, pixels: torch.Tensor, weights: torch.Tensor, focal: torch.Tensor,
                 principal: torch.Tensor, init_rotmats: torch.Tensor, size_px: torch.Tensor,
                 init_transl: torch.Tensor | None = None, iterations: int = 12) -> DepthEstimate:
    """Fit a rigid metric object to its landmarks and return its depth estimate.

    model_points (..., K, 3) m in the object's frame (origin = the reported position); pixels (..., K, 2) px (NaN:
    unseen); weights (..., K) >= 0; focal, principal (..., 2) px; init_rotmats (..., 3, 3) object -> camera;
    size_px (...,) the object's size in the image (reported only); init_transl (..., 3) m or None (then the
    closed-form translation for the start rotation, `operators.fit.camera.fit_translation`).
    """
    dtype = torch.float64
    model_points, pixels, weights = model_points.to(dtype), pixels.to(dtype), weights.to(dtype)
    focal, principal, init_rotmats = focal.to(dtype), principal.to(dtype), init_rotmats.to(dtype)
    rotated = torch.nan_to_num(model_points) @ torch.nan_to_num(init_rotmats).transpose(-1, -2)
    if init_transl is None:
        init_transl = fit_translation(rotated, pixels, weights, focal, principal)
    # Points without weight in any frame (the face's contour) add nothing to the fit: it runs without them.
    fitted = (weights > 0).reshape(-1, weights.shape[-1]).any(0)
    fitted = fitted if fitted.any() else torch.ones_like(fitted)
    fit = solve_pnp(model_points[..., fitted, :], pixels[..., fitted, :], weights[..., fitted], focal, principal,
                    init_rotmats, init_transl.to(dtype), iterations=iterations)
    points = model_points @ fit.rotmats.transpose(-1, -2) + fit.transl[..., None, :]
    cov_points = point_covariances(model_points, fit)
    w = torch.where(torch.isfinite(pixels).all(-1), weights.clamp_min(0), torch.zeros((), dtype=dtype))
    centroid = (w * points[..., 2]).sum(-1) / w.sum(-1).clamp_min(1e-12)
    valid = torch.isfinite(fit.transl).all(-1)
    return DepthEstimate(position_m=fit.transl, position_cov_m2=fit.transl_covariance,
                         ray_std_m=ray_std(fit.transl, fit.transl_covariance), rotmats=fit.rotmats, points_m=points,
                         points_ray_std_m=ray_std(points, cov_points),
                         centroid_depth_m=torch.where(valid, centroid, torch.full_like(centroid, float("nan"))),
                         size_px=size_px.to(dtype), rms_px=fit.rms_px, sigma_px=fit.sigma_px, valid=valid)


def hand_size_px(landmarks_2d: torch.Tensor) -> torch.Tensor:
    """(...,) px: wrist to middle knuckle of hand landmarks (..., 21, 2) px (MediaPipe order)."""
    a, b = HAND_SIZE_LANDMARKS
    return torch.linalg.vector_norm(landmarks_2d[..., b, :] - landmarks_2d[..., a, :], dim=-1)


def landmarks_in_frame(landmarks_2d: torch.Tensor, width: torch.Tensor, height: torch.Tensor) -> torch.Tensor:
    """(..., K) bool: landmarks (..., K, 2) px that are finite and inside the image of size width, height (...,)."""
    x, y = landmarks_2d[..., 0], landmarks_2d[..., 1]
    return (torch.isfinite(landmarks_2d).all(-1) & (x >= 0) & (y >= 0) & (x <= width[..., None])
            & (y <= height[..., None]))


def hand_depth(hand_points: torch.Tensor, wrist_rotmats: torch.Tensor, landmarks_2d: torch.Tensor,
               in_frame: torch.Tensor, focal: torch.Tensor, principal: torch.Tensor,
               iterations: int = 12) -> DepthEstimate:
    """The hand's depth estimate from its 21 landmarks.

    hand_points: (..., 21, 3) m, MediaPipe order, wrist at the origin, the posed metric hand in its own frame (the
    articulation with the wrist's rotation left out: `backends.hand_ik.hand_keypoints_fk` with a zero global
    orientation); wrist_rotmats (..., 3, 3) the hand estimator's wrist rotation (hand frame -> camera) that
    starts the fit; landmarks_2d (..., 21, 2) px; in_frame (..., 21) bool (landmarks outside the frame get weight
    0); focal, principal (..., 2) px. The position is the wrist's.
    """
    weights = in_frame.to(torch.float64)
    return object_depth(hand_points, landmarks_2d, weights, focal, principal, wrist_rotmats,
                        hand_size_px(landmarks_2d.to(torch.float64)), iterations=iterations)


def head_start(face_scale: torch.Tensor, face_transl_px: torch.Tensor, focal: torch.Tensor,
               principal: torch.Tensor) -> torch.Tensor:
    """(..., 3) m: the head joint's position that starts the head's fit, from the face fit's weak camera.

    face_scale (...,) px/m and face_transl_px (..., 2 or 3) px (x, y used: where the head joint projects) of
    `kinematics.face_fit.FaceFit`: a weak camera of scale s is the pinhole at depth z = f / s (mean of fx, fy)."""
    depth = focal.mean(-1) / face_scale
    xy = (face_transl_px[..., :2] - principal) / focal * depth[..., None]
    return torch.cat([xy, depth[..., None]], -1)


def head_depth(face_points: torch.Tensor, head_rotmats: torch.Tensor, face_landmarks_2d: torch.Tensor,
               weights: torch.Tensor, face_scale: torch.Tensor, face_transl_px: torch.Tensor,
               focal: torch.Tensor, principal: torch.Tensor, size_px: torch.Tensor,
               iterations: int = 12) -> DepthEstimate:
    """The head's depth estimate from the fitted SMPL-X face.

    face_points: (..., K, 3) m, the face model's landmarks in the head frame (model axes, origin at the head joint:
    `kinematics.face_fit.face_landmarks_local` with the fit's jaw and expression); head_rotmats (..., 3, 3) the face
    fit's head rotation (head frame -> camera); face_landmarks_2d (..., K, 2) px the observed landmarks;
    weights (..., K); face_scale (...,), face_transl_px (..., 2 or 3) the face fit's weak camera (`head_start`);
    focal, principal (..., 2) px; size_px (...,) the face's size in the image (reported). The position is the head
    joint's.
    """
    start = head_start(face_scale.to(torch.float64), face_transl_px.to(torch.float64), focal.to(torch.float64),
                       principal.to(torch.float64))
    return object_depth(face_points, face_landmarks_2d, weights, focal, principal, head_rotmats, size_px,
                        init_transl=start, iterations=iterations)
