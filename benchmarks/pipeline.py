"""Benchmark of the embedded default end to end (issue 4): all seven operators on the shared real videos.

    python benchmarks/pipeline.py --json [--videos ../shared/data/videos] [--workers 2] [--model-dir DIR]
                                  [--set hand.backend=litert ...]

Each worker is a process of its own that runs exactly what a shard worker runs (`workflow.run.runner.ShardWorker`:
`annotate_video` = decode once + keypoints -> detect -> body, hand over the frame batches, then `run_geometry` =
align -> depth -> refine -> smooth), with torch and OpenCV on one thread each (one worker per core). Workers load their
models first (`setup`, timed apart); then each pass hands the videos out, longest first, to whichever worker is
free, and its wall time runs from handing out the first video to receiving the last result.

Passes: `320x240` (the clips of that size), `all` (every video found) and `shard` (every video
`--shard-repeats` times, default 4, each copy a video of its own). With a handful of videos of unequal length the
`all` pass mostly measures load imbalance (two workers, three clips: one worker idles while the other finishes the
last clip); a shard of a real corpus holds hundreds of videos, so `shard` is the throughput a cluster worker pair
sees, and `all` stays as the figure earlier runs printed.
Prints ONE JSON object:
- frames_per_s: frames of the `all` pass / its wall time (all workers together); frames_per_s_320x240 and
  frames_per_s_shard likewise, for their passes; worker_idle_share per pass: 1 - busy time / (workers x wall);
  frames_per_s_including_setup charges the workers' start-up (model loading) to the `all` pass;
- model_seconds_share: time inside estimator inference (the operators' stats.model_seconds, measured with
  ModelTimer: MediaPipe Pose and Hands graph calls, and the closed-form body IK, which is the embedded body
  estimator) / the workers' busy time (each worker's wall time from its first video's start to its last's end,
  summed); outside_inference_share = 1 - that; outside_network_inference_share counts the closed-form body IK
  (no network) outside inference too (body_ik_seconds is its time); model_seconds_share_of_wall: the same over workers x wall
  (counts a worker idling at the end of a pass as outside inference too);
- operator_seconds: per operator (and decode, and the rest of the worker's loop: "other") seconds summed over the
  workers, and operator_share: each as a fraction of the busy time; ms_per_frame: each / the pass's frames (one
  worker's ms per frame, whatever the number of workers); setup_seconds per worker; the face operator
  (issue 11) is `face`; its SMPL-X face fit runs inside `align` (benchmarks/face.py times it apart);
- per_clip: frames, size, seconds, frames_per_s (one worker), model share, per-operator seconds;
- floors: frames_per_s_320x240 >= 15 and outside_inference_share <= 0.15 in every pass (issue 4, 2-core machine);
- machine: cores, and the 1-minute load average before and after (the figures drop when other work shares the
  cores: read them against it);
- config_overrides: the `--set section.key=value` changes (as benchmarks/realvideo.py takes them), e.g.
  `--set hand.backend=litert` for the hand backend that runs the wheel's networks directly, `--set
  keypoints.backend=litert` for the keypoints backend that does.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DEFAULT_VIDEOS = Path(__file__).resolve().parents[1] / "../shared/data/videos"
IMAGE_STAGES = ("keypoints", "detect", "body", "hand", "face")
GEOMETRY_STAGES = ("align", "depth", "refine", "smooth")
FLOOR_FRAMES_PER_S = 15.0
FLOOR_OUTSIDE_INFERENCE = 0.15


def _worker(model_dir: str, tasks: "mp.Queue", results: "mp.Queue",
            overrides: dict[str, dict[str, Any]] | None = None) -> None:
    """One benchmark worker: set up a ShardWorker, then annotate videos from `tasks` until it gets None."""
    os.environ.setdefault("MPLCONFIGDIR", tempfile.mkdtemp(prefix="mpl_"))
    import cv2
    import torch

    torch.set_num_threads(1)  # one worker per core: torch's default of one thread per core oversubscribes
    cv2.setNumThreads(1)
    from tamaththul3d.workflow.config import Config
    from tamaththul3d.workflow.run.runner import ShardWorker

    worker = ShardWorker(Config().replace(body_model={"path": model_dir, "allow_standin": False},
                                          **(overrides or {})))
    t0 = time.perf_counter()
    worker.setup()
    results.put({"kind": "ready", "pid": os.getpid(), "setup_seconds": time.perf_counter() - t0})
    while (task := tasks.get()) is not None:
        video_id, path = task
        ops = worker.operators
        before = {n: (op.stats.seconds, op.stats.model_seconds) for n, op in ops.items()}
        start = time.perf_counter()
        result = worker.annotate_video(video_id, path)
        worker.run_geometry(result.tables)
        end = time.perf_counter()
        results.put({
            "kind": "video", "pid": os.getpid(), "video_id": video_id, "frames": result.frames,
            "width": result.tables["keypoints"].column("image_width")[0].as_py(),
            "height": result.tables["keypoints"].column("image_height")[0].as_py(),
            "start": start, "end": end, "seconds": end - start,
            "decode_seconds": result.seconds_by_stage["decode"],
            "operator_seconds": {n: op.stats.seconds - before[n][0] for n, op in ops.items()},
            "model_seconds": {n: op.stats.model_seconds - before[n][1] for n, op in ops.items()},
        })


def _video_size(path: Path) -> tuple[int, int, int]:
    import cv2

    cap = cv2.VideoCapture(str(path))
    try:
        return (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
                int(cap.get(cv2.CAP_PROP_FRAME_COUNT)))
    finally:
        cap.release()


def _run_pass(videos: list[Path], tasks: "mp.Queue", results: "mp.Queue", repeats: int = 1) -> dict[str, Any]:
    """Hand `videos` out `repeats` times over (longest first) and collect their results; wall time from the first
    hand-out to the last result."""
    order = sorted(videos, key=lambda p: -_video_size(p)[2]) * repeats
    t0 = time.perf_counter()
    for copy, path in enumerate(order):
        tasks.put((path.stem if repeats == 1 else f"{path.stem}#{copy}", str(path)))
    done = [results.get() for _ in order]
    wall = time.perf_counter() - t0
    errors = [d for d in done if d["kind"] != "video"]
    if errors:
        raise RuntimeError(f"a worker reported {errors}")
    return summarise(done, wall)


def summarise(done: list[dict[str, Any]], wall: float) -> dict[str, Any]:
    """Figures of one pass from its per-video results and wall time (see the module docstring)."""
    frames = sum(d["frames"] for d in done)
    busy = 0.0
    for pid in {d["pid"] for d in done}:
        mine = [d for d in done if d["pid"] == pid]
        busy += max(d["end"] for d in mine) - min(d["start"] for d in mine)
    workers = len({d["pid"] for d in done})
    names = IMAGE_STAGES + GEOMETRY_STAGES
    op_seconds = {n: sum(d["operator_seconds"][n] for d in done) for n in names}
    op_seconds["decode"] = sum(d["decode_seconds"] for d in done)
    op_seconds["other"] = busy - sum(op_seconds.values())
    model = sum(sum(d["model_seconds"].values()) for d in done)
    # The embedded body "estimator" is closed-form IK on MediaPipe's world landmarks, not a network: report the
    # split both ways (IK counted as inference, as the body operator's ModelTimer does, and IK counted outside).
    body_ik = sum(d["model_seconds"].get("body", 0.0) for d in done)
    per_clip = {}
    for d in sorted(done, key=lambda d: d["video_id"]):
        clip_model = sum(d["model_seconds"].values())
        per_clip[d["video_id"]] = {
            "frames": d["frames"], "size": f"{d['width']}x{d['height']}", "seconds": round(d["seconds"], 3),
            "frames_per_s_one_worker": round(d["frames"] / d["seconds"], 2),
            "model_seconds_share": round(clip_model / d["seconds"], 4),
            "ms_per_frame": {n: round(1e3 * d["operator_seconds"][n] / d["frames"], 2) for n in names}
            | {"decode": round(1e3 * d["decode_seconds"] / d["frames"], 2)},
            "model_ms_per_frame": {n: round(1e3 * d["model_seconds"][n] / d["frames"], 2)
                                   for n in names if d["model_seconds"][n] > 0},
        }
    return {
        "videos": len(done), "workers_used": workers, "frames": frames, "wall_seconds": round(wall, 3),
        "frames_per_s": round(frames / wall, 2), "busy_seconds": round(busy, 3),
        "worker_idle_share": round(1 - busy / (workers * wall), 4),
        "model_seconds": round(model, 3), "model_seconds_share": round(model / busy, 4),
        "outside_inference_share": round(1 - model / busy, 4),
        "body_ik_seconds": round(body_ik, 3),
        "network_seconds_share": round((model - body_ik) / busy, 4),
        "outside_network_inference_share": round(1 - (model - body_ik) / busy, 4),
        "model_seconds_share_of_wall": round(model / (workers * wall), 4),
        "operator_seconds": {n: round(s, 3) for n, s in op_seconds.items()},
        "operator_share": {n: round(s / busy, 4) for n, s in op_seconds.items()},
        "ms_per_frame": {n: round(1e3 * s / frames, 2) for n, s in op_seconds.items()},
        "per_clip": per_clip,
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--videos", type=Path, default=DEFAULT_VIDEOS, help="folder of .mp4 files")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (one per core)")
    ap.add_argument("--model-dir", type=Path, default=None,
                    help="folder with smplx/SMPLX_NEUTRAL.npz (default: a fresh stand-in in a temp folder)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="config override (repeatable), e.g. hand.backend=litert")
    ap.add_argument("--shard-repeats", type=int, default=4,
                    help="copies of the video set in the `shard` pass (0: no shard pass)")
    ap.add_argument("--json", action="store_true", help="print the JSON object only")
    args = ap.parse_args(argv)
    from tamaththul3d.workflow.cli import parse_overrides
    overrides = parse_overrides(args.set)

    videos = sorted(args.videos.glob("*.mp4"))
    if not videos:
        raise SystemExit(f"no .mp4 videos under {args.videos.resolve()} (the shared sample data lives in "
                         "../shared/data/videos next to the project root); pass --videos")
    model_dir = args.model_dir
    if model_dir is None:
        from tamaththul3d.kinematics.standin import write_standin_model
        model_dir = Path(tempfile.mkdtemp(prefix="bench_standin_"))
        write_standin_model(model_dir)
    small = [v for v in videos if _video_size(v)[:2] == (320, 240)]
    # Other work on the machine takes cores from the workers: record the load, to read the figures against.
    load_before = round(os.getloadavg()[0], 2)

    ctx = mp.get_context("spawn")  # fresh interpreters: no MediaPipe/torch state forked from this one
    tasks, results = ctx.Queue(), ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(str(model_dir), tasks, results, overrides), daemon=True)
             for _ in range(args.workers)]
    for p in procs:
        p.start()
    try:
        ready = [results.get(timeout=300) for _ in procs]
        passes = {}
        if small:
            passes["320x240"] = _run_pass(small, tasks, results)
        passes["all"] = _run_pass(videos, tasks, results)
        if args.shard_repeats > 0:
            passes["shard"] = _run_pass(videos, tasks, results, args.shard_repeats)
    finally:
        for _ in procs:
            tasks.put(None)
        for p in procs:
            p.join(timeout=30)
            if p.is_alive():
                p.terminate()

    main_pass = passes["all"]
    small_pass = passes.get("320x240")
    out = {
        "benchmark": "embedded default end to end (mediapipe keypoints/body/hand, align, refine, smooth)",
        "config_overrides": overrides,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "workers": args.workers,
                    "threads_per_worker": 1, "load_average_1min_before": load_before,
                    "load_average_1min_after": round(os.getloadavg()[0], 2)},
        "setup_seconds": [round(r["setup_seconds"], 3) for r in ready],
        "frames_per_s": main_pass["frames_per_s"],
        "frames_per_s_320x240": small_pass["frames_per_s"] if small_pass else None,
        "frames_per_s_shard": passes["shard"]["frames_per_s"] if "shard" in passes else None,
        # The same, charging one worker start-up (model loading, in parallel on every worker) to the `all` pass.
        "frames_per_s_including_setup": round(main_pass["frames"] / (main_pass["wall_seconds"]
                                                                     + max(r["setup_seconds"] for r in ready)), 2),
        "model_seconds_share": main_pass["model_seconds_share"],
        "outside_inference_share": main_pass["outside_inference_share"],
        "outside_network_inference_share": main_pass["outside_network_inference_share"],
        "model_seconds_share_of_wall": main_pass["model_seconds_share_of_wall"],
        "operator_share": main_pass["operator_share"],
        "passes": passes,
    }
    out["floors"] = {
        "frames_per_s_320x240_ge_15": bool(small_pass and small_pass["frames_per_s"] >= FLOOR_FRAMES_PER_S),
        "outside_inference_le_0.15": max(p["outside_inference_share"] for p in passes.values())
        <= FLOOR_OUTSIDE_INFERENCE,
    }
    print(json.dumps(out, indent=None if args.json else 2))
    return out


if __name__ == "__main__":
    main()
