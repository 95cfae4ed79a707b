"""The keypoints operator alone, per backend, interleaved: ms per frame on the shared real videos.

    python benchmarks/keypoints_backends.py --json [--videos ../shared/data/videos] [--backends mediapipe,litert]
                                           [--set keypoints.landmark_runtime=onnxruntime ...]

One process, one thread for torch and OpenCV. Every backend gets its own keypoints operator (set up before timing);
each frame batch of each video is decoded once and handed to every backend in turn, so the backends run under
the same machine load, batch by batch (the figure to compare on a shared machine: an end-to-end run of one backend
after the other sees another load). Prints ONE JSON object: per backend, `ms_per_frame` (the operator call,
whole-frame batches, summed over the videos / frames), `model_ms_per_frame` (inside the networks: the operator's
ModelTimer), `frames_with_pose`, `setup_seconds`; per clip the same; the machine's cores and 1-minute load
average before and after.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.realvideo import DEFAULT_VIDEOS, clip_paths, parse_sets  # noqa: E402


def run(videos: list[Path], backends: list[str], overrides: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Every video through one keypoints operator per backend, batch by batch (module docstring)."""
    import cv2
    import numpy as np
    import torch

    from tamaththul3d.operators.keypoints import KeypointsOperator
    from tamaththul3d.workflow.config import Config
    from tamaththul3d.workflow.run.frames import iter_frame_batches

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    config = Config().replace(**overrides) if overrides else Config()
    ops, setup = {}, {}
    for name in backends:
        op = KeypointsOperator.from_run_config(config.replace(keypoints={**overrides.get("keypoints", {}),
                                                                          "backend": name}))
        t0 = time.perf_counter()
        op.ensure_setup()
        setup[name] = round(time.perf_counter() - t0, 2)
        ops[name] = op
    per_clip: dict[str, dict[str, Any]] = {}
    for path in videos:
        seconds = {name: 0.0 for name in ops}
        model = {name: ops[name].stats.model_seconds for name in ops}
        found = {name: 0 for name in ops}
        frames = 0
        for batch in iter_frame_batches(str(path), config, path.stem):
            frames += len(batch)
            for name, op in ops.items():
                t0 = time.perf_counter()
                table = op({}, batch)
                seconds[name] += time.perf_counter() - t0
                found[name] += int(np.asarray(table.column("pose_detected")).sum())
        per_clip[path.stem] = {"frames": frames, **{name: {
            "ms_per_frame": round(1e3 * seconds[name] / frames, 2),
            "model_ms_per_frame": round(1e3 * (ops[name].stats.model_seconds - model[name]) / frames, 2),
            "frames_with_pose": found[name]} for name in ops}}
    total = sum(c["frames"] for c in per_clip.values())
    summary = {name: {
        "ms_per_frame": round(sum(c[name]["ms_per_frame"] * c["frames"] for c in per_clip.values()) / total, 2),
        "model_ms_per_frame": round(sum(c[name]["model_ms_per_frame"] * c["frames"]
                                        for c in per_clip.values()) / total, 2),
        "frames_with_pose": sum(c[name]["frames_with_pose"] for c in per_clip.values()),
        "setup_seconds": setup[name], "identity": ops[name].provenance()} for name in ops}
    return {"frames": total, "per_backend": summary, "per_clip": per_clip}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--videos", type=Path, default=DEFAULT_VIDEOS, help="folder of .mp4 files")
    ap.add_argument("--backends", default="mediapipe,litert", metavar="A,B", help="[keypoints] backends to compare")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="config override (repeatable), for every backend")
    ap.add_argument("--json", action="store_true", help="print the JSON object only, on one line")
    args = ap.parse_args(argv)
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    load_before = os.getloadavg()[0]
    out = {"benchmark": "keypoints operator per backend, interleaved batch by batch (one process, one thread)",
           "config_overrides": parse_sets(args.set),
           **run(clip_paths(args.videos), backends, parse_sets(args.set)),
           "machine": {"cpus": os.cpu_count(), "load_average_1min_before": round(load_before, 2),
                       "load_average_1min_after": round(os.getloadavg()[0], 2)}}
    print(json.dumps(out, indent=None if args.json else 1))
    return out


if __name__ == "__main__":
    main()
