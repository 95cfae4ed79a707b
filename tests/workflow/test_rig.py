"""workflow.release.rig: the one shape an animation file bakes, and how far it moves the release's joints."""
from __future__ import annotations

import numpy as np

from tamaththul3d.workflow.release.rig import shape_drift_m, video_shape


def _params(rng: np.random.Generator, betas: np.ndarray) -> dict[str, np.ndarray]:
    t = len(betas)
    return {"global_orient": rng.normal(0, 0.2, (t, 3)), "body_pose": rng.normal(0, 0.3, (t, 63)),
            "jaw_pose": np.zeros((t, 3)), "leye_pose": np.zeros((t, 3)), "reye_pose": np.zeros((t, 3)),
            "left_hand_pose": rng.normal(0, 0.2, (t, 45)), "right_hand_pose": rng.normal(0, 0.2, (t, 45)),
            "betas": betas, "expression": np.zeros((t, 10)), "transl": rng.normal(0, 0.1, (t, 3)) + [0, 0, 2.0]}


def test_shape_drift_is_zero_on_one_shape_and_grows_with_the_frame_shape_s_distance(body_model):
    """Frames that share one shape: no drift. A ramp of shapes: 0 on the middle frame (the median, which the file
    bakes), growing towards both ends, and the same joints' distance as the two shapes' forward kinematics."""
    rng = np.random.default_rng(3)
    shared = np.tile(rng.normal(0, 1, 10), (7, 1))
    assert np.abs(shape_drift_m(body_model, _params(rng, shared))).max() < 1e-12

    ramp = np.linspace(-1.5, 1.5, 7)[:, None] * np.ones(10)
    params = _params(rng, ramp)
    np.testing.assert_allclose(video_shape(params), np.zeros(10), atol=1e-12)
    drift = shape_drift_m(body_model, params)
    assert drift.shape == (7, 55)
    assert np.abs(drift[3]).max() < 1e-12
    wrists = drift[:, 20:22].max(1)
    assert np.all(wrists[[0, 1, 2, 4, 5, 6]] > 1e-3)

    import torch
    rotmats = body_model.full_pose_rotmats(*(torch.from_numpy(params[k]) for k in (
        "global_orient", "body_pose", "jaw_pose", "left_hand_pose", "right_hand_pose", "leye_pose", "reye_pose")))
    transl = torch.from_numpy(params["transl"])
    _, own = body_model.joints_forward(rotmats, body_model.rest_joints(torch.from_numpy(ramp)), transl)
    _, baked = body_model.joints_forward(rotmats, body_model.rest_joints(torch.zeros(7, 10, dtype=torch.float64)),
                                         transl)
    np.testing.assert_allclose(drift, torch.linalg.norm(own - baked, dim=-1).numpy(), atol=1e-12)
