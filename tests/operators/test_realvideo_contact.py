"""Surface contact on the shared REAL clips (../shared/data/videos), embedded default, stand-in body model.

- the 2D contact evidence finds the frames where the right hand is at the chin in asl_wrong_what (38-71, labelled
  by looking at them) and no face contact for the left hand, which stays low;
- penetration p95 <= 5 mm on every clip and side;
- the hand on the chin touches it: the hand-head surface distance on the labelled frames has a median <= 30 mm.
"""
from __future__ import annotations

import numpy as np
import pytest
from shared_data import SHARED_CLIPS as CLIPS, realvideo_marks

LABELLED = ("asl_wrong_what", 1, 38, 71)            # clip, side (0 left, 1 right), first and last frame

pytestmark = realvideo_marks(CLIPS)


@pytest.fixture(scope="module")
def contact(default_runs_on_shared_clips, body_model):
    from tamaththul3d.operators import contact_metrics as cm

    out = {}
    for clip in CLIPS:
        tables = default_runs_on_shared_clips[clip]
        out[clip] = cm.surface_contact(tables["smoothed"], tables["hands"], tables["keypoints"], tables.get("faces"),
                                       body_model)
    return out


def test_contact_evidence_finds_the_labelled_chin_frames(contact, default_runs_on_shared_clips):
    clip, side, first, last = LABELLED
    frames = default_runs_on_shared_clips[clip]["smoothed"].column("frame_index").to_numpy()
    span = (frames >= first) & (frames <= last)
    on_face = contact[clip].face_contact[:, side]
    assert on_face[span].mean() >= 0.9, np.flatnonzero(on_face)
    assert not contact[clip].face_contact[:, 1 - side].any()


def test_penetration_p95_within_5_mm_on_every_clip(contact):
    p95 = {(clip, k): float(np.nanpercentile(c.penetration_mm[:, k], 95)) for clip, c in contact.items()
           for k in range(2)}
    assert all(v <= 5.0 for v in p95.values()), p95


def test_hand_head_distance_on_the_labelled_chin_frames_within_30_mm(contact, default_runs_on_shared_clips):
    clip, side, first, last = LABELLED
    frames = default_runs_on_shared_clips[clip]["smoothed"].column("frame_index").to_numpy()
    span = (frames >= first) & (frames <= last) & contact[clip].face_contact[:, side]
    assert np.median(np.maximum(contact[clip].head_gap_mm[span, side], 0.0)) <= 30.0
