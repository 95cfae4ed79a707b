"""The arms' shape prior (`[refine] weight_shape` x each body estimator's own `betas_std`) on synthetic ground truth
and on held-out detections.

    python benchmarks/shape_prior.py --json [--weights 0.4,1,2,4,8] [--videos 6 --frames 150 --seed 0
                                     --mesh-stride 4] [--clips ../shared/data/videos] [--cache DIR]
                                     [--no-synthetic] [--no-real]

The shape step's prior is w / betas_std^2 per beta (operators/fit/arm_fit.py): w = `refine.weight_shape`, betas_std
the body estimator's declared shape uncertainty (schemas/body.py). For each weight w, everything else the default:
- `synthetic`: benchmarks/integration.py's seeded corpus (`--videos` x `--frames`, the good synthetic body
  estimator, which declares the shape error it draws; the stand-in body model unless the official one is installed)
  through its chain (`run_chain`): body and per-hand PA-MPVPE of the final table (every `--mesh-stride`-th frame),
  MPJPE of the final table, and the arm-joint error (elbows and wrists, pelvis-relative) after refine and after
  smoothing, mm. Here w = 1 is the calibrated prior;
- `real`: each shared clip through the embedded default (its image tables once, `--cache` keeps them), its geometry
  with this weight, and the avatar scored (benchmarks/detector_consistency.py `held_out`) against the detections of
  the horizontally mirrored video (`held_out`: detections the avatar was not fitted to) and against its own run's
  (`own`), per stage (refine, smooth) and side: shoulder, elbow, wrist in % of the signer box, hand in hand sizes.
  Here w stands for the embedded backend's betas_std at EMBEDDED_BETAS_STD / sqrt(w).

What `choice` reports:
1. `synthetic_gate`: the weights whose final body PA-MPVPE is within 1 % of the sweep's lowest, and whose left and
   right hand PA-MPVPE are each within 1 % of theirs; `calibrated_weight_in_gate`: whether w = 1 (the synthetic
   estimator taken at its word) is among them;
2. the held-out elbow error per weight: the mean over the clips and sides of the final (smooth) table's elbow
   against the mirrored run's keypoints (% of the signer box), the weight with the lowest
   (`held_out_best_overall`) and the embedded backend's betas_std it stands for.
The embedded backend's betas_std is not re-chosen from (2) alone: over the sweep the held-out elbows fall steadily
as the prior weakens (docs/decisions.md), so the figure by itself runs to the end of any range.
The clips' own detections (`own`) are printed for comparison only: the avatar was fitted to them, so a weight that
follows their noise scores better there without being nearer the signer.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))         # the other benchmarks, imported by module name

DEFAULT_WEIGHTS = (0.4, 1.0, 2.0, 4.0, 8.0)
SIDES = ("left", "right")
#: The synthetic gate of the rule (module docstring): 1 % of the lowest PA-MPVPE.
GATE = 0.01


def synthetic_figures(weights: tuple[float, ...], videos: int, frames: int, seed: int, mesh_stride: int,
                      ) -> dict[str, Any]:
    """Per weight: the final table's PA-MPVPE (body, hands), MPJPE and the arm-joint errors (module docstring)."""
    import torch
    from integration import arm_error_mm, build_shard, make_operators, region_errors, run_chain

    from tamaththul3d.kinematics.body_model import load_body_model_or_standin
    from tamaththul3d.operators import metrics as m
    from tamaththul3d.workflow.config import Config

    torch.set_num_threads(1)
    body_model = load_body_model_or_standin()
    tables = build_shard(body_model, seed, videos, frames, "good")
    gt = tables["gt"]
    gt_joints = m.posed_joints(m.table_params(gt), body_model)
    rows = np.arange(0, gt.num_rows, mesh_stride)
    gt_vertices = m.posed_vertices(m.table_params(gt, rows), body_model)
    out: dict[str, Any] = {"videos": videos, "frames_per_video": frames, "seed": seed, "mesh_stride": mesh_stride,
                           "body_model": str(body_model.identity), "per_weight": {}}
    for w in weights:
        chain = run_chain(make_operators(Config().replace(refine={"weight_shape": w}), body_model), tables)
        regions = region_errors(chain["smoothed"], gt_vertices, body_model, rows, gt_joints[rows, 0])
        joints = m.posed_joints(m.table_params(chain["smoothed"]), body_model)
        out["per_weight"][_key(w)] = {
            "pa_mpvpe_body_mm": _r(regions["pa_mpvpe_body_mm"]), "pa_mpvpe_lhand_mm": _r(regions["pa_mpvpe_lhand_mm"]),
            "pa_mpvpe_rhand_mm": _r(regions["pa_mpvpe_rhand_mm"]),
            "mpjpe_mm": _r(float(m.mpjpe_mm(joints, gt_joints).mean())),
            "arm_joint_error_mm_refined": _r(arm_error_mm(chain["refined"], gt_joints, body_model)),
            "arm_joint_error_mm_smoothed": _r(arm_error_mm(chain["smoothed"], gt_joints, body_model))}
    return out


def clip_tables(worker: Any, path: Path, cache: Path | None, tmp: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """(the clip's image tables, its mirrored copy's), each annotated once (cached under `cache` when given)."""
    from detector_consistency import mirror_video
    from hand_depth import cached_tables, image_tables

    original = image_tables(worker, path, cache)
    mirrored_cache = None if cache is None else cache / "mirrored"
    mirrored = cached_tables(None if mirrored_cache is None else mirrored_cache / path.stem)
    if mirrored is None:
        flipped = tmp / path.name
        mirror_video(path, flipped)
        mirrored = image_tables(worker, flipped, mirrored_cache, read_cache=False)
    return original, mirrored


def real_figures(weights: tuple[float, ...], clips: Path, cache: Path | None) -> dict[str, Any]:
    """Per weight, clip, stage, evidence (own / held_out) and side: the arm joints' and the hand's image errors."""
    from detector_consistency import held_out
    from realvideo import clip_paths, embedded_worker

    from tamaththul3d.kinematics.body_model import load_body_model
    from tamaththul3d.workflow.run.runner import ShardWorker

    worker, config, model_dir = embedded_worker()
    body_model = load_body_model(model_dir)
    out: dict[str, Any] = {"clips": [], "per_weight": {_key(w): {} for w in weights}}
    with tempfile.TemporaryDirectory(prefix="mirrored_") as tmp:
        for path in clip_paths(clips):
            original, mirrored = clip_tables(worker, path, cache, Path(tmp))
            out["clips"].append(path.stem)
            for w in weights:
                geometry = ShardWorker(config.replace(refine={"weight_shape": w})).run_geometry(original)
                scored = held_out({**original, **geometry}, mirrored, body_model, config.body.camera)
                out["per_weight"][_key(w)][path.stem] = {
                    stage: {"held_out" if evidence == "mirrored" else evidence: _side_figures(scored[stage][evidence])
                            for evidence in ("own", "mirrored")} for stage in ("refine", "smooth")}
    return out


def _side_figures(per_side: dict[str, Any]) -> dict[str, Any]:
    return {side: {**per_side[side]["arm"], "hand_sizes": per_side[side]["hand_sizes"]}
            for side in SIDES}


def elbow_mean(per_clip: dict[str, Any], evidence: str, stage: str = "smooth") -> float | None:
    """Mean over clips and sides of the stage's elbow error (% of the signer box) against `evidence`."""
    values = [per_clip[c][stage][evidence][s]["elbow"] for c in per_clip for s in SIDES]
    values = [v for v in values if v is not None]
    return _r(float(np.mean(values))) if values else None


def choose(synthetic: dict[str, Any] | None, real: dict[str, Any] | None) -> dict[str, Any]:
    """What the module docstring's `choice` reports, from the figures it read."""
    from tamaththul3d.operators.body import EMBEDDED_BETAS_STD

    weights = list((synthetic or real)["per_weight"])
    out: dict[str, Any] = {}
    if synthetic is not None:
        figures = synthetic["per_weight"]
        keys = ("pa_mpvpe_body_mm", "pa_mpvpe_lhand_mm", "pa_mpvpe_rhand_mm")
        best = {k: min(figures[w][k] for w in weights) for k in keys}
        gate = [w for w in weights if all(figures[w][k] <= (1 + GATE) * best[k] for k in keys)]
        out.update(synthetic_gate=gate, calibrated_weight_in_gate=_key(1.0) in gate if _key(1.0) in weights else None)
    if real is not None:
        held = {w: elbow_mean(real["per_weight"][w], "held_out") for w in weights}
        own = {w: elbow_mean(real["per_weight"][w], "own") for w in weights}
        best_w = min(weights, key=lambda w: held[w])
        out.update(held_out_elbow_mean_box_percent=held, own_elbow_mean_box_percent=own,
                   held_out_best_overall=best_w,
                   embedded_betas_std_at_held_out_best=_r(EMBEDDED_BETAS_STD / float(best_w) ** 0.5))
    return out


def _key(w: float) -> str:
    return f"{w:g}"


def _r(v: float | None, digits: int = 3) -> float | None:
    return None if v is None or not np.isfinite(v) else round(float(v), digits)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", default=",".join(_key(w) for w in DEFAULT_WEIGHTS),
                    help="comma-separated refine.weight_shape values")
    ap.add_argument("--videos", type=int, default=6, help="synthetic videos")
    ap.add_argument("--frames", type=int, default=150, help="frames per synthetic video")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mesh-stride", type=int, default=4, help="PA-MPVPE on every N-th synthetic frame")
    ap.add_argument("--clips", type=Path, default=Path(__file__).resolve().parents[1] / "../shared/data/videos",
                    help="folder of the real .mp4 clips")
    ap.add_argument("--cache", type=Path, default=None, help="folder to keep (and reuse) the clips' image tables in")
    ap.add_argument("--no-synthetic", action="store_true")
    ap.add_argument("--no-real", action="store_true")
    ap.add_argument("--json", action="store_true", help="print the JSON object only, on one line")
    args = ap.parse_args(argv)
    try:
        weights = tuple(float(w) for w in args.weights.split(","))
    except ValueError:
        raise SystemExit(f"--weights {args.weights!r}: give comma-separated numbers, e.g. 0.1,0.5,1") from None
    if not weights or min(weights) < 0:
        raise SystemExit(f"--weights {args.weights!r}: give one or more weights >= 0")
    synthetic = None if args.no_synthetic else synthetic_figures(weights, args.videos, args.frames, args.seed,
                                                                 args.mesh_stride)
    real = None if args.no_real else real_figures(weights, args.clips, args.cache)
    if synthetic is None and real is None:
        raise SystemExit("nothing to measure: drop --no-synthetic or --no-real")
    out = {"benchmark": "refine.weight_shape x the body estimator's betas_std, on synthetic ground truth and against "
                        "held-out (mirrored-run) detections",
           "synthetic": synthetic, "real": real, "choice": choose(synthetic, real)}
    print(json.dumps(out, indent=None if args.json else 1))
    return out


if __name__ == "__main__":
    main()
