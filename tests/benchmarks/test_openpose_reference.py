"""benchmarks/openpose_reference.py on hand-made OpenPose JSON: the larger person, the detector's own thresholds,
and the torso height's two definitions."""
from __future__ import annotations

import json

import numpy as np
import pytest

from benchmark_modules import load_benchmark

def _person(scale: float, hips: bool) -> dict:
    body = np.zeros((25, 3))
    body[:, 2] = 0.9
    body[:, :2] = np.random.default_rng(0).uniform(100, 100 + scale, (25, 2))
    body[2, :2], body[5, :2] = (200.0, 300.0), (200.0 + scale, 300.0)      # shoulders `scale` px apart
    body[1, :2], body[8, :2] = (200.0 + scale / 2, 300.0), (200.0 + scale / 2, 300.0 + 2 * scale)
    if not hips:
        body[8:15] = 0.0
    hand = np.full((21, 3), 0.5)
    hand[3, 2] = 0.1                                                         # below the hand threshold
    return {"pose_keypoints_2d": body.ravel().tolist(), "hand_left_keypoints_2d": hand.ravel().tolist(),
            "hand_right_keypoints_2d": hand.ravel().tolist()}


@pytest.mark.parametrize("hips", [True, False])
def test_read_openpose_takes_the_larger_person_and_the_torso_height(tmp_path, body_model, hips):
    op = load_benchmark("openpose_reference")
    for t in range(3):
        people = [_person(20.0, hips), _person(100.0, hips)] if t == 1 else [_person(100.0, hips)]
        (tmp_path / f"clip_{t:012d}_keypoints.json").write_text(json.dumps({"version": 1.3, "people": people}))
    (tmp_path / "clip_000000000003_keypoints.json").write_text(json.dumps({"version": 1.3, "people": []}))
    data = op.read_openpose(tmp_path)
    assert data["body"].shape == (4, 25, 3) and data["left_hand"].shape == (4, 21, 3)
    np.testing.assert_allclose(data["body"][1, 5, :2], (300.0, 300.0))    # the larger of the two people
    assert np.isnan(data["body"][3, :, :2]).all() and np.isnan(data["left_hand"][:, 3, :2]).all()
    torso = op.torso_height_px(data, body_model)
    if hips:
        assert torso["px"] == pytest.approx(200.0) and "mid-hip" in torso["definition"]
    else:
        rest = np.asarray(body_model.J_template)
        ratio = np.linalg.norm(rest[12] - rest[0]) / np.linalg.norm(rest[16] - rest[17])
        assert torso["px"] == pytest.approx(100.0 * ratio) and torso["shoulder_width_px"] == pytest.approx(100.0)


def test_read_openpose_says_what_to_pass_without_files(tmp_path):
    with pytest.raises(SystemExit, match="--clip"):
        load_benchmark("openpose_reference").read_openpose(tmp_path)


def test_avatar_is_scored_on_mediapipe_frames_only_where_asked():
    """`_on_frames` keeps the chosen frames of a (T, 2) or (T, J, 2) track and blanks the others, so `_score` then
    rests on exactly those frames."""
    bench = load_benchmark("openpose_reference")
    rng = np.random.default_rng(3)
    track, hand = rng.normal(size=(6, 2)), rng.normal(size=(6, 16, 2))
    frames = np.array([True, False, True, True, False, False])
    kept, kept_hand = bench._on_frames(track, frames), bench._on_frames(hand, frames)
    np.testing.assert_array_equal(kept[frames], track[frames])
    np.testing.assert_array_equal(kept_hand[frames], hand[frames])
    assert np.isnan(kept[~frames]).all() and np.isnan(kept_hand[~frames]).all()
    box = np.full(6, 100.0)
    assert bench._score(kept, np.zeros((6, 2)), 50.0, box)["frames"] == 3


def test_elbow_error_splits_along_and_across_the_reference_upper_arm():
    bench = load_benchmark("openpose_reference")
    rng = np.random.default_rng(5)
    shoulder, elbow = rng.uniform(0, 500, (50, 2)), rng.uniform(0, 500, (50, 2))
    pred = elbow + rng.normal(0, 20, (50, 2))
    along, across = bench.along_and_across(pred, shoulder, elbow)
    np.testing.assert_allclose(along ** 2 + across ** 2, np.sum((pred - elbow) ** 2, -1))
    unit = (elbow - shoulder) / np.linalg.norm(elbow - shoulder, axis=-1, keepdims=True)
    short = elbow - 7.0 * unit                                     # 7 px short of the elbow, on the bone
    along, across = bench.along_and_across(short, shoulder, elbow)
    np.testing.assert_allclose(along, -7.0)
    np.testing.assert_allclose(across, 0.0, atol=1e-9)
    # a bone pointing right in the image, the elbow seen 2 px lower (y down): clockwise on screen, across > 0
    along, across = bench.along_and_across(np.array([[10.0, 2.0]]), np.zeros((1, 2)), np.array([[10.0, 0.0]]))
    np.testing.assert_allclose((along[0], across[0]), (0.0, 2.0))
    shoulder[3] = np.nan
    elbow[4] = shoulder[4]                                         # a bone of no length
    along, _ = bench.along_and_across(pred, shoulder, elbow)
    assert np.isnan(along[[3, 4]]).all() and np.isfinite(np.delete(along, [3, 4])).all()


def test_upper_arm_figures_tell_a_shoulder_offset_from_a_short_arm():
    """The detectors agree on the elbow and MediaPipe's shoulder sits 10 px higher: its upper arm is 10 px longer.
    An avatar on MediaPipe's shoulder with OpenPose's arm length falls 10 px short of both elbows, along the arm."""
    bench = load_benchmark("openpose_reference")
    t = 8
    op_arm = np.tile(np.array([[100.0, 100.0], [100.0, 300.0]]), (t, 1, 1))       # shoulder, elbow; bone down
    mp_arm = op_arm.copy()
    mp_arm[:, 0, 1] -= 10.0
    avatar = mp_arm.copy()
    avatar[:, 1, 1] -= 10.0                                                          # 200 px long, like OpenPose's
    detected = {"mediapipe": {"left": mp_arm}, "openpose": {"left": op_arm}}
    out = bench.upper_arm_figures(detected, {"smooth": {"left": avatar}}, torso_px=200.0)
    assert out["detectors"]["left"]["shoulder"]["mediapipe_minus_openpose_px"] == [0.0, -10.0]
    assert out["detectors"]["left"]["elbow"]["distance_torso_percent"] == 0.0
    assert out["length_torso_percent"]["left"] == {"mediapipe": 105.0, "openpose": 100.0, "smooth": 100.0}
    for against in ("against_mediapipe", "against_openpose"):
        figures = out["elbow_error"]["smooth"]["left"][against]
        assert figures["along_torso_percent"] == -5.0 and figures["abs_across_torso_percent"] == 0.0
        assert figures["frames"] == t
