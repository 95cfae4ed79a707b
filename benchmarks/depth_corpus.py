"""The wrist depth figures of integration.py's depth corpus over several seeds and config variants.

    python benchmarks/depth_corpus.py [--seeds 1000,1001,1002,1003] [--videos 4] [--frames 150]
                                      [--variant depth.precision_passes=0 ...] [--json]

integration.py reports the wrist depth error on one corpus (seed 1000, 4 videos): a handful of per-video biases,
so a change of a few tenths of a millimetre there can be one video's. This runs the same corpus (synthetic body,
hand and face observations with faces, default keypoint noise; `generate_corpus`, `observe`, `run_chain`) for each
seed, with the defaults and with each `--variant` (comma-separated SECTION.KEY=VALUE overrides, read as `--set`),
and prints per seed and variant:
- `wrist_depth_error_mm`: per stage (refined, smoothed), relative to the pelvis and to the head joint
  (integration.py `wrist_depth_errors_mm`);
- `hand_depth_ratio_bias_percent`: the depth table's hand depth over its head depth against the truth's ratio,
  per video and side: mean, mean of the absolute values, mean per-frame std;
- `head_depth_bias_percent`: the table's head depth against the truth, per video (mean over frames);
- `refined_focal_error_percent`: refine's focal length against the truth, per video;
- `videos_with_cuts`: videos whose signer changes (one shape per signer segment: schemas/aligned.py
  signer_segment);
and the mean over seeds of each variant's smoothed errors. Stand-in body model unless an official one is found.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.integration import (  # noqa: E402
    depth_corpus_truth, load_body_model_or_standin, make_operators, observe, parse_sets, run_chain,
    wrist_depth_errors_mm,
)


def ratio_bias(hand_depth: Any, gt_joints: np.ndarray) -> dict[str, float]:
    """`hand_depth_ratio_bias_percent` (module docstring)."""
    from tamaththul3d import schemas
    from tamaththul3d.kinematics.skeleton import HEAD, L_WRIST, R_WRIST

    videos = np.asarray(hand_depth.column("video_id").to_pylist())
    head = schemas.column_to_numpy(hand_depth, "head_position_m", np.float64)[:, 2]
    means, stds = [], []
    for side, joint in (("left", L_WRIST), ("right", R_WRIST)):
        hand = schemas.column_to_numpy(hand_depth, f"{side}_hand_position_m", np.float64)[:, 2]
        rel = (hand / head) / (gt_joints[:, joint, 2] / gt_joints[:, HEAD, 2]) - 1.0
        for v in np.unique(videos):
            r = (videos == v) & np.isfinite(rel)
            if r.sum():
                means.append(rel[r].mean())
                stds.append(rel[r].std())
    return {"mean": float(np.mean(means) * 100), "mean_abs": float(np.mean(np.abs(means)) * 100),
            "per_frame_std": float(np.mean(stds) * 100)}


def seed_figures(body_model, seed: int, videos: int, frames: int, variants: dict[str, dict]) -> dict[str, Any]:
    import pyarrow as pa

    from tamaththul3d import schemas
    from tamaththul3d.kinematics.skeleton import HEAD
    from tamaththul3d.workflow.config import Config

    corpus, _, gt_joints, gt_head = depth_corpus_truth(body_model, seed, videos, frames)
    obs = [observe(seq, body_model, seed, faces=True) for _, seq in corpus]
    tables = {k: pa.concat_tables([o[k] for o in obs]) for k in obs[0]}
    true_focal = {name: float(np.mean(seq.camera_focal_px[:, 0])) for name, seq in corpus}
    out: dict[str, Any] = {"videos_with_cuts": int(sum(len(np.unique(seq.segment_ids)) > 1 for _, seq in corpus))}
    for label, sets in variants.items():
        config = Config().replace(**sets) if sets else Config()
        chain = run_chain(make_operators(config, body_model), tables)
        hand_depth = chain["hand_depth"]
        vids = np.asarray(hand_depth.column("video_id").to_pylist())
        head = schemas.column_to_numpy(hand_depth, "head_position_m", np.float64)[:, 2]
        focal = schemas.column_to_numpy(chain["refined"], "camera_focal_px", np.float64)[:, 0]
        out[label] = {
            "wrist_depth_error_mm": {stage: {k: round(v, 3) for k, v in wrist_depth_errors_mm(
                chain[stage], gt_joints, gt_head, body_model).items() if k in ("pelvis_relative", "head_relative")}
                for stage in ("refined", "smoothed")},
            "hand_depth_ratio_bias_percent": {k: round(v, 3) for k, v in ratio_bias(hand_depth, gt_joints).items()},
            "head_depth_bias_percent": [round(float(np.nanmean(head[vids == v] / gt_joints[vids == v, HEAD, 2] - 1)
                                                    * 100), 2) for v in np.unique(vids)],
            "refined_focal_error_percent": [round(float((focal[vids == v].mean() / true_focal[v] - 1) * 100), 2)
                                            for v in np.unique(vids)]}
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="1000,1001,1002,1003", help="comma-separated corpus seeds")
    ap.add_argument("--videos", type=int, default=4)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--variant", action="append", default=[], metavar="SECTION.KEY=VALUE[,...]",
                    help="a config variant beside the defaults (repeatable)")
    ap.add_argument("--json", action="store_true", help="print only the JSON object")
    args = ap.parse_args(argv)
    import torch
    torch.set_num_threads(1)
    variants = {"default": {}, **{v: parse_sets([s for s in v.split(",") if s]) for v in args.variant}}
    body_model = load_body_model_or_standin()
    seeds = [int(s) for s in args.seeds.split(",") if s]
    per_seed = {str(seed): seed_figures(body_model, seed, args.videos, args.frames, variants) for seed in seeds}
    summary = {label: {ref: round(float(np.mean([per_seed[str(s)][label]["wrist_depth_error_mm"]["smoothed"][ref]
                                                 for s in seeds])), 3) for ref in ("pelvis_relative", "head_relative")}
               for label in variants}
    out = {"benchmark": "wrist depth error of the depth corpus over seeds", "videos": args.videos,
           "frames_per_video": args.frames, "seeds": per_seed, "mean_over_seeds_smoothed_mm": summary}
    print(json.dumps(out) if args.json else json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
