"""Dropped frames on the shared REAL clips: does the annotation at the frames a video kept stay what it is at the
full frame rate? (operators/smooth.py, `difference_stencils`.)

    python benchmarks/dropped_frames.py --json [--videos ../shared/data/videos] [--every 6] [--run 3]

Phone recordings drop frames and change their frame rate in low light; the container's timestamps say when each
kept frame was taken. Per clip: the embedded default annotates the full clip once (`ShardWorker.annotate_video`),
then the geometry (align -> refine -> smooth, `run_geometry`) runs on
- the full clip,
- the same clip with every `--every`-th frame dropped and one run of `--run` frames dropped in the middle (the
  image operators' tables of the kept frames, their timestamps as decoded), smoothed at the frames' real times
  (`real_times`, the smoother's default) and with every step taken as the median step (`equal_steps`, what the
  smoother did before `difference_stencils`: `equal_step_times` in place of `smooth.sampling_times`).
Printed per clip and variant: `vs_full_rate_body_mm` / `_hands_mm`, the mean distance of the smoothed body joints
(0..21) and finger joints (25..54) from the full-rate annotation at the same frames, pelvis-relative (so that the
per-video camera and depth, which refine estimates from the frames it is given, do not hide the motion); and the
image agreement after smoothing (`benchmarks/realvideo.py`'s: hand joints vs the hand estimator's landmarks in hand
sizes, the worst arm joint in % of the signer box). One process, one thread; the stand-in body model.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from realvideo import DEFAULT_VIDEOS, clip_figures, clip_paths, embedded_worker  # noqa: E402

BODY_JOINTS = slice(0, 22)
FINGER_JOINTS = slice(25, 55)


def drop_mask(n: int, every: int, run: int) -> np.ndarray:
    """(n,) bool, True = kept: every `every`-th frame dropped (frames every - 1, 2 every - 1, ...) and a run of
    `run` frames from the middle; the first and last frames are always kept."""
    keep = np.ones(n, bool)
    if every > 1:
        keep[every - 1::every] = False
    middle = n // 2
    keep[middle:middle + max(run, 0)] = False
    keep[[0, n - 1]] = True
    return keep


def pelvis_relative_difference_mm(joints_a: np.ndarray, joints_b: np.ndarray, joints: slice) -> float:
    """Mean distance (mm) of joints_a from joints_b (both (N, J, 3) m, camera frame) after subtracting each
    frame's pelvis (joint 0) from each."""
    a = joints_a - joints_a[:, :1]
    b = joints_b - joints_b[:, :1]
    return float(np.linalg.norm(a[:, joints] - b[:, joints], axis=-1).mean() * 1000.0)


def equal_step_times(video_ids: np.ndarray, timestamps_s: np.ndarray) -> np.ndarray:
    """(T,) s: each video's frames at equal steps of its median step from its first timestamp. In place of
    `smooth.sampling_times` this is what the smoother did before `difference_stencils`: the plain stencils scaled
    to the video's median frame rate (`frame_rate_scale`), and plain differences in its noise estimates."""
    from tamaththul3d.operators.fit import temporal as tp

    vids = np.asarray(video_ids)
    t = np.asarray(timestamps_s, np.float64)
    first = np.r_[True, vids[1:] != vids[:-1]] if len(t) else np.zeros(0, bool)
    start = np.maximum.accumulate(np.where(first, np.arange(len(t)), 0))
    return t[start] + (np.arange(len(t)) - start) / tp.frame_rates(vids, t)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--videos", type=Path, default=DEFAULT_VIDEOS, help="folder of .mp4 files")
    ap.add_argument("--every", type=int, default=6, help="drop every N-th frame (default 6)")
    ap.add_argument("--run", type=int, default=3, help="and a run of this many frames mid-clip (default 3)")
    ap.add_argument("--json", action="store_true", help="print the JSON object only, on one line")
    args = ap.parse_args(argv)

    import pyarrow as pa

    from tamaththul3d.kinematics.body_model import load_body_model
    from tamaththul3d.operators import image_agreement as ia
    from tamaththul3d.operators import smooth as sm

    videos = clip_paths(args.videos)
    worker, config, model_dir = embedded_worker()
    body_model = load_body_model(model_dir)
    real_times = sm.sampling_times
    per_clip: dict[str, Any] = {}
    for path in videos:
        annotated = worker.annotate_video(path.stem, str(path)).tables
        n = annotated["keypoints"].num_rows
        keep = drop_mask(n, args.every, args.run)
        rows = pa.array(np.flatnonzero(keep))
        full = worker.run_geometry(annotated)
        full_joints = ia.table_joints(full["smoothed"].take(rows), body_model)
        kept = {name: table.take(rows) for name, table in annotated.items()}
        out: dict[str, Any] = {"frames": n, "frames_kept": int(keep.sum())}
        for variant, times in (("equal_steps", equal_step_times), ("real_times", real_times)):
            sm.sampling_times = times               # smooth_tables looks it up at call time
            try:
                tables = {**kept, **worker.run_geometry(kept)}
            finally:
                sm.sampling_times = real_times
            joints = ia.table_joints(tables["smoothed"], body_model)
            figures = clip_figures(tables, body_model, config.body.camera)["stages"]["smooth"]
            out[variant] = {
                "vs_full_rate_body_mm": round(pelvis_relative_difference_mm(joints, full_joints, BODY_JOINTS), 3),
                "vs_full_rate_hands_mm": round(pelvis_relative_difference_mm(joints, full_joints, FINGER_JOINTS), 3),
                "hand_sizes": {s: figures[s]["hand_sizes"] for s in ia.SIDES},
                "arm_worst_box_percent": {s: figures[s]["arm_worst_box_percent"] for s in ia.SIDES},
            }
        per_clip[path.stem] = out
    result = {"benchmark": "dropped frames on the shared real clips (embedded default)",
              "every": args.every, "run": args.run, "per_clip": per_clip}
    print(json.dumps(result, indent=None if args.json else 1))
    return result


if __name__ == "__main__":
    main()
