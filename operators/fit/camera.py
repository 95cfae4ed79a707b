"""The run's camera: the paper's weak perspective, or a perspective pinhole for phone video.

Config `body.camera`:
- `weak_perspective` (the paper's): u = s x + tx, v = s y + ty with `camera_weak_perspective` (s px/m, tx, ty), for
  camera-frame points (transl applied). Depth does not change the image: a hand reaching towards the camera
  keeps its size, which fails at close range (selfie video: the signer's hand is drawn far smaller than seen).
- `perspective`: u = fx x / z + cx, v = fy y / z + cy with `camera_focal_px` (fx, fy) and `camera_principal_px`
  (cx, cy), the same points. The focal length comes from the body estimator when it gives one (SMPLer-X-style
  ONNX: its virtual camera scaled to the full image), else from `body.fov_deg`, the field of view along the
  image's LONGER side: f = max(W, H) / (2 tan(fov / 2)). Default 69.4 degrees: a phone's main camera, 26 mm
  full-frame-equivalent focal length (the common main-camera spec of current phones; 2 atan(18 / 26) over the
  36 mm side); front cameras are 22-26 mm equivalent (72-78 degrees).
In both, `camera_weak_perspective` is kept consistent: s = f / (pelvis depth), (tx, ty) = the principal point, so
that the paper's weak projection is the perspective one linearised at the pelvis's depth.

`perspective` is the default: with `refine.joints = "arms"`, which estimates one focal length per video from how large
the hands are seen against how far the arm can reach (operators/fit/arm_fit.py), the pinhole puts the hands where
they are seen and lowers every 3D error on the synthetic ground truth (docs/decisions.md). `weak_perspective` stays
for body estimators that only give a weak camera and for the paper's setting.

Every function is vectorised over frames and keeps dtype.
"""
from __future__ import annotations

import math
from typing import Literal

import numpy as np
import pyarrow as pa
import torch

from tamaththul3d import schemas
from tamaththul3d.kinematics.rotations import project_perspective, project_weak_perspective

CameraModel = Literal["weak_perspective", "perspective"]
CAMERA_MODELS: tuple[str, ...] = ("weak_perspective", "perspective")
#: [body] fov_deg's default: PHONE_FOV_DEG to the 0.1 degree the config states it in.
DEFAULT_FOV_DEG = 69.4
#: The run's camera unless [body] camera says otherwise: phone video is filmed at close range (the module docstring).
DEFAULT_CAMERA: CameraModel = "perspective"
#: A phone main camera: 26 mm full-frame-equivalent focal length -> 69.4 degrees along the 36 mm (long) side.
PHONE_FOV_DEG = 2.0 * math.degrees(math.atan(18.0 / 26.0))
#: Points are never projected from closer than this (metres): a joint at or behind the camera is an error.
MIN_DEPTH_M = 0.05


def focal_from_fov(width: float, height: float, fov_deg: float) -> float:
    """Focal length (px) of a pinhole whose field of view along the longer image side is `fov_deg` degrees."""
    if not 1.0 <= fov_deg <= 170.0:
        raise ValueError(f"fov_deg must be in [1, 170] degrees, got {fov_deg}")
    return max(width, height) / (2.0 * math.tan(math.radians(fov_deg) / 2.0))


def project(points: torch.Tensor, weak: torch.Tensor, focal: torch.Tensor, principal: torch.Tensor,
            model: CameraModel) -> torch.Tensor:
    """(..., J, 2) px: camera-frame points (..., J, 3) metres (transl applied) through the run's camera.

    weak: (..., 3) (s px/m, tx, ty); focal, principal: (..., 2) px (used by `perspective` only).
    """
    if model == "weak_perspective":
        return project_weak_perspective(points, weak)
    if model == "perspective":
        return project_perspective(points, focal, principal, min_depth=MIN_DEPTH_M)
    raise ValueError(f"unknown camera model {model!r}; choose one of {CAMERA_MODELS}")


def pixel_jacobian(points: torch.Tensor, cam: torch.Tensor, focal: torch.Tensor | None, camera: CameraModel,
                   min_depth: float = MIN_DEPTH_M, zero_clamped: bool = True) -> torch.Tensor:
    """d u / d p (..., K, 2, 3) px/m of the projection at camera-frame points (..., K, 3) m; cam (..., 3)
    (s, tx, ty), focal (..., 2) px (perspective only).

    Perspective: u = f x / z + c, so du/dp = (f / z) [[1, 0, -x / z], [0, 1, -y / z]] at z clamped to min_depth.
    zero_clamped: where the depth is clamped the projection does not move with z, so its z column is 0 (`project`,
    whose depth floor is MIN_DEPTH_M); False keeps -f x / z^2 there, for a fit whose own depth guard keeps its
    points in front of the camera."""
    if camera == "weak_perspective":
        rows = torch.zeros(points.shape[:-1] + (2, 3), dtype=points.dtype)
        s = cam[..., None, 0].expand(points.shape[:-1])
        rows[..., 0, 0] = s
        rows[..., 1, 1] = s
        return rows
    z = points[..., 2].clamp_min(min_depth)
    fx, fy = focal[..., None, 0] / z, focal[..., None, 1] / z
    zero = torch.zeros_like(z)
    if not zero_clamped:
        return torch.stack([torch.stack([fx, zero, -fx * points[..., 0] / z], -1),
                            torch.stack([zero, fy, -fy * points[..., 1] / z], -1)], -2)
    in_front = (points[..., 2] > min_depth).to(points.dtype)                          # clamped depth: no z gradient
    return torch.stack([torch.stack([fx, zero, -fx * points[..., 0] / z * in_front], -1),
                        torch.stack([zero, fy, -fy * points[..., 1] / z * in_front], -1)], -2)


def backproject(pixels: np.ndarray, depth_m: np.ndarray, weak: np.ndarray, focal: np.ndarray, principal: np.ndarray,
                model: CameraModel) -> np.ndarray:
    """(..., 3) m: the camera-frame points at depth `depth_m` (...,) that `project` draws at `pixels` (..., 2) px,
    the inverse of `project` along each pixel's viewing ray. weak: (..., 3) (s px/m, tx, ty); focal, principal:
    (..., 2) px (`perspective` only, which needs depth_m > 0)."""
    pixels, depth_m = np.asarray(pixels, np.float64), np.asarray(depth_m, np.float64)
    if model == "weak_perspective":
        xy = (pixels - weak[..., 1:]) / weak[..., :1]
    elif model == "perspective":
        xy = (pixels - principal) / focal * depth_m[..., None]
    else:
        raise ValueError(f"unknown camera model {model!r}; choose one of {CAMERA_MODELS}")
    return np.concatenate((xy, depth_m[..., None]), axis=-1)


def table_camera(table: pa.Table) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(weak (N, 3), focal (N, 2), principal (N, 2)) float64 of a table; a null perspective camera becomes the
    weak camera's equivalent at the pelvis depth (f = s z, principal = (tx, ty))."""
    weak = schemas.column_to_numpy(table, "camera_weak_perspective", np.float64)
    focal = schemas.column_to_numpy(table, "camera_focal_px", np.float64)
    principal = schemas.column_to_numpy(table, "camera_principal_px", np.float64)
    z = schemas.column_to_numpy(table, "transl", np.float64)[:, 2]
    missing = ~np.isfinite(focal).all(-1)
    focal[missing] = (weak[missing, :1] * z[missing, None]).repeat(2, axis=1)
    principal[missing] = weak[missing, 1:]
    return weak, focal, principal


def fit_translation(points: torch.Tensor, pixels: torch.Tensor, weights: torch.Tensor, focal: torch.Tensor,
                    principal: torch.Tensor, iterations: int = 3) -> torch.Tensor:
    """Perspective translation t (..., 3) m that best puts points + t on pixels, in closed form per iteration.

    points: (..., K, 3) m, camera-frame orientation, before translation; pixels (..., K, 2) px (NaN where unseen,
    weight 0 there); weights (..., K) >= 0; focal, principal (..., 2) px.
    With a = (u - cx) / fx, b = (v - cy) / fy the projection equations x + tx = a (z + tz), y + ty = b (z + tz)
    are LINEAR in t (the DLT of a pure translation); weighted least squares gives t, and `iterations` rounds of
    reweighting by 1 / (z + tz)^2 turn the algebraic error into the reprojection error (the pixel residual is
    f / depth times the metric one). Returns NaN where fewer than two points carry weight.
    """
    dtype = points.dtype
    uv = torch.nan_to_num(pixels.to(dtype))
    a = (uv[..., 0] - principal[..., None, 0]) / focal[..., None, 0]
    b = (uv[..., 1] - principal[..., None, 1]) / focal[..., None, 1]
    w = weights.to(dtype).clamp_min(0)
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    one, zero = torch.ones_like(a), torch.zeros_like(a)
    # Rows per point: [1, 0, -a] t = a z - x ; [0, 1, -b] t = b z - y
    rows = torch.stack([torch.stack([one, zero, -a], -1), torch.stack([zero, one, -b], -1)], -2)   # (..., K, 2, 3)
    rhs = torch.stack([a * z - x, b * z - y], -1)                                                  # (..., K, 2)
    t = torch.zeros(*points.shape[:-2], 3, dtype=dtype, device=points.device)
    scale = torch.ones_like(w)
    for _ in range(max(iterations, 1)):  # reweighting rounds, never frames
        ww = (w * scale)[..., None, None]
        ata = (rows.transpose(-1, -2) @ (ww * rows)).sum(-3)
        atb = (rows.transpose(-1, -2) @ (ww[..., 0] * rhs)[..., None]).sum(-3)[..., 0]
        ok = (w > 0).sum(-1) >= 2
        eye = torch.eye(3, dtype=dtype, device=points.device)
        t = torch.linalg.solve(torch.where(ok[..., None, None], ata, eye) + 1e-12 * eye,
                               torch.where(ok[..., None], atb, torch.zeros_like(atb)))
        depth = (z + t[..., None, 2]).clamp_min(MIN_DEPTH_M)
        scale = 1.0 / depth ** 2
    return torch.where(ok[..., None], t, torch.full_like(t, float("nan")))


def fit_weak_perspective(points: torch.Tensor, pixels: torch.Tensor, weights: torch.Tensor
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Weighted least-squares weak-perspective camera: minimise sum_k w_k |s (x_k, y_k) + (tx, ty) - (u_k, v_k)|^2.

    points: (T, K, 3) metres, camera-frame orientation (only x, y are used); pixels: (T, K, 2) px; weights: (T, K)
    >= 0 (NaN pixels must carry weight 0). Returns (s (T,) px/m, tx (T,), ty (T,)) px; s is NaN where the weights
    sum to 0 or the points have no spread (the caller substitutes a nominal camera).
    Closed form: with weighted means xm, um, s = sum w (x - xm).(u - um) / sum w |x - xm|^2, t = um - s xm.
    """
    w = weights.clamp_min(0.0)
    total = w.sum(-1, keepdim=True)
    wn = w / total.clamp_min(1e-12)
    xy = points[..., :2]
    uv = torch.nan_to_num(pixels, nan=0.0)
    xm = (wn[..., None] * xy).sum(-2, keepdim=True)
    um = (wn[..., None] * uv).sum(-2, keepdim=True)
    dx, du = xy - xm, uv - um
    var = (wn * (dx * dx).sum(-1)).sum(-1)
    cov = (wn * (dx * du).sum(-1)).sum(-1)
    ok = (total[..., 0] > 1e-9) & (var > 1e-12)
    s = torch.where(ok, cov / var.clamp_min(1e-12), torch.full_like(var, float("nan")))
    t = um[..., 0, :] - s[..., None] * xm[..., 0, :]
    return s, t[..., 0], t[..., 1]
