"""The embedded image chain (frames -> keypoints -> detect -> body) on the shared real signing videos.

Fidelity of the lifted body, measured the way the pipeline delivers it. The body backend estimates the signer's
shape (betas from the observed shoulder, upper-arm and forearm lengths, one per video) and solves the rotations on
that shape, so the test takes each frame's betas FROM THE BODY TABLE, runs FK on the model's own joints for them,
and compares the 6 arm joints (relative to the shoulder midpoint) with MediaPipe's world arm landmarks after a
RIGID Procrustes alignment (rotation only, NO scale): MPJPE in mm, must be < 30. Nothing is rescaled per clip that
the pipeline does not rescale. PA-MPJPE (Procrustes WITH scale, the field's usual figure) is reported beside it
and must be < 30 too; it is the weaker of the two here, since a scale also absorbs a wrong shape.
(With betas 0, the stand-in's mean bones, the rigid error was 30-60 mm: MediaPipe's upper arms measure
0.22-0.26 m on these signers against the mean shape's 0.28 m. The backend also moves the landmarks 3/4 of the way
towards MediaPipe's 2D landmarks in the image plane, so that the final joints reproject onto them
(test_realvideo_e2e.py); that costs ~5 mm here: 20-21 mm, against 13-16 mm on the world landmarks alone.)
"""
from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
import torch

from tamaththul3d import schemas
from tamaththul3d.kinematics.rotations import procrustes, rotvec_to_rotmat
from tamaththul3d.operators.body import BodyOperator
from tamaththul3d.operators.detect import DetectOperator
from tamaththul3d.operators.keypoints import KeypointsOperator
from tamaththul3d.workflow.config import Config
from tamaththul3d.workflow.run.frames import iter_frame_batches
from shared_data import realvideo_marks, shared_videos

SHARED_VIDEOS = shared_videos()
pytestmark = realvideo_marks()

ARM_JOINTS = (16, 17, 18, 19, 20, 21)     # SMPL-X shoulders, elbows, wrists
ARM_LANDMARKS = (11, 12, 13, 14, 15, 16)  # MediaPipe


@pytest.fixture(scope="module")
def chain(standin_model_dir):
    cfg = Config().replace(body_model={"path": str(standin_model_dir), "allow_standin": False})
    ops = KeypointsOperator.from_run_config(cfg), DetectOperator.from_run_config(cfg), BodyOperator.from_run_config(cfg)
    out = {}
    for path in SHARED_VIDEOS:
        tables = {"keypoints": [], "detections": [], "body": []}
        before = ops[0].stats.model_seconds
        for frames in iter_frame_batches(path, cfg):
            kp = ops[0]({}, frames)
            det = ops[1]({"keypoints": kp}, frames)
            body = ops[2]({"keypoints": kp, "detections": det}, frames)
            for name, t in (("keypoints", kp), ("detections", det), ("body", body)):
                tables[name].append(t)
        result = {k: pa.concat_tables(v) for k, v in tables.items()}
        result["pose_ms_per_frame"] = 1000 * (ops[0].stats.model_seconds - before) / result["keypoints"].num_rows
        out[path.stem] = result
    return ops[2].backend._heavy_model, out


def arm_errors_mm(model, body: pa.Table, world: np.ndarray) -> tuple[float, float]:
    """(rigid MPJPE, PA-MPJPE) in mm of the 6 arm joints: FK of the table's pose on the model's joints for the
    table's betas, against MediaPipe's world arm landmarks, both relative to their shoulder midpoint."""
    go = torch.from_numpy(schemas.column_to_numpy(body, "global_orient", np.float64))
    bp = torch.from_numpy(schemas.column_to_numpy(body, "body_pose", np.float64).reshape(-1, 63))
    rest = model.rest_joints(torch.from_numpy(schemas.column_to_numpy(body, "betas", np.float64)))
    _, joints = model.joints_forward(model.full_pose_rotmats(go, bp), rest)
    src = joints[:, list(ARM_JOINTS)]
    dst = torch.from_numpy(world[:, list(ARM_LANDMARKS)])
    src = src - src[:, :2].mean(1, keepdim=True)
    dst = dst - dst[:, :2].mean(1, keepdim=True)
    rigid, *_ = procrustes(src, dst, scale=False)
    similarity, *_ = procrustes(src, dst, scale=True)
    return (float((rigid - dst).norm(dim=-1).mean()) * 1000, float((similarity - dst).norm(dim=-1).mean()) * 1000)


def test_arm_fidelity_and_validity(chain):
    model, runs = chain
    for stem, r in runs.items():
        body, kp = r["body"], r["keypoints"]
        valid = body.column("body_valid").to_numpy(zero_copy_only=False)
        detected = kp.column("pose_detected").to_numpy(zero_copy_only=False)
        np.testing.assert_array_equal(valid, detected)
        assert valid.all(), stem
        world = schemas.column_to_numpy(kp, "world_landmarks", np.float64)
        mpjpe, pa_mpjpe = arm_errors_mm(model, body, world)
        betas = schemas.column_to_numpy(body, "betas", np.float64)
        print(f"{stem}: {len(valid)} frames, pose {detected.sum()}, {r['pose_ms_per_frame']:.1f} ms/frame pose; "
              f"arm MPJPE {mpjpe:.1f} mm rigid (model bones for the table's betas), PA-MPJPE {pa_mpjpe:.1f} mm; "
              f"betas[:5] at the end {np.round(betas[-1, :5], 2).tolist()}")
        assert mpjpe < 30.0, stem
        assert pa_mpjpe < 30.0, stem
        # One shape per video, firming up as frames stream in: never a jump the smooth stage would cut at.
        assert np.abs(betas).max() <= 3.0 and np.linalg.norm(np.diff(betas, axis=0), axis=1).max() < 1.5, stem


def test_orientation_camera_and_boxes(chain):
    model, runs = chain
    for stem, r in runs.items():
        body, kp, det = r["body"], r["keypoints"], r["detections"]
        # Every clip's signer faces the camera: the body's forward (canonical +z) points towards it (camera -z).
        R = rotvec_to_rotmat(torch.from_numpy(schemas.column_to_numpy(body, "global_orient", np.float64)))
        assert (R[:, 2, 2] < -0.7).all(), stem
        # The fitted camera puts the model's shoulders onto MediaPipe's 2D shoulders.
        go = torch.from_numpy(schemas.column_to_numpy(body, "global_orient", np.float64))
        bp = torch.from_numpy(schemas.column_to_numpy(body, "body_pose", np.float64).reshape(-1, 63))
        tr = torch.from_numpy(schemas.column_to_numpy(body, "transl", np.float64))
        rest = model.rest_joints(torch.from_numpy(schemas.column_to_numpy(body, "betas", np.float64)))
        _, joints = model.joints_forward(model.full_pose_rotmats(go, bp), rest, tr)
        cam = schemas.column_to_numpy(body, "camera_weak_perspective", np.float64)
        u = cam[:, None, :1] * joints[..., :2].numpy() + cam[:, None, 1:]
        kp2d = schemas.column_to_numpy(kp, "keypoints_2d", np.float64)
        height = body.column("image_height")[0].as_py()
        err = np.linalg.norm(u[:, [16, 17]] - kp2d[:, [11, 12]], axis=-1)
        assert np.median(err) < 0.05 * height, (stem, np.median(err))
        depth = tr[:, 2].numpy()
        assert (depth > 0.3).all() and (depth < 10).all()  # f / s with the nominal focal max(W, H)
        # One signer track; the hand boxes hold the wrists, the signer box the shoulders.
        assert set(det.column("track_id").to_pylist()) == {0}
        person = schemas.column_to_numpy(det, "person_box", np.float64)
        for m in (11, 12):
            assert ((kp2d[:, m] >= person[:, :2]) & (kp2d[:, m] <= person[:, 2:])).all()
        found_share = {}
        for side, wrist in (("left", 15), ("right", 16)):
            boxes = schemas.column_to_numpy(det, f"{side}_hand_box", np.float64)
            found = det.column(f"{side}_hand_score").to_numpy() > 0
            width = body.column("image_width")[0].as_py()
            point = np.clip(kp2d[found, wrist], 0, [width, height])  # boxes are clipped to the frame, wrists not
            inside = (point >= boxes[found, :2] - 1e-3) & (point <= boxes[found, 2:] + 1e-3)
            assert inside.all(), (stem, side)
            found_share[side] = found.mean()
        # The dominant hand is in view most of the time (a resting hand may hang below the frame: no box).
        print(f"{stem}: hand boxes in {found_share['left']:.0%} (left) / {found_share['right']:.0%} (right) of frames")
        assert max(found_share.values()) > 0.5, stem
