"""benchmarks/pipeline.py's figures from per-video results, and benchmarks/gpu_onnx.py end to end with tiny ViTs on
the CPU provider (the real sizes need a CUDA machine)."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from benchmark_modules import load_benchmark

def _video(pid, video_id, frames, start, end, model_share):
    names = ("keypoints", "detect", "body", "hand", "face", "align", "depth", "refine", "smooth")
    seconds = end - start
    op = {n: 0.0 for n in names}
    op["keypoints"], op["hand"], op["refine"] = 0.5 * seconds, 0.4 * seconds, 0.05 * seconds
    model = {n: 0.0 for n in names}
    model["keypoints"], model["hand"] = 0.5 * model_share * seconds, 0.5 * model_share * seconds
    return {"kind": "video", "pid": pid, "video_id": video_id, "frames": frames, "width": 320, "height": 240,
            "start": start, "end": end, "seconds": seconds, "decode_seconds": 0.02 * seconds,
            "operator_seconds": op, "model_seconds": model}


def test_pipeline_summary_figures():
    pipeline = load_benchmark("pipeline")
    done = [_video(1, "a", 100, 0.0, 4.0, 0.9), _video(2, "b", 60, 0.0, 3.0, 0.8), _video(2, "c", 20, 3.0, 4.0, 0.9)]
    out = pipeline.summarise(done, wall=4.0)
    assert out["frames"] == 180 and out["workers_used"] == 2
    assert out["frames_per_s"] == pytest.approx(45.0)
    assert out["busy_seconds"] == pytest.approx(8.0)
    model = 0.9 * 4 + 0.8 * 3 + 0.9 * 1
    assert out["model_seconds_share"] == pytest.approx(model / 8.0, abs=1e-4)
    assert out["outside_inference_share"] == pytest.approx(1 - model / 8.0, abs=1e-4)
    assert out["model_seconds_share_of_wall"] == pytest.approx(model / 8.0, abs=1e-4)  # nobody idled
    # The per-operator split covers the busy time exactly ("other" is the rest of the worker loop).
    assert sum(out["operator_seconds"].values()) == pytest.approx(8.0, abs=1e-3)
    assert out["per_clip"]["b"]["frames_per_s_one_worker"] == pytest.approx(20.0)
    # ms per frame of each operator: its seconds over all workers / the pass's frames
    assert out["ms_per_frame"]["keypoints"] == pytest.approx(1e3 * 0.5 * 8.0 / 180, abs=0.01)
    # A worker idling at the end counts against the wall share, not the busy share.
    idle = pipeline.summarise(done, wall=6.0)
    assert idle["model_seconds_share"] == out["model_seconds_share"]
    assert idle["model_seconds_share_of_wall"] < out["model_seconds_share_of_wall"]
    assert out["worker_idle_share"] == pytest.approx(0.0) and idle["worker_idle_share"] == pytest.approx(1 - 8 / 12, abs=1e-4)


@pytest.mark.slow
def test_gpu_onnx_tiny_runs_and_refuses_to_time_cpu_as_gpu(capsys, tmp_path):
    pytest.importorskip("onnx", reason="exporting needs the onnx package (dev extra)")
    ort = pytest.importorskip("onnxruntime")
    os.environ.setdefault("XDG_CACHE_HOME", str(tmp_path / "cache"))
    gpu = load_benchmark("gpu_onnx")
    result = gpu.main(["--tiny", "--iters", "1", "--warmup", "1", "--frames", "2", "--out-dir", str(tmp_path)])
    assert result["tiny"]
    for name in ("body", "hand"):
        model = result["models"][name]
        assert Path(model["path"]).is_file() and Path(model["path"]).parent == tmp_path
        assert model["architecture"]["embed_dim"] == 32 and model["architecture"]["depth"] == 1
        assert 0 < model["head_params"] < model["params"] and "linear head" in model["timed"]
    # The tiny export is keyed by its size: a full run in the same folder would export (and time) its own.
    assert "_d32x1h2.onnx" in result["models"]["body"]["path"] and "paper_comparison" in result
    again = gpu.main(["--tiny", "--iters", "1", "--warmup", "1", "--frames", "2", "--out-dir", str(tmp_path)])
    assert again["models"]["hand"]["export_reused"] and not result["models"]["hand"]["export_reused"]
    for name in ("body", "hand"):
        assert set(result[name]["network_ms_per_frame"]) == {"1", "2"}
        assert all(v > 0 for v in result[name]["network_ms_per_frame"].values())
        assert result[name]["backend_ms_per_frame"] > 0
    assert result["pipeline_ms_per_frame"] == pytest.approx(
        result["body"]["backend_ms_per_frame"] + result["hand"]["backend_ms_per_frame"], abs=1e-3)
    assert result["on_cuda"] == ("CUDAExecutionProvider" in ort.get_available_providers())
    assert capsys.readouterr().out.strip().startswith("{")
    if "CUDAExecutionProvider" not in ort.get_available_providers():
        with pytest.raises(SystemExit, match="no CUDAExecutionProvider"):
            gpu.main([])


@pytest.mark.slow
@pytest.mark.ray
def test_scale_quick_mode_counts_every_video_once_across_a_killed_driver(tmp_path):
    """benchmarks/scale.py on a small corpus: the driver is SIGKILLed part way, `resume` runs exactly the shards
    that were not complete (measured from the ledger), reruns none that were, and every video is done once.
    (Its timing floors are for the 30,000-video run; only the counts are checked here.)"""
    import json
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, str(root / "benchmarks" / "scale.py"), "--videos", "30", "--shard-size",
                          "3", "--kill-at", "0.4", "--out", str(tmp_path / "work"), "--json"],
                         capture_output=True, text=True, timeout=480, cwd=root)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["killed"] and result["resume_rc"] == 0, out.stderr[-2000:]
    assert result["completed_videos"] == 30 and result["failed_videos"] == 0
    assert result["completed_shards_rerun"] == 0
    assert result["resumed_shards"] == result["resumed_shards_expected"] >= 1
    assert result["completed_before_kill"] + result["resumed_shards"] == result["shards"] == 10


def test_face_benchmark_synthetic_section(body_model):
    face = load_benchmark("face")
    out = face.synthetic_recovery(body_model, frames=60, seed=3)
    assert out["frames"] == 60 and len(out["expression_correlation"]) == 10
    assert out["floors"]["jaw_mean_le_2deg"] and out["floors"]["expression_corr_ge_0.95"], out


@pytest.mark.slow
def test_preview_benchmark_figures():
    """benchmarks/preview.py end to end on a tiny clip: every frame written, the figures present and consistent."""
    out = load_benchmark("preview").run(frames=4, width=160, height=120)
    assert out["frames_written"] == 4 and out["frames"] == 4
    assert out["seconds"] > 0 and out["frames_per_s"] == pytest.approx(4 / out["seconds"], rel=0.01)
    assert out["faces"] > 10_000 and out["covered_px"] > 100 and out["rasterize_ms"] > 0


@pytest.mark.slow
def test_integration_quick_mode_figures_that_are_not_timings(standin_model_dir, capsys):
    """benchmarks/integration.py on a small synthetic shard: every floor that is not a timing holds (the exact
    wrist alignment, no broken wrists after alignment, >= 80% jitter reduction, the ablation's hand ordering,
    modularity, refinement under perturbed shoulders). Timings stay in the benchmark itself."""
    integration = load_benchmark("integration")
    out = integration.main(["--json", "--videos", "4", "--frames", "60", "--reference-frames", "2",
                            "--batched-reference-frames", "20", "--mesh-stride", "10",
                            "--depth-videos", "1", "--contact-scenes", "0", "--model", str(standin_model_dir)])
    capsys.readouterr()
    timing = {"chain_us_per_frame<=1000", "speedup>=100"}
    failed = {k for k, ok in out["floors"].items() if not ok and k not in timing}
    assert not failed, (failed, out["floors"])
    assert out["wrist_rotation_error_max_rad"] < 1e-5 and out["broken_wrist_rate_aligned"] == 0.0
    assert out["jitter_reduction"] >= 0.8
    assert out["batched_smplx_reference_frames"] == 20 and out["batched_smplx_reference_us_per_frame"] > 0
    depth = out["depth_and_contact"]["wrist_depth_error_mm"]
    assert out["depth_and_contact"]["contact"] is None and depth["videos"] == 1
    # The depth-error model makes MediaPipe's world wrists worse; the chain does not read them (yet).
    assert depth["mediapipe_like_depth"]["observed_world_landmarks"] > depth["default"]["observed_world_landmarks"]
    assert depth["default"]["smoothed"]["pelvis_relative"] > 0
    # The face's depth holds the avatar's distance from the camera steady from frame to frame (the head row).
    profile = {name: depth[name]["refined"]["head_depth_profile_percent"] for name in ("default", "without_faces")}
    assert profile["default"] < 0.5 * profile["without_faces"], profile


@pytest.mark.slow
def test_long_video_streams_its_frames(tmp_path, capsys):
    """benchmarks/long_video.py on a one-minute 320x240 video (1500 frames) through run_shard: the video is done,
    every frame annotated, decoded frames stream one batch at a time and the workflow's own per-frame state (the
    stage tables) stays a few KB per frame. (The 20-minute figure is the benchmark's; see the closing note.)"""
    long_video = load_benchmark("long_video")
    out = long_video.main(["--minutes", "1", "--out", str(tmp_path / "work"), "--json"])
    capsys.readouterr()
    assert out["videos_done"] == 1 and not out["failures"] and out["frames"] == 1500
    assert out["decoded_batch_mb"] < 8
    # The largest part is the faces table: 478 Face Mesh points x (2 + 3) floats = 9.3 KB a frame.
    assert out["stage_table_kb_per_frame"] < 24, out


def _columns(table_name: str, **arrays):
    """A pyarrow table of some of a declared table's columns (their fields, shape metadata and all)."""
    import pyarrow as pa

    from tamaththul3d import schemas

    schema = schemas.get(table_name)
    fields = [schema.field(k) for k in arrays]
    columns = [schemas.numpy_to_column(v, f) if pa.types.is_fixed_size_list(f.type) else pa.array(v, type=f.type)
               for f, v in zip(fields, arrays.values())]
    return pa.table(columns, schema=pa.schema(fields))


def test_realvideo_splits_the_detectors_wrist_offset_along_and_across_the_hand():
    """A pose wrist 0.3 hand sizes towards the knuckles and 0.1 to the side of the hand's wrist landmark, hands
    turned at random, with noise: the benchmark's offset in the hand frame recovers both; low-confidence wrists
    and frames without a hand are left out, and a side with fewer than 3 frames is None."""
    import numpy as np

    realvideo = load_benchmark("realvideo")
    rng = np.random.default_rng(0)
    n = 400
    angle = rng.uniform(-np.pi, np.pi, n)
    size = rng.uniform(20.0, 80.0, n)
    axis = np.stack([np.cos(angle), np.sin(angle)], -1)
    across = np.stack([-axis[:, 1], axis[:, 0]], -1)          # +90 degrees from the axis, as the benchmark's y
    wrist = rng.uniform(100.0, 500.0, (n, 2))
    hand = np.full((n, 21, 2), np.nan)
    hand[:, 0], hand[:, 9] = wrist, wrist + size[:, None] * axis
    pose = np.full((n, 33, 2), 300.0)
    pose[:, 16] = wrist + size[:, None] * (0.3 * axis + 0.1 * across + rng.normal(0.0, 0.05, (n, 2)))
    conf = np.ones((n, 33))
    conf[:50, 16] = 0.2                                        # not seen: not judged
    pose[:50, 16] += 1e4
    keypoints = _columns("keypoints", keypoints_2d=pose, keypoints_conf=conf)
    hands = _columns("hands", left_keypoints_2d=np.full((n, 21, 2), np.nan), right_keypoints_2d=hand)
    out = realvideo.detector_wrist_offset(keypoints, hands)
    assert out["left"] is None
    right = out["right"]
    assert right["frames"] == n - 50
    assert abs(right["along_mean"] - 0.3) < 0.01 and abs(right["across_mean"] - 0.1) < 0.01, right
    assert 0.03 < right["along_std"] < 0.07 and 0.03 < right["across_std"] < 0.07, right


def _flip_x(points, width):
    """points (..., 2) px as a detector would see them in the frame mirrored left to right: u -> width - u."""
    out = points.copy()
    out[..., 0] = width - out[..., 0]
    return out


def _arm_side_swap(bench):
    """(33,) the MediaPipe Pose landmark order with the arms' left and right landmarks swapped."""
    import numpy as np

    swap = np.arange(33)
    for a, b in bench.ARM_PAIRS.values():
        swap[[a, b]] = [b, a]
    return swap


def test_detector_consistency_maps_the_mirrored_run_back_and_measures_what_differs():
    """A mirror-exact detector (the mirrored run's landmarks at W - u, sides swapped) scores 0; moving the mirrored
    run's left wrist by 3 px and its right hand by 0.2 hand sizes shows up as exactly that, on the original's right
    side; a low-confidence landmark and a hand only one run found are left out (and counted)."""
    import numpy as np

    bench = load_benchmark("detector_consistency")
    rng = np.random.default_rng(1)
    n, width = 30, 640
    pose = rng.uniform(50.0, 590.0, (n, 33, 2))
    conf = np.ones((n, 33))
    hand = {"left": rng.uniform(50.0, 590.0, (n, 21, 2)), "right": rng.uniform(50.0, 590.0, (n, 21, 2))}
    hand["right"][5] = np.nan                                     # not found in the original: one run only
    boxes = np.tile([100.0, 20.0, 500.0, 220.0], (n, 1))           # 200 px tall

    def mirrored(points):
        return _flip_x(points, width)

    swap = _arm_side_swap(bench)
    original = {"keypoints": _columns("keypoints", image_width=np.full(n, width, np.int32), keypoints_2d=pose,
                                      keypoints_conf=conf),
                "detections": _columns("detections", person_box=boxes),
                "hands": _columns("hands", left_keypoints_2d=hand["left"], right_keypoints_2d=hand["right"])}
    flip_pose, flip_conf = mirrored(pose)[:, swap], conf[:, swap].copy()
    flip_left = mirrored(hand["right"])
    flip_left[5] = rng.uniform(50.0, 590.0, (21, 2))              # the mirrored run found it

    def run(pose_b, conf_b, left_b, right_b):
        return bench.consistency(original, {
            "keypoints": _columns("keypoints", image_width=np.full(n, width, np.int32), keypoints_2d=pose_b,
                                  keypoints_conf=conf_b),
            "hands": _columns("hands", left_keypoints_2d=left_b, right_keypoints_2d=right_b)})

    exact = run(flip_pose, flip_conf, flip_left, mirrored(hand["left"]))
    assert exact["arm_worst_box_percent"] == 0.0
    assert exact["hands"]["left"]["hand_sizes"] == 0.0 and exact["hands"]["right"]["frames_both"] == n - 1
    assert exact["hands"]["right"]["frames_one_run_only"] == 1
    moved_pose = flip_pose.copy()
    moved_pose[:, 15, 1] += 3.0                                   # the mirrored run's left wrist = original right
    flip_conf[:10, 16] = 0.1                                      # the original's left wrist unseen there
    size = np.linalg.norm(hand["right"][:, 9] - hand["right"][:, 0], axis=-1)
    moved_hand = flip_left.copy()
    moved_hand[:, :, 1] += 0.2 * np.nan_to_num(size)[:, None]     # the mirrored left hand = the original's right
    moved = run(moved_pose, flip_conf, flip_left, mirrored(hand["left"]))
    assert moved["pose"]["wrist"]["frames"] == 2 * n - 10
    assert moved["pose"]["wrist"]["px"] == pytest.approx(3.0 * n / (2 * n - 10), abs=1e-3)
    assert moved["pose"]["elbow"]["px"] == 0.0
    shifted = run(flip_pose, conf[:, swap], moved_hand, mirrored(hand["left"]))
    assert shifted["hands"]["right"]["hand_sizes"] == pytest.approx(0.2, abs=1e-4)
    assert shifted["hands"]["left"]["hand_sizes"] == 0.0


def test_detector_consistency_held_out_evidence_is_the_mirrored_run_mapped_back():
    """mirrored_evidence of a mirror-exact run is the original's own arm and hand landmarks (sides swapped back);
    a hand the mirrored run did not find stays missing."""
    import numpy as np
    from tamaththul3d import schemas

    bench = load_benchmark("detector_consistency")
    rng = np.random.default_rng(2)
    n, width = 12, 480
    pose = rng.uniform(10.0, 470.0, (n, 33, 2))
    conf = rng.uniform(0.0, 1.0, (n, 33))
    hand = {s: rng.uniform(10.0, 470.0, (n, 21, 2)) for s in ("left", "right")}
    hand["left"][3] = np.nan

    def flip(points):
        return _flip_x(points, width)

    swap = _arm_side_swap(bench)
    columns = dict(image_width=np.full(n, width, np.int32))
    original = {"keypoints": _columns("keypoints", **columns, keypoints_2d=pose, keypoints_conf=conf),
                "hands": _columns("hands", left_keypoints_2d=hand["left"], right_keypoints_2d=hand["right"])}
    mirrored = {"keypoints": _columns("keypoints", **columns, keypoints_2d=flip(pose)[:, swap],
                                      keypoints_conf=conf[:, swap]),
                "hands": _columns("hands", left_keypoints_2d=flip(hand["right"]),
                                  right_keypoints_2d=flip(hand["left"]))}
    kp, hands = bench.mirrored_evidence(original, mirrored)
    arm = [j for pair in bench.ARM_PAIRS.values() for j in pair]
    np.testing.assert_allclose(schemas.column_to_numpy(kp, "keypoints_2d", np.float64)[:, arm], pose[:, arm],
                               atol=1e-4)
    np.testing.assert_allclose(schemas.column_to_numpy(kp, "keypoints_conf", np.float64)[:, arm], conf[:, arm],
                               atol=1e-6)
    for side in ("left", "right"):
        np.testing.assert_allclose(schemas.column_to_numpy(hands, f"{side}_keypoints_2d", np.float64), hand[side],
                                   atol=1e-4)
    assert np.isnan(schemas.column_to_numpy(hands, "left_keypoints_2d", np.float64)[3]).all()


def test_dropped_frames_benchmark_parts():
    """The drop pattern, the pelvis-relative comparison and the 'equal steps' baseline the benchmark prints."""
    import numpy as np
    from tamaththul3d.operators.fit import temporal as tp

    bench = load_benchmark("dropped_frames")
    keep = bench.drop_mask(40, 6, 3)
    assert keep[0] and keep[-1] and keep.sum() == 40 - 6 - 3
    assert not keep[[5, 11, 17, 20, 21, 22]].any()
    rng = np.random.default_rng(0)
    a = rng.normal(size=(7, 55, 3))
    b = a + np.array([0.3, -0.2, 1.0])                       # the same motion, elsewhere in the camera frame
    assert bench.pelvis_relative_difference_mm(a, b, bench.BODY_JOINTS) == pytest.approx(0.0, abs=1e-9)
    c = b.copy()
    c[:, 30] += [0.0, 0.004, 0.0]                            # one finger joint 4 mm off
    assert bench.pelvis_relative_difference_mm(c, a, bench.FINGER_JOINTS) == pytest.approx(4.0 / 30, rel=1e-9)
    # At equal steps the baseline is the smoother's own times; across a dropped frame it closes the gap, and its
    # differences are the plain stencils at the video's median rate (the smoother's before difference_stencils).
    vids = np.r_[np.zeros(30, int), np.ones(5, int)]
    uniform = np.r_[np.arange(30) / 25.0, 9.0 + np.arange(5) / 30.0]
    np.testing.assert_allclose(bench.equal_step_times(vids, uniform), tp.sampling_times(vids, uniform), atol=1e-12)
    gapped = np.r_[np.delete(np.arange(31), 12) / 25.0, 9.0 + np.arange(5) / 30.0]
    equal = bench.equal_step_times(vids, gapped)
    np.testing.assert_allclose(np.diff(equal[:30]), 1 / 25.0)
    rate = tp.frame_rate_scale(tp.frame_rates(vids, gapped))
    np.testing.assert_allclose(tp.difference_stencils(equal)[3][:27],
                               np.tile(tp.DIFFERENCE_STENCILS[3], (27, 1)) * np.sqrt(rate[:27, 2:3]), rtol=1e-9)
    assert not np.allclose(tp.difference_stencils(equal)[3][:27], tp.difference_stencils(tp.sampling_times(vids, gapped))[3][:27])
