"""Depth from apparent size: each hand's and the head's 3D position in the camera frame, with its uncertainty.

Under the perspective camera (docs/contracts.md), how large a rigid object of known metric size appears says how
far it is. Both objects here are metric models fitted to their landmarks by perspective-n-point
(`kinematics.pnp.solve_pnp`: rotation AND translation, Levenberg-Marquardt, covariance from the Jacobian and the
residuals):
- a hand: the body model's hand (its hand chain with the signer's shape, fingertips on the distal bone lines;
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

A hand's model points are not exact: its articulation is the hand estimator's, off by some degrees per finger
joint, so a fingertip's model position is off by that angle times its distance from the joints that move it
(`articulation_levers_m2`). Fitting a rigid model with such errors to the image biases the depth FARTHER (the
errors-in-variables bias of a scale fit: a model with random shape errors is "larger" than the object it fits, by
their variance over its spread; a few percent of the depth for a hand). So the hand is fitted with each landmark
weighted by its precision, pixel noise a plus model error b (s L_k)^2 (s px per metre at the hand, L_k^2 the
landmark's levers), both per signer segment and side from the residuals of the fit before (`landmark_precisions`):
the palm's points (no articulation between them and the wrist) carry the depth, the fingertips the rotation
only as far as they agree.

Every function is vectorised over any leading batch shape `...` (float64 torch); the slow per-frame twin (OpenCV's
solvePnP per frame) is in the tests.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from tamaththul3d.kinematics.pnp import PnPFit, project_points, ray_std, solve_pnp
from tamaththul3d.kinematics.rotations import cross_rows
from tamaththul3d.kinematics.skeleton import descendant_mask

from .fit.camera import fit_translation
from .fit.indices import HAND21_PARENTS, MEDIAPIPE_FROM_HAND21

#: The hand's 2D size: wrist (MediaPipe 0) to middle-finger knuckle (9), the project's hand-size unit.
HAND_SIZE_LANDMARKS = (0, 9)
#: MediaPipe hand landmarks of the fingertips (thumb, index, middle, ring, pinky).
FINGERTIPS = (4, 8, 12, 16, 20)
#: The hand landmarks that can touch a surface: every finger landmark (tips, and the knuckles a sign may touch
#: with, e.g. the back of bent fingers on the chin), not the wrist.
CONTACT_LANDMARKS = tuple(range(1, 21))


def _articulated_ancestors() -> np.ndarray:
    """(21, 21) 0/1, MediaPipe order: [k, j] = 1 where the rotation of finger joint j moves landmark k (j an
    ancestor of k in the hand tree; neither the wrist, whose rotation the fit solves, nor k itself)."""
    moves = descendant_mask(HAND21_PARENTS)                       # [k, j]: k hangs below j (k included), hand21
    moves[:, 0] = 0.0                                             # the wrist's rotation is the fit's own
    np.fill_diagonal(moves, 0.0)                                  # a joint's rotation does not move the joint
    order = list(MEDIAPIPE_FROM_HAND21)
    return moves[np.ix_(order, order)]


#: MediaPipe hand landmark k is moved by the rotations of the finger joints j with ARTICULATED_ANCESTORS[k, j] = 1.
ARTICULATED_ANCESTORS = _articulated_ancestors()
#: A video's side needs this many frames with all 21 landmarks in the frame for its own landmark precisions;
#: with fewer it takes those of the whole batch (and with fewer there too, equal weights).
PRECISION_MIN_FRAMES = 10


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


def articulation_levers_m2(hand_points: torch.Tensor) -> torch.Tensor:
    """(..., 21) m^2: for each landmark of posed hands (..., 21, 3) m (MediaPipe order), the sum of its squared
    distances from the finger joints whose rotation moves it (`ARTICULATED_ANCESTORS`): a rotation error of
    sigma rad at each of those joints moves it by about sigma * sqrt(that sum)."""
    ancestors = torch.as_tensor(ARTICULATED_ANCESTORS, dtype=hand_points.dtype)
    d2 = ((hand_points[..., :, None, :] - hand_points[..., None, :, :]) ** 2).sum(-1)      # (..., 21, 21)
    return (d2 * ancestors).sum(-1)


def landmark_precisions(fit: DepthEstimate, pixels: torch.Tensor, in_frame: torch.Tensor,
                        levers_m2: torch.Tensor, focal: torch.Tensor, principal: torch.Tensor,
                        groups: torch.Tensor) -> torch.Tensor:
    """(N, K) relative precisions of each frame's landmarks: a / (a + b (s L_k)^2), 1 for a landmark the
    articulation does not move.

    fit: the last fit of N frames' K landmarks; pixels (N, K, 2) px; in_frame (N, K) bool; levers_m2 (N, K) m^2
    (`articulation_levers_m2`); focal, principal (N, 2) px; groups (N,) int64 (a signer segment's side: one hand, one
    estimator, one articulation error level). s = f / z px per metre at the fitted hand. Per group, a (px^2, the
    landmarks' own noise) and b (rad^2, the articulation's) are the least-squares line through the K points
    (median over frames of (s L_k)^2, median over frames of the squared residual per coordinate) of the frames
    whose fit is valid with every landmark in the frame; a group with fewer than PRECISION_MIN_FRAMES such frames
    takes the line of all groups together. The medians make a frame whose palm was fitted the wrong way round
    (a hand estimator's flip) count as one frame. The residuals of a fit understate its model errors (the fit
    absorbs part of them), so the line is drawn again from the refit (`hand_depth`'s passes)."""
    dtype = pixels.dtype
    res2 = ((project_points(fit.points_m, focal, principal) - pixels) ** 2).sum(-1) / 2      # (N, K) px^2
    lever_px2 = (focal.mean(-1) / fit.position_m[..., 2])[..., None] ** 2 * levers_m2       # (N, K) px^2 / rad^2
    usable = fit.valid & in_frame.all(-1) & torch.isfinite(res2).all(-1) & torch.isfinite(lever_px2).all(-1)

    def line(rows: torch.Tensor) -> tuple[float, float] | None:
        if int(rows.sum()) < PRECISION_MIN_FRAMES:
            return None
        y, x = res2[rows].median(0).values, lever_px2[rows].median(0).values
        design = torch.stack([torch.ones_like(x), x], -1)
        a, b = torch.linalg.lstsq(design, y[:, None]).solution[:, 0].tolist()
        if b <= 0.0:                              # no articulation error the residuals show: equal precisions
            return 1.0, 0.0
        if a <= 0.0:                              # the landmarks' own noise below what the line resolves
            a = 1e-3 * float(y.mean())
        return a, b

    pooled = line(usable)
    precision = torch.ones_like(res2)
    for g in torch.unique(groups).tolist():      # one line per segment's side, not per frame
        members = groups == g
        coef = line(usable & members) or pooled
        if coef is not None:
            a, b = coef
            precision[members] = a / (a + b * torch.nan_to_num(lever_px2[members], nan=0.0))
    return precision.to(dtype)


def hand_depth(hand_points: torch.Tensor, wrist_rotmats: torch.Tensor, landmarks_2d: torch.Tensor,
               in_frame: torch.Tensor, focal: torch.Tensor, principal: torch.Tensor,
               iterations: int = 12, groups: torch.Tensor | None = None, precision_passes: int = 2,
               ) -> DepthEstimate:
    """The hand's depth estimate from its 21 landmarks.

    hand_points: (N, 21, 3) m, MediaPipe order, wrist at the origin, the posed metric hand in its own frame (the
    articulation with the wrist's rotation left out: `backends.hand_ik.hand_keypoints_fk` with a zero global
    orientation); wrist_rotmats (N, 3, 3) the hand estimator's wrist rotation (hand frame -> camera) that
    starts the fit; landmarks_2d (N, 21, 2) px; in_frame (N, 21) bool (landmarks outside the frame get weight
    0); focal, principal (N, 2) px; groups (N,) int64 the frames' signer segments (None: one); precision_passes:
    refits with the landmarks weighted by `landmark_precisions` of the fit before (0: equal weights). The
    position is the wrist's.
    """
    f64 = torch.float64
    hand_points, landmarks_2d, focal, principal = (a.to(f64) for a in (hand_points, landmarks_2d, focal, principal))
    wrist_rotmats = wrist_rotmats.to(f64)
    seen = in_frame.to(f64)
    size = hand_size_px(landmarks_2d)
    # The closed-form translation at the estimator's rotation starts the first fit, and every refit of a frame
    # whose fit before failed.
    start_transl = fit_translation(torch.nan_to_num(hand_points) @ torch.nan_to_num(wrist_rotmats).transpose(-1, -2),
                                   landmarks_2d, seen, focal, principal)
    est = object_depth(hand_points, landmarks_2d, seen, focal, principal, wrist_rotmats, size,
                       init_transl=start_transl, iterations=iterations)
    if precision_passes <= 0:
        return est
    groups = torch.zeros(hand_points.shape[0], dtype=torch.int64) if groups is None else groups
    levers = articulation_levers_m2(hand_points)
    for _ in range(precision_passes):            # each pass draws the precision line from the refit before
        weights = seen * landmark_precisions(est, landmarks_2d, in_frame, levers, focal, principal, groups)
        ok = est.valid
        est = object_depth(hand_points, landmarks_2d, weights, focal, principal,
                           torch.where(ok[:, None, None], est.rotmats, wrist_rotmats), size,
                           init_transl=torch.where(ok[:, None], est.position_m, start_transl), iterations=iterations)
    return est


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
