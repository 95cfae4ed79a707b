"""Depth from apparent size and contact (operators/depth.py) on the shared REAL clips, embedded default, through the
shard worker's own code path (the session's `default_runs_on_shared_clips`).

What is asserted is what a user relies on, with the labels a person made by looking at the frames:
- asl_wrong_what: the right hand is at the chin in frames 38-71: `face` contact is found there and nowhere else;
- selfie_signing: a hand close to the camera, in front of the face: it is nearer than the face and never `face`;
- every fitted hand has a finite, positive uncertainty and reprojects within a fraction of its size.
benchmarks/hand_depth.py prints the figures (docs/depth_and_contact.md).
"""
from __future__ import annotations

import numpy as np
import pytest

from tamaththul3d import schemas
from shared_data import SHARED_CLIPS as CLIPS, realvideo_marks

CHIN_FRAMES = (38, 71)

pytestmark = realvideo_marks(CLIPS)


def _contact(table, side: str) -> np.ndarray:
    return np.asarray(table.column(f"{side}_hand_contact").to_pylist())


@pytest.mark.parametrize("clip", CLIPS)
def test_fitted_hands_carry_their_uncertainty(default_runs_on_shared_clips, clip):
    table = default_runs_on_shared_clips[clip]["hand_depth"]
    for side in ("left", "right"):
        fitted = np.isfinite(table.column(f"{side}_hand_depth_m").to_numpy())
        if not fitted.any():
            continue
        std = table.column(f"{side}_hand_ray_std_m").to_numpy()[fitted]
        assert (np.isfinite(std) & (std > 0)).all()
        error = table.column(f"{side}_hand_reprojection_px").to_numpy()[fitted]
        size = table.column(f"{side}_hand_size_px").to_numpy()[fitted]
        # (the wrist-to-knuckle size of one frame can be tiny: a palm seen edge-on; so against the clip's median)
        assert (error < 0.2 * np.median(size)).all() and np.median(error) < 0.1 * np.median(size)


def test_hand_at_the_chin_touches_the_face_there_only(default_runs_on_shared_clips):
    table = default_runs_on_shared_clips["asl_wrong_what"]["hand_depth"]
    frames = table.column("frame_index").to_numpy()
    labelled = (frames >= CHIN_FRAMES[0]) & (frames <= CHIN_FRAMES[1])
    face = _contact(table, "right") == "face"
    assert face[labelled].mean() >= 0.5, face[labelled].mean()
    assert not face[~labelled].any() and not (_contact(table, "left") == "face").any()


def test_selfie_hand_in_front_of_the_face_stays_in_front(default_runs_on_shared_clips):
    table = default_runs_on_shared_clips["selfie_signing"]["hand_depth"]
    for side in ("left", "right"):
        assert not (_contact(table, side) == "face").any()
    hand = schemas.column_to_numpy(table, "right_hand_position_m", np.float64)[:, 2]
    face = table.column("face_depth_m").to_numpy().astype(np.float64)
    both = np.isfinite(hand) & np.isfinite(face)
    assert both.sum() >= 10 and np.median(hand[both] - face[both]) < -0.05
