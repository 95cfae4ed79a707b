"""Depth from apparent size and contact (operators/depth.py) on the shared REAL clips, per clip and hand.

    python benchmarks/hand_depth.py [--videos ../shared/data/videos] [--model-dir DIR] [--cache DIR] [--json]

Runs the embedded default's image operators (`ShardWorker.annotate_video`), then align and depth, and prints per
clip and side (frames where the hand was fitted):
- `hand_minus_head_mm`: median over frames of the hand's landmark depth minus the face's (hand_depth_m -
  face_depth_m), and `wrist_minus_head_joint_mm` (position z's: wrist joint minus head joint; the head joint sits
  inside the head, ~0.1 m behind the face);
- `avatar_wrist_minus_head_joint_mm`: the same for the aligned avatar (what the arm chain puts there today);
- `ray_std_mm` (median), `hand_size_px` (median), `reprojection_px` (median);
- `contact_frames`: the frame ranges of each contact class but none; `gap_mm` median of the deciding gap there;
- on the frames a person labelled (`LABELLED`: asl_wrong_what's right hand at the chin, frames 38-71, checked by
  looking at the frames), the same figures and the contact share there.
Nothing here is tuned: every constant of [depth] is its default (operators/depth.py says which data chose it).
`--cache DIR` keeps the image tables as parquet, so a second run skips MediaPipe.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.realvideo import DEFAULT_VIDEOS, clip_paths, embedded_worker  # noqa: E402

#: Frames labelled by looking at them: clip -> side -> (first, last) frame of a hand on the face.
LABELLED = {"asl_wrong_what": {"right": (38, 71)}}
SIDES = ("left", "right")


def image_tables(worker: Any, path: Path, cache: Path | None) -> dict[str, Any]:
    import pyarrow.parquet as pq

    folder = None if cache is None else cache / path.stem
    if folder is not None and folder.is_dir():
        return {p.stem: pq.read_table(p) for p in folder.glob("*.parquet")}
    tables = dict(worker.annotate_video(path.stem, str(path)).tables)
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
        for name, table in tables.items():
            pq.write_table(table, folder / f"{name}.parquet")
    return tables


def _ranges(frames: np.ndarray) -> list[list[int]]:
    """Consecutive runs of frame indices as [first, last] pairs."""
    if frames.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(frames) > 1)
    starts = np.r_[frames[0], frames[breaks + 1]]
    ends = np.r_[frames[breaks], frames[-1]]
    return [[int(a), int(b)] for a, b in zip(starts, ends)]


def _median_mm(values: np.ndarray) -> float | None:
    values = values[np.isfinite(values)]
    return round(float(np.median(values)) * 1000, 1) if values.size else None


def side_figures(depth: Any, avatar: np.ndarray, side: str, rows: np.ndarray) -> dict[str, Any]:
    from tamaththul3d import schemas

    col = lambda name: depth.column(name).to_numpy(zero_copy_only=False).astype(np.float64)  # noqa: E731
    hand = schemas.column_to_numpy(depth, f"{side}_hand_position_m", np.float64)[:, 2]
    head = schemas.column_to_numpy(depth, "head_position_m", np.float64)[:, 2]
    fitted = rows & np.isfinite(col(f"{side}_hand_depth_m"))
    both = fitted & np.isfinite(col("face_depth_m"))
    contact = np.asarray(depth.column(f"{side}_hand_contact").to_pylist())
    frames = depth.column("frame_index").to_numpy()
    gap = col(f"{side}_contact_gap_m")
    out = {
        "frames": int(rows.sum()), "fitted_frames": int(fitted.sum()), "with_face": int(both.sum()),
        "hand_minus_head_mm": _median_mm((col(f"{side}_hand_depth_m") - col("face_depth_m"))[both]),
        "wrist_minus_head_joint_mm": _median_mm((hand - head)[both]),
        "avatar_wrist_minus_head_joint_mm": _median_mm(avatar[both]),
        "ray_std_mm": _median_mm(col(f"{side}_hand_ray_std_m")[fitted]),
        "hand_size_px": round(float(np.nanmedian(col(f"{side}_hand_size_px")[fitted])), 1) if fitted.any() else None,
        "reprojection_px": round(float(np.nanmedian(col(f"{side}_hand_reprojection_px")[fitted])), 2)
        if fitted.any() else None,
        "contact_counts": {k: int(((contact == k) & rows).sum()) for k in ("none", "face", "hand", "body")},
        "contact_frames": {k: _ranges(frames[(contact == k) & rows]) for k in ("face", "hand", "body")},
        "gap_mm_on_contact": {k: _median_mm(gap[(contact == k) & rows]) for k in ("face", "hand", "body")},
        "gap_std_mm_on_contact": {k: _median_mm(col(f"{side}_contact_gap_std_m")[(contact == k) & rows])
                                  for k in ("face", "hand", "body")},
    }
    return out


def clip_figures(clip: str, tables: dict[str, Any], body_model: Any) -> dict[str, Any]:
    from tamaththul3d.workflow.release.export import forward_joints, smplx_parameters

    depth = tables["hand_depth"]
    joints, _ = forward_joints(body_model, smplx_parameters(tables["aligned"]))
    frames = depth.column("frame_index").to_numpy()
    out: dict[str, Any] = {"frames": int(len(frames)),
                           "head_ray_std_mm": _median_mm(depth.column("head_ray_std_m").to_numpy().astype(float)),
                           "face_size_px": round(float(np.nanmedian(depth.column("face_size_px").to_numpy())), 1)}
    for k, side in enumerate(SIDES):
        avatar = joints[:, 20 + k, 2].astype(np.float64) - joints[:, 15, 2]
        out[side] = side_figures(depth, avatar, side, np.ones(len(frames), bool))
        if side in LABELLED.get(clip, {}):
            first, last = LABELLED[clip][side]
            out[side]["labelled_on_face"] = {"frames": [first, last], **side_figures(
                depth, avatar, side, (frames >= first) & (frames <= last))}
            out[side]["not_labelled"] = side_figures(depth, avatar, side, (frames < first) | (frames > last))
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--videos", type=Path, default=DEFAULT_VIDEOS, help="folder of .mp4 files")
    ap.add_argument("--model-dir", type=Path, default=None,
                    help="folder with smplx/SMPLX_NEUTRAL.npz (default: a fresh stand-in in a temp folder)")
    ap.add_argument("--cache", type=Path, default=None, help="folder to keep (and reuse) the image tables in")
    ap.add_argument("--json", action="store_true", help="print the JSON object only, on one line")
    args = ap.parse_args(argv)

    from tamaththul3d.kinematics.body_model import load_body_model
    from tamaththul3d.operators import pipeline

    worker, config, model_dir = embedded_worker(args.model_dir)
    body_model = load_body_model(model_dir)
    graph = pipeline()
    per_clip, seconds = {}, {}
    for path in clip_paths(args.videos):
        tables = image_tables(worker, path, args.cache)
        t0 = time.perf_counter()
        for name in ("align", "depth"):
            op = graph.operators[graph.names.index(name)]
            tables[op.output] = worker.operators[name]({t: tables[t] for t in graph.inputs_of(op)})
        seconds[path.stem] = round(time.perf_counter() - t0, 2)
        per_clip[path.stem] = clip_figures(path.stem, tables, body_model)
    out = {"benchmark": "depth from apparent size and contact on the shared real clips (embedded default)",
           "body_model": str(body_model.identity), "depth_config": config.to_dict()["depth"],
           "align_and_depth_seconds": seconds, "per_clip": per_clip}
    print(json.dumps(out, indent=None if args.json else 1))
    return out


if __name__ == "__main__":
    main()
