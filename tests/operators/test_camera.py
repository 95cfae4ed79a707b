"""operators.fit.camera: the perspective camera against OpenCV, the translation fit round trip, the FoV default."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tamaththul3d.operators.fit import camera as cm


def _scene(n=25, seed=0):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 8, 3)) * 0.3                                  # body-sized, before translation
    transl = np.c_[rng.normal(size=(n, 2)) * 0.2, rng.uniform(1.5, 4.0, n)]      # in front of the camera
    focal = np.c_[rng.uniform(600, 1500, n), rng.uniform(600, 1500, n)]
    principal = np.c_[rng.uniform(300, 700, n), rng.uniform(200, 500, n)]
    return points, transl, focal, principal


def test_perspective_projection_matches_opencv():
    cv2 = pytest.importorskip("cv2")
    points, transl, focal, principal = _scene()
    uv = cm.project(torch.from_numpy(points + transl[:, None]), torch.zeros(len(points), 3, dtype=torch.float64),
                    torch.from_numpy(focal), torch.from_numpy(principal), "perspective").numpy()
    for i in range(len(points)):  # OpenCV's reference, one camera at a time
        k = np.array([[focal[i, 0], 0, principal[i, 0]], [0, focal[i, 1], principal[i, 1]], [0, 0, 1.0]])
        ref, _ = cv2.projectPoints(points[i] + transl[i], np.zeros(3), np.zeros(3), k, None)
        np.testing.assert_allclose(uv[i], ref[:, 0], atol=1e-9)


def test_weak_perspective_is_the_linearisation_at_the_pelvis_depth():
    points, transl, focal, principal = _scene()
    f = focal[:, :1].repeat(2, 1)
    weak = np.c_[f[:, 0] / transl[:, 2], principal]
    pelvis = transl[:, None] * np.ones((1, 1, 3))
    args = (torch.from_numpy(weak), torch.from_numpy(f), torch.from_numpy(principal))
    np.testing.assert_allclose(cm.project(torch.from_numpy(pelvis), *args, "weak_perspective").numpy(),
                               cm.project(torch.from_numpy(pelvis), *args, "perspective").numpy(), atol=1e-9)
    with pytest.raises(ValueError, match="camera model"):
        cm.project(torch.from_numpy(pelvis), *args, "fisheye")


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-4), (torch.float64, 1e-8)])
def test_translation_fit_round_trip(dtype, tol):
    """Known pose and camera -> projections -> fit -> the translation back (exact data, 3 reweighting rounds)."""
    points, transl, focal, principal = _scene(seed=1)
    uv = cm.project(torch.from_numpy(points + transl[:, None]), torch.zeros(len(points), 3, dtype=torch.float64),
                    torch.from_numpy(focal), torch.from_numpy(principal), "perspective")
    weights = torch.ones(uv.shape[:-1], dtype=dtype)
    fitted = cm.fit_translation(torch.from_numpy(points).to(dtype), uv.to(dtype), weights,
                                torch.from_numpy(focal).to(dtype), torch.from_numpy(principal).to(dtype))
    assert fitted.dtype == dtype
    np.testing.assert_allclose(fitted.double().numpy(), transl, atol=tol * 10, rtol=tol)


def test_translation_fit_ignores_unseen_points_and_needs_two():
    points, transl, focal, principal = _scene(n=4, seed=2)
    uv = cm.project(torch.from_numpy(points + transl[:, None]), torch.zeros(4, 3, dtype=torch.float64),
                    torch.from_numpy(focal), torch.from_numpy(principal), "perspective").clone()
    weights = torch.ones(4, 8, dtype=torch.float64)
    uv[:, 5:] = float("nan")
    weights[:, 5:] = 0.0
    weights[3, 1:] = 0.0                                                 # one point only: no solution
    fitted = cm.fit_translation(torch.from_numpy(points), uv, weights, torch.from_numpy(focal),
                                torch.from_numpy(principal))
    np.testing.assert_allclose(fitted[:3].numpy(), transl[:3], atol=1e-8)
    assert torch.isnan(fitted[3]).all()


def test_phone_field_of_view_default():
    # 26 mm full-frame equivalent: 2 atan(18 / 26) along the 36 mm side.
    assert cm.PHONE_FOV_DEG == pytest.approx(69.39, abs=0.01)
    assert cm.focal_from_fov(1920, 1080, 90.0) == pytest.approx(960.0)
    assert cm.focal_from_fov(1080, 1920, cm.PHONE_FOV_DEG) == pytest.approx(1920 / (2 * math.tan(math.radians(
        cm.PHONE_FOV_DEG) / 2)))
    from tamaththul3d.workflow.config import Config
    assert Config().body.fov_deg == pytest.approx(cm.PHONE_FOV_DEG, abs=0.01)
    with pytest.raises(ValueError):
        cm.focal_from_fov(100, 100, 0.0)
