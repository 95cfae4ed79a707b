"""Depth from apparent size and contact (operators/depth.py) on the shared REAL clips, per clip and hand.

    python benchmarks/hand_depth.py [--videos ../shared/data/videos] [--model-dir DIR] [--cache DIR] [--json]
                                    [--set depth.size_std=0 ...] [--synthetic]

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
`--synthetic`: instead, the fit on synthetic ground truth (the body model's hand with random MANO articulation at
known camera-frame positions, focal 1000 px, Gaussian landmark noise; start rotation 20 degrees off): per depth
bin and noise level the hand's size, the median ray std, the coverage of |error along the ray| < 1.96 std, and
the change of the hand / face depth ratio when solved with focal 800 or 1250 px.
Nothing here is tuned: every constant of [depth] is its default (operators/depth.py says which data chose it).
`--cache DIR` keeps the image tables as parquet, so a second run skips MediaPipe. `ms_per_frame`: align's and
depth's time over all the clips' frames (one thread, the operators set up before the first clip, as a worker does),
with the 1-minute load average (the figures rise when other work shares the cores).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.realvideo import DEFAULT_VIDEOS, clip_paths, embedded_worker, parse_sets  # noqa: E402

#: Frames labelled by looking at them: clip -> side -> (first, last) frame of a hand on the face.
LABELLED = {"asl_wrong_what": {"right": (38, 71)}}
SIDES = ("left", "right")


def cached_tables(folder: Path | None) -> dict[str, Any] | None:
    """The tables cached in `folder` by `image_tables`, or None where there are none or they were written at another
    schema version than this code's (a stale cache is annotated again, not read)."""
    import pyarrow.parquet as pq

    from tamaththul3d import schemas

    if folder is None or not folder.is_dir():
        return None
    cached = {p.stem: pq.read_table(p) for p in folder.glob("*.parquet")}
    versions = {(t.schema.metadata or {}).get(schemas.VERSION_KEY, b"").decode() for t in cached.values()}
    if versions == {schemas.SCHEMA_VERSION}:
        return cached
    print(f"{folder}: cached at schema {', '.join(sorted(versions)) or 'none'}, this code writes "
          f"{schemas.SCHEMA_VERSION}: annotating the clip again", file=sys.stderr)
    return None


def image_tables(worker: Any, path: Path, cache: Path | None, read_cache: bool = True) -> dict[str, Any]:
    """The clip's image tables (`worker.annotate_video`), kept under cache / the clip's name when a cache is given
    and read from there while they are current (`cached_tables`; not with read_cache False: the caller found the
    cache stale)."""
    import pyarrow.parquet as pq

    folder = None if cache is None else cache / path.stem
    cached = cached_tables(folder) if read_cache else None
    if cached is not None:
        return cached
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


def synthetic_figures(body_model: Any, frames: int = 300) -> dict[str, Any]:
    """Coverage and focal invariance of the fit on synthetic ground truth (module docstring)."""
    import torch
    from scipy.spatial.transform import Rotation

    from tamaththul3d.kinematics.face_fit import face_landmarks_local, face_model_from_body_model
    from tamaththul3d.operators.backends.hand_ik import hand_keypoints_fk, hand_skeleton
    from tamaththul3d.operators.hand_depth import hand_depth, object_depth

    rng = np.random.default_rng(0)
    f64 = torch.float64
    mean = np.asarray(body_model.hands_mean_right, np.float64).reshape(15, 3)
    hand = hand_keypoints_fk(torch.zeros(frames, 3, dtype=f64),
                             torch.from_numpy(mean + rng.normal(0, 0.15, (frames, 15, 3))),
                             hand_skeleton(body_model, "right"))
    rot = torch.from_numpy(Rotation.random(frames, random_state=0).as_matrix())
    start = torch.from_numpy(Rotation.from_rotvec(np.deg2rad(20.0) * Rotation.random(frames, random_state=1).apply(
        [1.0, 0, 0])).as_matrix()) @ rot
    principal = torch.tensor([640.0, 360.0], dtype=f64).expand(frames, 2)

    def pixels(points, r, t, focal=1000.0):
        cam = points @ r.transpose(-1, -2) + t[:, None]
        return focal * cam[..., :2] / cam[..., 2:] + principal[:, None]

    bins = {}
    for lo, hi in ((0.3, 0.4), (0.5, 0.7), (0.9, 1.2), (1.8, 2.2)):
        for noise in (1.0, 3.0):
            z = rng.uniform(lo, hi, frames)
            t = torch.from_numpy(np.stack([rng.uniform(-0.15, 0.15, frames) * z, rng.uniform(-0.1, 0.1, frames) * z,
                                           z], -1))
            px = pixels(hand, rot, t) + torch.from_numpy(rng.normal(0, noise, (frames, 21, 2)))
            est = hand_depth(hand, start, px, torch.ones(frames, 21, dtype=torch.bool),
                             torch.full((frames, 2), 1000.0, dtype=f64), principal)
            along = ((est.position_m - t) * t / t.norm(dim=-1, keepdim=True)).sum(-1)
            ratio = (along / est.ray_std_m).numpy()
            bins[f"z {lo}-{hi} m, noise {noise} px"] = {
                "hand_size_px": round(float(est.size_px.median()), 1),
                "ray_std_mm": round(float(est.ray_std_m.median()) * 1000, 2),
                "abs_error_along_ray_mm_median": round(float(along.abs().median()) * 1000, 2),
                "coverage_1.96_std": round(float(np.mean(np.abs(ratio) < 1.96)), 3)}
    fm = face_model_from_body_model(body_model)
    face = face_landmarks_local(fm, torch.zeros(frames, 10, dtype=f64), torch.zeros(frames, 10, dtype=f64),
                                torch.eye(3, dtype=f64).expand(frames, 3, 3))
    face_rot = torch.from_numpy(Rotation.from_rotvec(rng.normal(0, 0.2, (frames, 3))).as_matrix()
                                @ np.diag([1.0, -1.0, -1.0]))
    fz = rng.uniform(0.5, 0.9, frames)
    face_t = torch.from_numpy(np.stack([np.zeros(frames), -0.1 * fz, fz], -1))
    hz = rng.uniform(0.4, 0.8, frames)
    hand_t = torch.from_numpy(np.stack([rng.uniform(-0.15, 0.15, frames) * hz, rng.uniform(-0.1, 0.1, frames) * hz,
                                        hz], -1))
    w = torch.ones(frames, 68, dtype=f64)
    w[:, :17] = 0
    ratios = {}
    for focal in (800.0, 1000.0, 1250.0):
        cam = torch.full((frames, 2), focal, dtype=f64)
        h = object_depth(hand, pixels(hand, rot, hand_t), torch.ones(frames, 21, dtype=f64), cam, principal, rot,
                         torch.ones(frames))
        head = object_depth(face, pixels(face, face_rot, face_t), w, cam, principal, face_rot, torch.ones(frames))
        ratios[focal] = (h.centroid_depth_m / head.centroid_depth_m).numpy()
    change = {f"focal {f:.0f} vs 1000 px": {
        "ratio_change_median": round(float(np.median(np.abs(ratios[f] / ratios[1000.0] - 1))), 4),
        "ratio_change_p95": round(float(np.percentile(np.abs(ratios[f] / ratios[1000.0] - 1), 95)), 4),
        "depth_change": f / 1000.0 - 1} for f in (800.0, 1250.0)}
    return {"coverage": bins, "focal_invariance": change}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--videos", type=Path, default=DEFAULT_VIDEOS, help="folder of .mp4 files")
    ap.add_argument("--model-dir", type=Path, default=None,
                    help="folder with smplx/SMPLX_NEUTRAL.npz (default: a fresh stand-in in a temp folder)")
    ap.add_argument("--cache", type=Path, default=None, help="folder to keep (and reuse) the image tables in")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="config override (repeatable), e.g. depth.size_std=0")
    ap.add_argument("--synthetic", action="store_true", help="the fit on synthetic ground truth instead")
    ap.add_argument("--json", action="store_true", help="print the JSON object only, on one line")
    args = ap.parse_args(argv)

    from tamaththul3d.kinematics.body_model import load_body_model
    from tamaththul3d.operators import pipeline

    worker, config, model_dir = embedded_worker(args.model_dir, parse_sets(args.set))
    body_model = load_body_model(model_dir)
    if args.synthetic:
        out = {"benchmark": "depth from apparent size on synthetic ground truth", "body_model": str(body_model.identity),
               **synthetic_figures(body_model)}
        print(json.dumps(out, indent=None if args.json else 1))
        return out
    graph = pipeline()
    for name in ("align", "depth"):
        worker.operators[name].ensure_setup()   # loaded once per worker in a run: not charged to the clips
    per_clip, seconds, op_seconds, frames = {}, {}, {"align": 0.0, "depth": 0.0}, 0
    for path in clip_paths(args.videos):
        tables = image_tables(worker, path, args.cache)
        t0 = time.perf_counter()
        for name in ("align", "depth"):
            op = graph.operators[graph.names.index(name)]
            t_op = time.perf_counter()
            tables[op.output] = worker.operators[name]({t: tables[t] for t in graph.inputs_of(op)})
            op_seconds[name] += time.perf_counter() - t_op
        seconds[path.stem] = round(time.perf_counter() - t0, 2)
        frames += tables["aligned"].num_rows
        per_clip[path.stem] = clip_figures(path.stem, tables, body_model)
    out = {"benchmark": "depth from apparent size and contact on the shared real clips (embedded default)",
           "body_model": str(body_model.identity), "depth_config": config.to_dict()["depth"],
           "align_and_depth_seconds": seconds,
           "ms_per_frame": {k: round(v / max(frames, 1) * 1000, 2) for k, v in op_seconds.items()},
           "load_average_1min": round(os.getloadavg()[0], 2), "per_clip": per_clip}
    print(json.dumps(out, indent=None if args.json else 1))
    return out


if __name__ == "__main__":
    main()
