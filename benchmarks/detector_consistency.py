"""How repeatable the embedded detectors are: each shared clip against its own mirror image (issue 9's floors).

    python benchmarks/detector_consistency.py --json [--videos ../shared/data/videos]

The image-agreement floors (benchmarks/realvideo.py) judge the avatar against MediaPipe's own detections. How far
those detections are from the signer is not measurable without ground truth, but a lower bound on their error is:
the same frames mirrored left to right show the same signer, so an exact detector would give the mirrored
landmarks. For each clip this runs the embedded default's per-frame operators (`ShardWorker.annotate_video`: pose,
hands) on the video and on a mirrored copy (cv2.flip, same frame rate), maps the mirrored detections back
(u -> W - u in continuous pixel coordinates, the subject's left and right swapped) and prints, over frames where
both runs see the landmark:
- pose: MediaPipe Pose's shoulders, elbows and wrists (confidence >= 0.5 in both), mean distance in px and in %
  of the signer box height (the original run's `person_box`), per joint (both sides pooled), and `arm_worst`;
- hands: the hand estimator's 21 landmarks of each side against the mirrored run's other side, mean px and hand
  sizes (the original's wrist -> middle-knuckle length), frames where both found that hand; and how many frames
  only one run found it (`frames_one_run_only`).
The disagreement of the two runs is half detector noise, half (what is not flip-equivariant in the model)
systematic; either way an avatar cannot be expected to agree with one run much better than the runs agree with
each other, so these figures say how much of the floors' margin the detectors themselves use.

`held_out`: the avatar of the original run (its refine and smooth tables) scored against BOTH runs' detections
with benchmarks/realvideo.py's image-agreement figures (in-frame keypoints; hands on the frames whose hand came
from the hand estimator and that the other run found too). Against its own run's detections a stage that follows
their noise scores better; the mirrored run's noise is one the avatar was never fitted to, so there a stage scores
better only by being nearer to what both runs saw: a held-out check of whether smoothing moves the avatar towards
the signer or away from it (issue 10's "smoothing must not undo the image fit" judges against the own run).
The arm figures score the wrist against the hand estimator's wrist landmark where that run found the hand
(`arm`), and every joint against the pose keypoints (`arm_pose`); `smoothing_bound`: per side and joint group,
smooth <= max(refine + 1.25 sigma, 1.1 refine + 1 px) against each run's detections, sigma that run's own
white-noise estimate (`image_agreement.smoothing_within_bound`, `detection_noise_px`).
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
sys.path.insert(0, str(Path(__file__).resolve().parent))         # realvideo's clip list and embedded worker

DEFAULT_VIDEOS = Path(__file__).resolve().parents[1] / "../shared/data/videos"
#: MediaPipe Pose arm landmarks (subject's left, right) per joint.
ARM_PAIRS = {"shoulder": (11, 12), "elbow": (13, 14), "wrist": (15, 16)}
MIN_CONF = 0.5


def mirror_video(src: Path, dst: Path) -> None:
    """Write src mirrored left to right (every frame, same frame rate) to dst (mp4v)."""
    import cv2

    cap = cv2.VideoCapture(str(src))
    fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
    out = None
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            if out is None:
                out = cv2.VideoWriter(str(dst), cv2.VideoWriter_fourcc(*"mp4v"), fps,
                                      (frame.shape[1], frame.shape[0]))
            out.write(cv2.flip(frame, 1))
    finally:
        cap.release()
        if out is not None:
            out.release()
    if out is None:
        raise SystemExit(f"{src}: no frame could be decoded; is it a video?")


def unmirror_points(points: np.ndarray, width: np.ndarray) -> np.ndarray:
    """(N, P, 2) px detected on mirrored frames -> the original frames' coordinates: u -> W - u (continuous pixel
    coordinates, as MediaPipe's normalised x times the width), v unchanged. width: (N,) px."""
    out = np.array(points, np.float64, copy=True)
    out[..., 0] = width[:, None] - out[..., 0]
    return out


def consistency(original: dict[str, Any], mirrored: dict[str, Any]) -> dict[str, Any]:
    """The figures of one clip (module docstring) from the per-frame tables of the two runs (same frames)."""
    from tamaththul3d import schemas

    kp_a, kp_b = original["keypoints"], mirrored["keypoints"]
    if kp_a.num_rows != kp_b.num_rows:
        raise ValueError(f"the mirrored run has {kp_b.num_rows} frames, the original {kp_a.num_rows}")
    width = kp_a.column("image_width").to_numpy().astype(np.float64)
    box = schemas.column_to_numpy(original["detections"], "person_box", np.float64)
    box_h = box[:, 3] - box[:, 1]
    uv_a = schemas.column_to_numpy(kp_a, "keypoints_2d", np.float64)
    uv_b = unmirror_points(schemas.column_to_numpy(kp_b, "keypoints_2d", np.float64), width)
    conf_a = schemas.column_to_numpy(kp_a, "keypoints_conf", np.float64)
    conf_b = schemas.column_to_numpy(kp_b, "keypoints_conf", np.float64)
    pose: dict[str, Any] = {}
    for joint, (left, right) in ARM_PAIRS.items():
        # The subject's left in the original is the mirrored run's right.
        d_px, d_box = [], []
        for a, b in ((left, right), (right, left)):
            ok = (conf_a[:, a] >= MIN_CONF) & (conf_b[:, b] >= MIN_CONF) & np.isfinite(box_h) & (box_h > 0)
            dist = np.linalg.norm(uv_a[ok, a] - uv_b[ok, b], axis=-1)
            d_px.append(dist)
            d_box.append(100.0 * dist / box_h[ok])
        px, share = np.concatenate(d_px), np.concatenate(d_box)
        pose[joint] = {"frames": int(px.size), "px": _r(px.mean()) if px.size else None,
                       "box_percent": _r(share.mean()) if share.size else None}
    worst = [v["box_percent"] for v in pose.values() if v["box_percent"] is not None]
    hands: dict[str, Any] = {}
    ha, hb = original["hands"], mirrored["hands"]
    for side, other in (("left", "right"), ("right", "left")):
        lm_a = schemas.column_to_numpy(ha, f"{side}_keypoints_2d", np.float64)
        lm_b = unmirror_points(schemas.column_to_numpy(hb, f"{other}_keypoints_2d", np.float64), width)
        found_a, found_b = np.isfinite(lm_a).all((-1, -2)), np.isfinite(lm_b).all((-1, -2))
        both = found_a & found_b
        size = np.linalg.norm(lm_a[:, 9] - lm_a[:, 0], axis=-1)
        dist = np.linalg.norm(lm_a[both] - lm_b[both], axis=-1).mean(-1) if both.any() else np.zeros(0)
        hands[side] = {"frames_both": int(both.sum()), "frames_one_run_only": int((found_a ^ found_b).sum()),
                       "px": _r(dist.mean()) if dist.size else None,
                       "hand_sizes": _r((dist / size[both]).mean()) if dist.size else None}
    return {"frames": int(kp_a.num_rows), "pose": pose, "arm_worst_box_percent": max(worst) if worst else None,
            "hands": hands}


def _replaced(table: Any, columns: dict[str, np.ndarray]) -> Any:
    """`table` with the fixed-size-list float columns `columns` ({name: (N, ...) array}) replaced."""
    from tamaththul3d import schemas

    for name, values in columns.items():
        i = table.schema.get_field_index(name)
        field = table.schema.field(i)
        table = table.set_column(i, field, schemas.numpy_to_column(
            np.asarray(values).reshape(table.num_rows, -1).astype(np.float32), field))
    return table


def mirrored_evidence(original: dict[str, Any], mirrored: dict[str, Any]) -> tuple[Any, Any]:
    """(keypoints, hands) tables in the original run's layout whose arm landmarks (11..16) and hand landmarks are
    the mirrored run's, mapped back (`unmirror_points`) and with the subject's sides swapped; every other column is
    the original's (the image-agreement metric reads only these)."""
    from tamaththul3d import schemas

    kp_a, kp_b = original["keypoints"], mirrored["keypoints"]
    width = kp_a.column("image_width").to_numpy().astype(np.float64)
    uv = schemas.column_to_numpy(kp_a, "keypoints_2d", np.float64).copy()
    conf = schemas.column_to_numpy(kp_a, "keypoints_conf", np.float64).copy()
    uv_b = unmirror_points(schemas.column_to_numpy(kp_b, "keypoints_2d", np.float64), width)
    conf_b = schemas.column_to_numpy(kp_b, "keypoints_conf", np.float64)
    for left, right in ARM_PAIRS.values():
        uv[:, [left, right]] = uv_b[:, [right, left]]
        conf[:, [left, right]] = conf_b[:, [right, left]]
    keypoints = _replaced(kp_a, {"keypoints_2d": uv, "keypoints_conf": conf})
    hands = _replaced(original["hands"], {
        f"{side}_keypoints_2d": unmirror_points(schemas.column_to_numpy(mirrored["hands"], f"{other}_keypoints_2d",
                                                                        np.float64), width)
        for side, other in (("left", "right"), ("right", "left"))})
    return keypoints, hands


def held_out(tables: dict[str, Any], mirrored: dict[str, Any], body_model: Any, camera: str,
             stages: tuple[str, ...] = ("refine", "smooth")) -> dict[str, Any]:
    """Per stage and side: the original run's avatar against its own run's detections (`own`) and against the
    mirrored run's (`mirrored`), each {arm_worst_box_percent, arm: {joint: box_percent}, hand_px, hand_sizes,
    hand_frames}; the hand figures of both over the frames both runs found the hand (module docstring)."""
    from realvideo import TABLE_OF

    from tamaththul3d import schemas
    from tamaththul3d.operators import image_agreement as ia

    kp_m, hands_m = mirrored_evidence(tables, mirrored)
    kp_o, hands_o, detections = ia.stage_inputs(tables)
    # The hand frames both runs found: the own run's landmarks masked where the mirrored run has none.
    masked = {}
    for side in ia.SIDES:
        name = f"{side}_keypoints_2d"
        found = np.isfinite(schemas.column_to_numpy(hands_m, name, np.float64)).all((-1, -2))
        masked[name] = np.where(found[:, None, None], schemas.column_to_numpy(hands_o, name, np.float64), np.nan)
    hands_both = _replaced(hands_o, masked)
    evidence = {"own": (kp_o, hands_both), "mirrored": (kp_m, hands_m)}
    out: dict[str, Any] = {}
    summaries: dict[str, dict[str, Any]] = {}
    for stage in stages:
        table = tables[TABLE_OF[stage]]
        joints = ia.table_joints(table, body_model)
        out[stage] = {}
        for name, (kp, hands) in evidence.items():
            summary = ia.summarise(ia.image_agreement(table, kp, hands, detections, body_model, joints=joints,
                                                      camera=camera))
            summaries[f"{stage}.{name}"] = summary
            out[stage][name] = {side: {"arm_worst_box_percent": summary[side]["arm_worst_box_percent"],
                                       "arm": {j: v["box_percent"] for j, v in summary[side]["arm"].items()},
                                       "arm_pose_worst_box_percent": summary[side]["arm_pose_worst_box_percent"],
                                       "arm_pose": {j: v["box_percent"] for j, v in summary[side]["arm_pose"].items()},
                                       "hand_px": summary[side]["hand_px"], "hand_sizes": summary[side]["hand_sizes"],
                                       "hand_frames": summary[side]["hand_frames"]} for side in ia.SIDES}
    if "refine" in stages and "smooth" in stages:
        # The smoothing bound against each run's detections, with that run's own noise estimate.
        out["smoothing_bound"] = {
            name: ia.smoothing_within_bound(summaries[f"refine.{name}"], summaries[f"smooth.{name}"],
                                            ia.detection_noise_px(kp, hands))
            for name, (kp, hands) in evidence.items()}
    return out


def _r(v: float, digits: int = 4) -> float | None:
    return None if not np.isfinite(v) else round(float(v), digits)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--videos", type=Path, default=DEFAULT_VIDEOS, help="folder of .mp4 files")
    ap.add_argument("--json", action="store_true", help="print the JSON object only, on one line")
    args = ap.parse_args(argv)
    from realvideo import clip_paths, embedded_worker

    videos = clip_paths(args.videos)
    from tamaththul3d.kinematics.body_model import load_body_model

    worker, config, model_dir = embedded_worker()
    body_model = load_body_model(model_dir)
    per_clip = {}
    with tempfile.TemporaryDirectory(prefix="mirrored_") as tmp:
        for path in videos:
            flipped = Path(tmp) / path.name
            mirror_video(path, flipped)
            original = worker.annotate_video(path.stem, str(path)).tables
            mirrored = worker.annotate_video(path.stem, str(flipped)).tables
            per_clip[path.stem] = consistency(original, mirrored)
            tables = {**original, **worker.run_geometry(original)}
            per_clip[path.stem]["held_out"] = held_out(tables, mirrored, body_model, config.body.camera)
    out = {"benchmark": "embedded detectors against their own mirror image (lower bound on their error)",
           "per_clip": per_clip}
    print(json.dumps(out, indent=None if args.json else 1))
    return out


if __name__ == "__main__":
    main()
