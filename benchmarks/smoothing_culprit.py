"""Where and why the smoother moves one arm joint of one real clip away from its own detections, per frame.

    python benchmarks/smoothing_culprit.py --json [--clip selfie_signing] [--side right] [--joint elbow]
                                          [--videos ../shared/data/videos] [--cache DIR]

Runs the clip through the embedded default (the shard worker's own path, as benchmarks/realvideo.py), then the
smooth operator again on the same refined table with one of its terms switched off at a time (`ABLATIONS`, each a
change of the smoother's settings or inputs only; refine is not re-run):
- `default`: as configured;
- `no_body_noise_adaptive`: the body and translation weights as configured, not scaled by the measured noise;
- `no_pass_temporal`: the arm image pass without its temporal terms (smooth.image_pass_temporal_scale = 0);
- `no_pass_hand_rows`: the arm image pass without the hand landmarks' rows (its weight_hand_2d = 0);
- `no_pass_depth_rows`: the arm image pass without the depth operator's rows (no hand_depth input);
- `no_image_pass`: the Whittaker smoother's output alone.
Prints, per frame where the joint is scored (pose keypoint confidence >= 0.5, inside the frame): the refined and
each ablation's smoothed image error (px), the keypoint's speed (px per frame, from the previous frame) and
confidence; and per ablation the mean over those frames beside the smoothing bound
(`image_agreement.smoothing_bound`). A term whose removal brings the mean under the bound is the culprit; the
frames where the error grows most say when (fast motion, a segment's first frames, low confidence).
`--cache DIR` keeps the image tables as parquet, so a second run skips MediaPipe (benchmarks/hand_depth.py).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hand_depth import image_tables  # noqa: E402
from realvideo import DEFAULT_VIDEOS, embedded_worker  # noqa: E402

JOINTS = ("shoulder", "elbow", "wrist")
#: name -> (changes to the smoother's settings, whether the depth operator's table is given).
ABLATIONS: dict[str, tuple[dict[str, Any], bool]] = {
    "default": ({}, True),
    "no_body_noise_adaptive": ({"body_noise_adaptive": False}, True),
    "no_pass_temporal": ({"image_pass_temporal_scale": 0.0}, True),
    "no_pass_hand_rows": ({"weight_hand_2d": 0.0}, True),
    "no_pass_depth_rows": ({}, False),
    "no_image_pass": ({"image_pass_iterations": 0}, True),
}


def smoothed_under(worker: Any, tables: dict[str, Any], changes: dict[str, Any], with_depth: bool) -> Any:
    """The smooth operator's table for the clip's refined table with its settings changed by `changes`."""
    op = worker.operators["smooth"]
    configured = op.settings
    inputs = {name: tables[name] for name in ("refined", "detections", "keypoints", "hands")}
    if with_depth and "hand_depth" in tables:
        inputs["hand_depth"] = tables["hand_depth"]
    op.settings = dataclasses.replace(configured, **changes)
    try:
        return op(inputs)
    finally:
        op.settings = configured


def culprit(clip: str, side: str, joint: str, videos: Path, cache: Path | None) -> dict[str, Any]:
    """The per-frame table and the per-ablation means (module docstring)."""
    from tamaththul3d import schemas
    from tamaththul3d.kinematics.body_model import load_body_model
    from tamaththul3d.operators import image_agreement as ia

    worker, config, model_dir = embedded_worker()
    body_model = load_body_model(model_dir)
    path = videos / f"{clip}.mp4"
    if not path.is_file():
        raise SystemExit(f"{path} not found (the shared clips live in ../shared/data/videos); pass --videos/--clip")
    tables = image_tables(worker, path, cache)
    tables = {**tables, **worker.run_geometry(tables)}
    keypoints, hands, detections = ia.stage_inputs(tables)
    k, j = ia.SIDES.index(side), JOINTS.index(joint)
    landmark = ia.ARM_LANDMARKS[side][j]

    def error(table: Any) -> np.ndarray:
        agreement = ia.image_agreement(table, keypoints, hands, detections, body_model, camera=config.body.camera)
        return agreement.arm_pose_px[:, k, j] if joint != "wrist" else agreement.arm_px[:, k, j]

    refined = error(tables["refined"])
    smoothed = {name: error(smoothed_under(worker, tables, changes, depth))
                for name, (changes, depth) in ABLATIONS.items()}
    kp = schemas.column_to_numpy(keypoints, "keypoints_2d", np.float64)[:, landmark]
    conf = schemas.column_to_numpy(keypoints, "keypoints_conf", np.float64)[:, landmark]
    speed = np.r_[np.nan, np.linalg.norm(np.diff(kp, axis=0), axis=-1)]
    scored = np.isfinite(refined)
    noise = ia.detection_noise_px(keypoints, hands)[side][joint]
    refine_mean = float(refined[scored].mean()) if scored.any() else None
    bound = ia.smoothing_bound(refine_mean, noise)
    frames = [{"frame": int(t), "refine_px": round(float(refined[t]), 2),
               "keypoint_speed_px_per_frame": None if not np.isfinite(speed[t]) else round(float(speed[t]), 2),
               "confidence": round(float(conf[t]), 3),
               **{f"{name}_px": round(float(e[t]), 2) for name, e in smoothed.items()}}
              for t in np.flatnonzero(scored)]
    means = {name: round(float(np.nanmean(e[scored])), 4) if scored.any() else None for name, e in smoothed.items()}
    return {"benchmark": "per-frame culprit of the smoothing bound", "clip": clip, "side": side, "joint": joint,
            "refine_px": None if refine_mean is None else round(refine_mean, 4), "sigma_px": noise,
            "bound_px": None if bound is None else round(bound, 4), "smooth_px": means,
            "within": {name: None if bound is None or v is None else v <= bound for name, v in means.items()},
            "frames": frames}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clip", default="selfie_signing")
    ap.add_argument("--side", choices=("left", "right"), default="right")
    ap.add_argument("--joint", choices=JOINTS, default="elbow")
    ap.add_argument("--videos", type=Path, default=DEFAULT_VIDEOS, help="folder of .mp4 files")
    ap.add_argument("--cache", type=Path, default=None, help="folder to keep (and reuse) the image tables in")
    ap.add_argument("--json", action="store_true", help="print the JSON object only, on one line")
    args = ap.parse_args(argv)
    out = culprit(args.clip, args.side, args.joint, args.videos, args.cache)
    print(json.dumps(out, indent=None if args.json else 1))
    return out


if __name__ == "__main__":
    main()
