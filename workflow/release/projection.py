"""The one projection from the camera frame to image pixels that every viewer and export of a bundle uses.

`project_rows(points, cameras)` with `cameras = camera_arrays(table, model)` is what the release documents for a
row's camera, for points in the camera frame (OpenCV axes, metres, transl applied), with the run's camera model
(`body.camera`, recorded in run.json and the bundle's provenance.json; docs/contracts.md, operators/fit/camera.py):
- `weak_perspective` (the paper's, the default): u = s*x + tx, v = s*y + ty with `camera_weak_perspective`
  = (s px/m, tx px, ty px);
- `perspective`: u = fx*x/z + cx, v = fy*y/z + cy with `camera_focal_px` (fx, fy) and `camera_principal_px`
  (cx, cy) (rows without them use the weak camera's pinhole at the pelvis depth, `operators.fit.camera.table_camera`).
The preview's mesh overlay, the Rerun recording's image-plane joints and the `.pose` export's 2D joints all call
it, so what a viewer shows is what the numbers say.
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import pyarrow as pa

#: The parameter column(s) `project_rows` always reads, and the camera models it knows (body.camera).
CAMERA_COLUMNS = ("camera_weak_perspective",)
CAMERA_MODELS = ("weak_perspective", "perspective")
#: Points are never projected from closer than this (metres), as operators.fit.camera does.
MIN_DEPTH_M = 0.05
CAMERA_DOC = ("weak perspective: u = s*x + tx, v = s*y + ty with camera_weak_perspective = (s px/m, tx px, ty px); "
              "perspective: u = fx*x/z + cx, v = fy*y/z + cy with camera_focal_px, camera_principal_px; for "
              "camera-frame points in metres (transl applied), by the run's body.camera")


def project_weak_perspective(points: np.ndarray, camera: np.ndarray) -> np.ndarray:
    """Pixels of camera-frame points. points: (..., N, 3) metres (transl applied); camera: (..., 3) = (s px/m,
    tx px, ty px). Returns (..., N, 2) float64 pixels (u right, v down): u = s*x + tx, v = s*y + ty."""
    camera = np.asarray(camera, dtype=np.float64)
    return camera[..., None, :1] * np.asarray(points, np.float64)[..., :2] + camera[..., None, 1:]


def camera_arrays(table: pa.Table, model: str = "weak_perspective") -> dict:
    """The camera of a smoothed / release table's rows for `model`: {"model", "camera_weak_perspective" (T, 3),
    and for `perspective` "camera_focal_px" (T, 2), "camera_principal_px" (T, 2)} float64 (null -> NaN)."""
    from tamaththul3d import schemas

    missing = [c for c in CAMERA_COLUMNS if c not in table.schema.names]
    if missing:
        raise KeyError(f"the table has no camera column(s) {missing}; pass a smoothed or release table")
    if model not in CAMERA_MODELS:
        raise ValueError(f"unknown camera model {model!r}; choose one of {', '.join(CAMERA_MODELS)} (body.camera)")
    out: dict = {"model": model}
    if model == "perspective":
        from tamaththul3d.operators.fit.camera import table_camera
        weak, focal, principal = table_camera(table)
        out.update(camera_weak_perspective=weak, camera_focal_px=focal, camera_principal_px=principal)
        return out
    out.update({c: schemas.column_to_numpy(table, c, np.float64).reshape(table.num_rows, -1) for c in CAMERA_COLUMNS})
    return out


def project_rows(points: np.ndarray, params: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Image pixels and depth of per-row camera-frame points with each row's own release camera.

    points: (T, N, 3) metres, camera frame (transl applied); params: `camera_arrays(table)` (or any mapping
    holding CAMERA_COLUMNS as (T, n) arrays, e.g. `smplx_parameters(table)` today). Returns (uv (T, N, 2) float64
    pixels, depth (T, N) float64 metres, the camera-frame z: larger is farther, used to order surfaces).
    """
    points = np.asarray(points, np.float64)
    missing = [c for c in CAMERA_COLUMNS if c not in params]
    if missing:
        raise KeyError(f"project_rows needs the camera column(s) {missing} of the release rows; pass "
                       "camera_arrays(table) of a smoothed or release table")
    cameras = np.asarray(params["camera_weak_perspective"], np.float64).reshape(-1, 3)
    if points.ndim != 3 or points.shape[-1] != 3 or len(cameras) != len(points):
        raise ValueError(f"project_rows: points must be (T, N, 3) with one camera row per frame, got points "
                         f"{points.shape} and {len(cameras)} camera rows")
    if params.get("model", "weak_perspective") == "perspective":
        focal = np.asarray(params["camera_focal_px"], np.float64).reshape(-1, 1, 2)
        principal = np.asarray(params["camera_principal_px"], np.float64).reshape(-1, 1, 2)
        z = np.maximum(points[..., 2:3], MIN_DEPTH_M)
        return focal * points[..., :2] / z + principal, points[..., 2].copy()
    return project_weak_perspective(points, cameras), points[..., 2].copy()
