"""All seven operators with the embedded default (MediaPipe Pose + Hands, closed-form IK, align, refine, smooth) on the
shared REAL clips (../shared/data/videos), through the shard worker's own code path (`ShardWorker.annotate_video`
then `run_geometry`), once per module.

Checks what the pipeline finally delivers:
- the SMOOTHED shoulders, elbows and wrists, put through the body model's joint FK (the table's betas, pose and
  transl) and the table's weak-perspective camera, land on MediaPipe's 2D keypoints within a mean of 3 % of the
  signer box height (confidence-weighted over the confident keypoints, conf >= 0.5);
- hands are found in at least as many frames as MediaPipe Hands alone finds them (../shared/data/SOURCES.md), in the
  hand table and in the final table's hand sources;
- every decoded frame is in every stage table exactly once, in order, with its container timestamp;
- each final hand pose says where it comes from, and that agrees with the hand table and the body's validity.
"""
from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
import torch

from tamaththul3d import schemas
from shared_data import SHARED_CLIPS as CLIPS, realvideo_marks

#: SOURCES.md: MediaPipe Hands (tracking, full frame) frames with >= 1 hand / with 2 hands (no figure for
#: asl_wrong_what there).
HANDS_FLOORS = {"asl_house": (38, 33), "selfie_signing": (22, 0)}
#: SOURCES.md: frames per clip.
FRAMES = {"asl_house": 73, "asl_wrong_what": 97, "selfie_signing": 58}
ARM_JOINTS = (16, 17, 18, 19, 20, 21)       # SMPL-X shoulders, elbows, wrists (left, right)
ARM_LANDMARKS = (11, 12, 13, 14, 15, 16)    # the same on MediaPipe Pose (the subject's own sides)
MIN_CONF = 0.5
MAX_REPROJECTION_SHARE = 0.03               # of the signer box height

pytestmark = realvideo_marks(CLIPS)


@pytest.fixture(scope="module")
def runs(default_runs_on_shared_clips, body_model):
    """The default workflow on the shared clips (tests/conftest.py, shared with the image-agreement tests)."""
    return default_runs_on_shared_clips, body_model


def arm_reprojection(table: pa.Table, body_model) -> np.ndarray:
    """(N, 6, 2) px: the table's arm joints by joints-only FK (its betas, pose, transl) through its camera."""
    def col(name: str) -> torch.Tensor:
        return torch.from_numpy(schemas.column_to_numpy(table, name, np.float64))

    n = table.num_rows
    rotmats = body_model.full_pose_rotmats(col("global_orient"), col("body_pose").reshape(n, 63))
    _, joints = body_model.joints_forward(rotmats, body_model.rest_joints(col("betas")), col("transl"))
    from tamaththul3d.operators.image_agreement import project_points
    from tamaththul3d.workflow.config import Config

    # The run's camera (the fixture runs the defaults).
    return project_points(joints[:, list(ARM_JOINTS)].numpy(), table, Config().body.camera)


def reprojection_share(table: pa.Table, keypoints: pa.Table, detections: pa.Table, body_model) -> float:
    """Confidence-weighted mean distance between reprojected arm joints and MediaPipe's 2D keypoints, over the
    confident keypoints, each divided by its frame's signer box height."""
    uv = arm_reprojection(table, body_model)
    kp2d = schemas.column_to_numpy(keypoints, "keypoints_2d", np.float64)[:, list(ARM_LANDMARKS)]
    conf = schemas.column_to_numpy(keypoints, "keypoints_conf", np.float64)[:, list(ARM_LANDMARKS)]
    box = schemas.column_to_numpy(detections, "person_box", np.float64)
    height = box[:, 3] - box[:, 1]
    use = (conf >= MIN_CONF) & np.isfinite(kp2d).all(-1) & (np.isfinite(height) & (height > 0))[:, None]
    assert use.sum() > 0.5 * use.size, "fewer than half of the arm keypoints are confident: nothing to check"
    share = np.linalg.norm(uv - np.nan_to_num(kp2d), axis=-1) / np.where(height > 0, height, 1.0)[:, None]
    return float((conf * share)[use].sum() / conf[use].sum())


@pytest.mark.parametrize("clip", CLIPS)
def test_final_arm_joints_reproject_onto_the_keypoints(runs, clip):
    tables, body_model = runs
    t = tables[clip]
    shares = {stage: reprojection_share(t[stage], t["keypoints"], t["detections"], body_model)
              for stage in ("body", "aligned", "refined", "smoothed")}
    height = float(np.nanmedian(np.diff(schemas.column_to_numpy(t["detections"], "person_box", np.float64)[:, 1::2])))
    print(f"\n{clip}: arm reprojection, mean share of the signer box height (median {height:.0f} px): "
          + ", ".join(f"{stage} {100 * s:.2f} %" for stage, s in shares.items()))
    assert shares["smoothed"] < MAX_REPROJECTION_SHARE, shares
    # Refinement is 2D-supervised on exactly these keypoints: it must not make them worse.
    assert shares["refined"] <= shares["aligned"] * 1.05, shares


@pytest.mark.parametrize("clip", sorted(HANDS_FLOORS))
def test_hands_found_at_least_as_often_as_mediapipe_hands_alone(runs, clip):
    t = runs[0][clip]
    hands, final = t["hands"], t["smoothed"]
    present = {s: hands.column(f"{s}_present").to_numpy(zero_copy_only=False).astype(bool) for s in ("left", "right")}
    used = {s: np.asarray(final.column(f"{s}_hand_source").to_pylist()) == "hand_estimator" for s in ("left", "right")}
    for name, sides in (("hand table", present), ("final table", used)):
        one, two = int((sides["left"] | sides["right"]).sum()), int((sides["left"] & sides["right"]).sum())
        print(f"{clip} {name}: {one} frames with >= 1 hand, {two} with 2 (MediaPipe Hands: {HANDS_FLOORS[clip]})")
        assert one >= HANDS_FLOORS[clip][0] and two >= HANDS_FLOORS[clip][1], (name, one, two)


@pytest.mark.parametrize("clip", CLIPS)
def test_every_frame_once_in_order_in_every_stage(runs, clip):
    t = runs[0][clip]
    for stage in ("keypoints", "detections", "body", "hands", "aligned", "refined", "smoothed"):
        table = t[stage]
        assert table.num_rows == FRAMES[clip], (stage, table.num_rows)
        assert set(table.column("video_id").to_pylist()) == {clip}, stage
        np.testing.assert_array_equal(table.column("frame_index").to_numpy(), np.arange(FRAMES[clip]), err_msg=stage)
        np.testing.assert_array_equal(table.column("timestamp_s").to_numpy(), t["keypoints"].column("timestamp_s")
                                      .to_numpy(), err_msg=stage)
    assert (np.diff(t["keypoints"].column("timestamp_s").to_numpy()) > 0).all()


@pytest.mark.parametrize("clip", CLIPS)
def test_hand_sources_agree_with_the_hand_table_and_the_body(runs, clip):
    t = runs[0][clip]
    hands, final = t["hands"], t["smoothed"]
    body_valid = final.column("body_valid").to_numpy(zero_copy_only=False).astype(bool)
    assert body_valid.all(), "the signer is in every frame of these clips"
    for side in ("left", "right"):
        source = np.asarray(final.column(f"{side}_hand_source").to_pylist())
        assert set(source) <= {"hand_estimator", "interpolated", "body_fallback", "missing"}, set(source)
        present = hands.column(f"{side}_present").to_numpy(zero_copy_only=False).astype(bool)
        # Every hand the estimator found is used; every other frame is interpolated (a short hole between two
        # detections) or falls back to the body's own hand (the signer is always there, so never "missing").
        np.testing.assert_array_equal(source == "hand_estimator", present, err_msg=side)
        np.testing.assert_array_equal(np.isin(source, ["interpolated", "body_fallback"]), ~present & body_valid,
                                      err_msg=side)
        score = final.column(f"{side}_hand_score").to_numpy()
        assert (score[present] > 0).all() and (score[~present] == 0).all(), side
        # The final hand poses are finite rotations; a used hand is not the flat/mean rest hand.
        pose = schemas.column_to_numpy(final, f"{side}_hand_pose", np.float64).reshape(len(source), 45)
        assert np.isfinite(pose).all()
        if present.any():
            assert (np.abs(pose[present]).max(axis=1) > 1e-3).all(), side
