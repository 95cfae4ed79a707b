"""The release's left/right_hand_contact: joined from the run's hand_depth table by frame (workflow/release/export.py)."""
from __future__ import annotations

import numpy as np
import pyarrow as pa

from tamaththul3d import schemas
from tamaththul3d.workflow.release.export import hand_contact_columns


def _contacts(video_id: str, frames: list[int], left: list[str], right: list[str]) -> pa.Table:
    return pa.table({"video_id": [video_id] * len(frames), "frame_index": pa.array(frames, pa.int32()),
                     "left_hand_contact": left, "right_hand_contact": right})


def test_contact_joined_by_frame_and_null_where_absent():
    contacts = pa.concat_tables([_contacts("a", [0, 1, 2, 3], ["none", "face", "face", "none"], ["hand"] * 4),
                                 _contacts("b", [5, 7], ["body", "none"], ["none", "face"])])
    video = pa.table({"video_id": ["b"] * 3, "frame_index": pa.array([5, 6, 7], pa.int32())})
    cols = hand_contact_columns(video, contacts)
    assert cols["left_hand_contact"].to_pylist() == ["body", None, "none"]
    assert cols["right_hand_contact"].to_pylist() == ["none", None, "face"]
    video_a = pa.table({"video_id": ["a"] * 2, "frame_index": pa.array([1, 3], pa.int32())})
    assert hand_contact_columns(video_a, contacts)["left_hand_contact"].to_pylist() == ["face", "none"]
    unknown = pa.table({"video_id": ["c"], "frame_index": pa.array([0], pa.int32())})
    assert hand_contact_columns(unknown, contacts)["left_hand_contact"].to_pylist() == [None]
    assert hand_contact_columns(video, None)["right_hand_contact"].null_count == 3


def test_release_schema_declares_the_contact_classes():
    release = schemas.get("release")
    for side in ("left", "right"):
        field = release.field(f"{side}_hand_contact")
        assert field.nullable and field.metadata[b"convention"] == b"none|face|hand|body"
    depth = schemas.get("hand_depth")
    assert depth.field("right_hand_position_m").metadata[b"unit"] == b"m"
    assert np.prod([int(s) for s in depth.field("head_position_cov_m2").metadata[b"shape"].split(b",")]) == 9
