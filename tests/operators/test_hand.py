"""The hand operator (conventions into the table metadata, backend registry, pickling) and the MediaPipe backend's
side assignment on synthetic candidates. MediaPipe itself runs in test_realvideo_hand.py."""
from __future__ import annotations

import pickle
import sys
import textwrap

import numpy as np
import pyarrow as pa
import pytest

from tamaththul3d import schemas
from tamaththul3d.operators.backends.mediapipe_hands import (LABEL_DISAGREES_COST, Candidate, _dedup, assign_sides)
from tamaththul3d.operators.base import FrameBatch
from tamaththul3d.operators.hand import HandOperator
from tamaththul3d.workflow.config import Config

RNG = np.random.default_rng(11)


def candidate(wrist: tuple[float, float], label: str, size: float = 40.0, score: float = 0.9) -> Candidate:
    """A hand of `size` px (wrist -> middle MCP) with its wrist at `wrist`, fingers pointing up."""
    offsets = np.c_[RNG.uniform(-0.5, 0.5, 21), -np.linspace(0, 2, 21)] * size
    offsets[0] = 0
    offsets[9] = (0, -size)
    px = np.asarray(wrist, float) + offsets
    return Candidate(px, RNG.normal(0, 0.03, (21, 3)), label, score, np.r_[px.min(0), px.max(0)])


def test_pose_wrists_decide_against_wrong_labels():
    # Two hands, both labelled "left" (as MediaPipe does when the hands are similar): the pose decides.
    a, b = candidate((100, 200), "left"), candidate((220, 200), "left")
    chosen = assign_sides([a, b], {"left": np.array([225.0, 205.0]), "right": np.array([95.0, 195.0])})
    assert chosen["left"] is b and chosen["right"] is a


def test_labels_break_ties_and_stand_in_for_a_missing_pose():
    # Hands crossed at the same place: equidistant from both wrists, the labels decide.
    a, b = candidate((150, 200), "right"), candidate((152, 200), "left", size=60)
    wrists = {"left": np.array([151.0, 150.0]), "right": np.array([151.0, 250.0])}
    chosen = assign_sides([a, b], wrists)
    assert chosen["right"] is a and chosen["left"] is b
    # No pose at all: labels only.
    assert assign_sides([a], {"left": None, "right": None}) == {"right": a}
    # One pose wrist missing: the hand near the known wrist takes that side, the other keeps its label.
    c = candidate((300, 100), "left")
    chosen = assign_sides([a, c], {"left": None, "right": np.array([150.0, 205.0])})
    assert chosen == {"right": a, "left": c}


def test_far_hands_cannot_take_a_side_and_a_near_label_conflict_is_overruled():
    far = candidate((900, 900), "left")
    assert assign_sides([far], {"left": np.array([100.0, 100.0]), "right": np.array([300.0, 100.0])}) == {}
    # A hand right at the left wrist but labelled right: distance 0 + label cost < distance to the right wrist.
    near = candidate((100, 100), "right")
    wrists = {"left": np.array([100.0, 100.0]), "right": np.array([100.0 + 40 * (LABEL_DISAGREES_COST + 1), 100.0])}
    assert assign_sides([near], wrists) == {"left": near}


def test_duplicates_are_dropped_keeping_the_first():
    a = candidate((100, 100), "left")
    again = Candidate(a.landmarks_px + 2.0, a.world, "right", 0.99, a.box)
    other = candidate((104, 100), "right")
    other.landmarks_px[:, 1] = 200 - other.landmarks_px[:, 1]  # same wrist, fingers down: another hand
    kept = _dedup([a, again, other])
    assert kept == [a, other]


# ---- operator ---------------------------------------------------------------------------------------------------

PLUGINS = textwrap.dedent('''
    import numpy as np
    import pyarrow as pa

    def columns(n, conv="flat"):
        out = {}
        for side in ("left", "right"):
            out.update({f"{side}_present": np.zeros(n, bool), f"{side}_score": np.zeros(n, np.float32),
                        f"{side}_global_orient": np.zeros((n, 3)), f"{side}_hand_pose": np.zeros((n, 15, 3)),
                        f"{side}_betas": np.zeros((n, 10)), f"{side}_keypoints_3d": np.full((n, 21, 3), np.nan),
                        f"{side}_keypoints_2d": np.full((n, 21, 2), np.nan), f"{side}_box": np.full((n, 4), np.nan)})
        return out

    class Columns:
        hand_pose_convention = "flat"
        left_hand_mirrored = "true"
        def __init__(self, config, context): pass
        def predict(self, frames, inputs, stats): return columns(len(frames))

    class TableClash(Columns):
        def predict(self, frames, inputs, stats):
            from tamaththul3d import schemas
            n = len(frames)
            cols = {"video_id": [frames.video_id] * n, "frame_index": frames.frame_indices,
                    "timestamp_s": frames.timestamps_s, **columns(n)}
            return schemas.build_table("hands", cols, metadata={"hand_pose_convention": "mean_relative",
                                                                "left_hand_mirrored": "true"})
''')


@pytest.fixture
def plugins(tmp_path, monkeypatch):
    (tmp_path / "hand_test_plugins.py").write_text(PLUGINS)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield "hand_test_plugins"
    sys.modules.pop("hand_test_plugins", None)


def _inputs(frames: FrameBatch) -> dict[str, pa.Table]:
    n = len(frames)
    keys = {"video_id": [frames.video_id] * n, "frame_index": frames.frame_indices, "timestamp_s": frames.timestamps_s,
            "image_width": np.full(n, 64, np.int32), "image_height": np.full(n, 48, np.int32)}
    nan4 = np.full((n, 4), np.nan)
    return {
        "keypoints": schemas.build_table("keypoints", {**keys, "pose_detected": np.zeros(n, bool),
                                                       "keypoints_2d": np.full((n, 33, 2), np.nan),
                                                       "keypoints_conf": np.zeros((n, 33)),
                                                       "world_landmarks": np.full((n, 33, 3), np.nan)}),
        "detections": schemas.build_table("detections", {**keys, "person_box": nan4, "person_score": np.zeros(n),
                                                         "track_id": np.full(n, -1, np.int32), "left_hand_box": nan4,
                                                         "left_hand_score": np.zeros(n), "right_hand_box": nan4,
                                                         "right_hand_score": np.zeros(n)}),
    }


def _frames(n: int = 3) -> FrameBatch:
    return FrameBatch("clip", np.arange(n, dtype=np.int32) * 2, np.arange(n) * 0.08, np.zeros((n, 48, 64, 3), np.uint8),
                      original_width=64, original_height=48)


def test_operator_attaches_declared_conventions(plugins):
    op = HandOperator.from_run_config(Config().replace(hand={"backend": "python", "plugin": f"{plugins}:Columns"}))
    frames = _frames()
    table = op(_inputs(frames), frames)
    assert table.schema.metadata[b"hand_pose_convention"] == b"flat"
    assert table.schema.metadata[b"left_hand_mirrored"] == b"true"
    assert table.column("frame_index").to_pylist() == [0, 2, 4]
    assert schemas.provenance(table)["hand"]["left_hand_mirrored"] == "true"


def test_operator_rejects_a_table_contradicting_the_declaration(plugins):
    op = HandOperator.from_run_config(Config().replace(hand={"backend": "python", "plugin": f"{plugins}:TableClash"}))
    frames = _frames()
    with pytest.raises(ValueError, match="contradicts its declared conventions"):
        op(_inputs(frames), frames)


def test_registry_and_pickling():
    assert set(HandOperator.BACKENDS) == {"mediapipe", "litert", "onnx", "python", "synthetic"}
    op = HandOperator.from_run_config(Config())
    assert op.backend.hand_pose_convention == "flat" and op.backend.left_hand_mirrored == "false"
    op.backend._heavy = {"tracker": object()}  # stands for the MediaPipe graph set up on a worker
    clone = pickle.loads(pickle.dumps(op))
    assert clone.backend._heavy == {} and not clone._ready
    with pytest.raises(ValueError, match=r"\[hand\] backend = 'nope'|not allowed"):
        HandOperator.from_run_config(Config().replace(hand={"backend": "nope"}))


@pytest.mark.parametrize("fingers_from_image,pinhole", [(True, None), (True, (500.0, (160.0, 120.0))),
                                                        (False, None)])
def test_both_sides_fitted_together_equal_each_side_fitted_alone(body_model, fingers_from_image, pinhole):
    """hand_columns fits every hand of both sides in one call; each hand's result must be its own fit's."""
    import torch

    from tamaththul3d.operators.backends.hand_ik import hand_keypoints_fk, hand_skeleton
    from tamaththul3d.operators.backends.mediapipe_hands import hand_columns

    rng = np.random.default_rng(12)
    skeletons = {side: hand_skeleton(body_model, side) for side in ("left", "right")}
    n = 6
    found: list[dict[str, Candidate]] = [{} for _ in range(n)]
    for side, frames_with_hand in (("left", [0, 1, 3, 4]), ("right", [1, 2, 3, 5])):
        orient = torch.from_numpy(rng.normal(0, 0.6, (len(frames_with_hand), 3)))
        pose = torch.from_numpy(rng.normal(0, 0.3, (len(frames_with_hand), 15, 3)))
        world = hand_keypoints_fk(orient, pose, skeletons[side]).numpy()
        for k, i in enumerate(frames_with_hand):
            px = 2000.0 * world[k, :, :2] + rng.normal(0, 1.0, (21, 2)) + [160.0, 120.0]
            found[i][side] = Candidate(px, world[k] + rng.normal(0, 0.002, (21, 3)), side, 0.9,
                                       np.r_[px.min(0), px.max(0)])
    frames = FrameBatch(video_id="v", frame_indices=np.arange(n), timestamps_s=np.arange(n) / 30.0,
                        images=np.zeros((n, 240, 320, 3), np.uint8), original_width=320, original_height=240)
    together = hand_columns(found, frames, skeletons, fingers_from_image=fingers_from_image, pinhole=pinhole)
    for side in ("left", "right"):
        alone = hand_columns([{s: c for s, c in f.items() if s == side} for f in found], frames, skeletons,
                             fingers_from_image=fingers_from_image, pinhole=pinhole)
        assert together[f"{side}_present"].sum() == 4
        for key in ("global_orient", "hand_pose", "keypoints_2d", "score"):
            np.testing.assert_allclose(together[f"{side}_{key}"], alone[f"{side}_{key}"], atol=1e-6)
        assert np.abs(together[f"{side}_hand_pose"]).max() > 0.05       # fitted, not zeros
