"""Image agreement of the avatar on the shared REAL clips, per clip and per stage (issue 9).

    python benchmarks/realvideo.py --json [--videos ../shared/data/videos] [--model-dir DIR]
                                   [--set refine.joints=shoulders_elbows ...] [--hand-backends mediapipe,litert]
                                   [--keypoints-backends mediapipe,litert]

Runs the embedded default through the shard worker's own code path (`ShardWorker.annotate_video` then
`run_geometry`, one process, one thread), then for each clip and each stage table (body, align, refine, smooth)
prints (operators/image_agreement.py):
- arm: shoulder / elbow / wrist of each side against MediaPipe Pose keypoints (confidence >= 0.5) inside the
  frame, px and % of the signer box height; `arm_worst_box_percent` = the worst joint's mean;
  `arm_including_off_image` the same with the keypoints outside the frame scored too (the figure before they were
  left out; MediaPipe's guesses for joints the frame cuts off, operators/keypoints.py);
- hand: the 16 hand joints of each side against the hand estimator's own 2D landmarks, px and hand sizes (2D
  wrist -> middle-knuckle length), frames whose hand came from the hand estimator; `hand_procrustes_sizes` the
  same after a 2D similarity Procrustes (the articulation alone);
- hand_coverage: share of frames whose final hand came from the hand estimator, per side;
- jitter_mm_per_frame3: mean |third difference| of the body joints (0..21) and of the 30 finger joints, camera
  frame, windows inside one video (and, for the smoothed table, one smoothing segment).
- hand_estimator_self_agreement_hand_sizes: per clip, the hand table's own hand against its own 2D landmarks (best
  2D scale and offset): how consistent the hand estimator's rotation is with its image.
- pose_wrist_vs_hand_wrist_hand_sizes: per clip and side, MediaPipe Pose's wrist against the hand estimator's
  wrist landmark, in hand sizes (the two targets the avatar's wrist must meet);
  pose_wrist_offset_in_hand_frame_hand_sizes: the same offset split along the hand's 2D axis (wrist -> middle
  knuckle; + = towards the knuckles) and across it, mean and standard deviation over `frames`: a mean many
  standard errors (std / sqrt(frames)) from 0 is a difference in where the two detectors put "the wrist", which
  no fit removes (the avatar has one wrist), not noise.
- hand_landmark_noise_hand_sizes: per clip and side, the hand estimator's own frame-to-frame landmark noise (sigma
  per coordinate from the 2nd / 3rd / 4th differences: equal for white noise, falling for motion) and
  `noise_only_error`, the hand error a noise-free avatar would show against these landmarks (the floor under
  `hand_sizes`; `operators.image_agreement.landmark_noise`).
- arm (as above) scores the wrist against the hand estimator's wrist landmark where it found the hand
  (`wrist_on_hand_frames`), against the pose wrist only where not; `arm_pose` / `arm_pose_worst_box_percent` keep
  all three joints against the pose keypoints (the figures before that rule);
- contact (operators/contact_metrics.py), per side: frames whose fingertip landmarks lie in the face region
  (`face_contact_frames`) and the median hand-head mesh surface distance on them (`hand_head_distance_mm`), the
  same off the face (`hand_head_distance_off_face_mm`: a change that brings hands to the face must not move it),
  frames with fingertips on the other hand and the hand-hand distance on them, and the penetration depth of the
  hand into the head, torso or other hand (p95 and max over frames, mm), every frame's full mesh (stride 1);
  `contact_labelled`: the same over the frames `LABELLED_CONTACT` names (looked at: a hand on the face);
- elbow_reach, per stage and side (`image_agreement.elbow_reach_deficit_m`, `reach_summary`): the frames on which
  the avatar's upper arm, from its shoulder joint, cannot reach the viewing ray of MediaPipe's elbow at any
  rotation (`short_frames`), by how much, and the elbow's error (% of the box) on those frames and on the others:
  an elbow the arm's length or the shoulder's position keeps off its keypoint, told from one the fit left there;
  `circle_best_box_percent`: the least elbow error the avatar's two bone lengths allow with its shoulder and wrist
  where they are (`image_agreement.elbow_circle_best_px`): where it equals the elbow's own, the fit's elbow is the
  best those three allow;
- detection_noise_px: per clip, side and joint group the white-noise estimate of the detections, px per coordinate
  (`image_agreement.detection_noise_px`), which the smoothing bound below uses.
- export_shape_drift_mm: per clip, how far the animation exports (glTF, BVH, FBX, the npz's `betas` with its
  `poses`), which bake one shape per video, put the wrists and the head from the final table's own joints (90th
  percentile and max over frames, `workflow.release.rig.shape_drift_m`): 0 where the video has one shape.
`floors` checks issue 9's: hand <= 0.15 hand sizes on every clip and side, every arm joint <= 2.5 % of the box
(in-frame keypoints, and with the off-frame ones too), on the final (smooth) table; `smooth_vs_refine` (issue 10):
every arm joint's and each hand's error after smoothing within 10 % of its value after refinement, and the
articulation (Procrustes) error growing by at most 10 %; and, per joint group, the smoothing bound
(`image_agreement.smoothing_within_bound`: smooth <= max(refine + 1.25 sigma, 1.1 refine + 1 px)), hand-head
distance <= 30 mm on the labelled contact frames, hand-hand distance <= 15 mm on hand-contact frames and
penetration p95 <= 5 mm on every clip and side (final table), with the wrist on the hand landmark; the pose-wrist
arm floors are kept beside them (`*_pose_wrist`).
`--set section.key=value` (repeatable; value parsed as JSON, else a string) changes the run's config, to measure
options. `--hand-backends a,b` runs everything once per hand backend (`[hand] backend`) and prints each run under
`per_hand_backend`, with `hand_backend_comparison`: per clip and side, the frames whose pose wrist is in view
(inside the frame, visibility >= 0.5), how many of them have a hand from the hand estimator, the final hand and
arm figures and the final hand_coverage, side by side. `--keypoints-backends a,b` does the same per keypoints
backend (`[keypoints] backend`), under `per_keypoints_backend` and `keypoints_backend_comparison` (each run's arm
figures are scored against its own keypoints, the hand figures against its own hands). The stand-in body model
is used unless --model-dir names a folder with smplx/SMPLX_NEUTRAL.npz.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DEFAULT_VIDEOS = Path(__file__).resolve().parents[1] / "../shared/data/videos"
STAGES = ("body", "align", "refine", "smooth")
#: The table each reported stage writes (the runner returns tables by name).
TABLE_OF = {"body": "body", "align": "aligned", "refine": "refined", "smooth": "smoothed"}
FLOOR_HAND_SIZES = 0.15
FLOOR_ARM_BOX_PERCENT = 2.5
SMOOTH_TOLERANCE = 1.10
FLOOR_CONTACT_HEAD_MM = 30.0
FLOOR_CONTACT_HAND_MM = 15.0
FLOOR_PENETRATION_P95_MM = 5.0
#: Frames where a hand was seen touching the face, by looking at them: clip -> (side, first frame, last frame).
LABELLED_CONTACT = {"asl_wrong_what": ("right", 38, 71)}
BODY_JOINTS = list(range(22))


def parse_sets(items: list[str]) -> dict[str, dict[str, Any]]:
    """--set section.key=value, read as the CLI reads it (values as TOML, bare words as strings)."""
    from tamaththul3d.workflow.cli import parse_overrides
    return parse_overrides(items)


def clip_figures(tables: dict[str, Any], body_model: Any, camera: str = "weak_perspective",
                 labelled: tuple[str, int, int] | None = None) -> dict[str, Any]:
    """The figures of one clip (module docstring); labelled: (side, first, last frame) of a labelled contact."""
    from tamaththul3d.operators import contact_metrics as cm
    from tamaththul3d.operators import image_agreement as ia
    from tamaththul3d.kinematics.skeleton import HEAD, L_WRIST, R_WRIST
    from tamaththul3d.operators import metrics as m
    from tamaththul3d.workflow.release.export import smplx_parameters
    from tamaththul3d.workflow.release.rig import shape_drift_m

    keypoints, hands, detections = ia.stage_inputs(tables)
    vids = tables["body"].column("video_id").to_numpy(zero_copy_only=False)
    fps = m.fps_of(tables["body"])
    out: dict[str, Any] = {"frames": tables["body"].num_rows, "stages": {},
                           "hand_estimator_self_agreement_hand_sizes": hand_self_agreement(hands, body_model),
                           "pose_wrist_vs_hand_wrist_hand_sizes": detector_wrist_disagreement(keypoints, hands),
                           "pose_wrist_offset_in_hand_frame_hand_sizes": detector_wrist_offset(keypoints, hands),
                           "hand_landmark_noise_hand_sizes": hand_landmark_noise(hands),
                           "detection_noise_px": ia.detection_noise_px(keypoints, hands)}
    box_px = ia.signer_box_height_px(detections)
    for stage in STAGES:
        table = tables[TABLE_OF[stage]]
        joints = ia.table_joints(table, body_model)
        agreement = ia.image_agreement(table, keypoints, hands, detections, body_model, joints=joints,
                                       camera=camera)
        seg = table.column("segment_id").to_numpy() if "segment_id" in table.schema.names else None
        seq = m.sequence_ids(vids, seg, table.column("frame_index").to_numpy())
        figures = ia.summarise(agreement)
        # The old definition, off-frame keypoints scored too (MediaPipe's guesses for joints the frame cuts off).
        with_off_image = ia.summarise(ia.image_agreement(table, keypoints, hands, detections, body_model,
                                                         joints=joints, camera=camera, in_image_only=False))
        deficit, upper_arm = ia.elbow_reach_deficit_m(table, keypoints, joints, camera)
        circle_best = ia.elbow_circle_best_px(table, keypoints, joints, camera) / box_px[:, None]
        for k, side in enumerate(ia.SIDES):
            figures[side]["elbow_reach"] = ia.reach_summary(
                deficit[:, k], upper_arm[:, k], {"elbow_box_percent": agreement.arm_share[:, k, 1],
                                                 "circle_best_box_percent": circle_best[:, k]}, 100.0)
            figures[side]["arm_including_off_image"] = with_off_image[side]["arm_pose"]
            figures[side]["arm_worst_box_percent_including_off_image"] = \
                with_off_image[side]["arm_pose_worst_box_percent"]
        contact = cm.surface_contact(table, hands, keypoints, tables.get("faces"), body_model)
        figures["contact"] = cm.summarise_contact(contact)
        if labelled is not None:
            frames = table.column("frame_index").to_numpy()
            figures["contact_labelled"] = {
                "side": labelled[0], "frames": [labelled[1], labelled[2]],
                **cm.summarise_contact(contact, (frames >= labelled[1]) & (frames <= labelled[2]))[labelled[0]]}
        figures["jitter_mm_per_frame3"] = {
            "body": _r(m.jitter(joints[:, BODY_JOINTS], seq, fps)["mm_per_frame3"]),
            "hands": _r(m.jitter(joints[:, list(range(25, 55))], seq, fps)["mm_per_frame3"]),
        }
        if "left_hand_source" in table.schema.names:
            figures["hand_coverage"] = {
                s: _r(float(np.mean(np.asarray(table.column(f"{s}_hand_source").to_pylist()) == "hand_estimator")))
                for s in ia.SIDES}
        if "left_wrist_twist_rad" in table.schema.names:
            twist = np.abs(np.stack([table.column(f"{s}_wrist_twist_rad").to_numpy() for s in ia.SIDES], 1))
            figures["broken_wrist_frames"] = int((twist > np.deg2rad(45.0)).any(1).sum())
        out["stages"][stage] = figures
    # One video per clip: how far the animation exports' baked shape moves the wrists and the head from the
    # release's own joints (0 with one shape per signer segment and no cut).
    drift_mm = 1000.0 * shape_drift_m(body_model, smplx_parameters(tables[TABLE_OF[STAGES[-1]]], np.float64))
    out["export_shape_drift_mm"] = {
        name: [_r(float(np.percentile(drift_mm[:, joints_], 90))), _r(float(drift_mm[:, joints_].max()))]
        for name, joints_ in (("wrists_p90_max", [L_WRIST, R_WRIST]), ("head_p90_max", [HEAD]))}
    return out


def hand_self_agreement(hands: Any, body_model: Any) -> dict[str, float | None]:
    """Per side: the hand table's own hand (FK of its wrist rotation and finger pose on the body model's hand,
    MANO order + tips) against its own 2D landmarks after the best 2D scale and offset (no rotation), mean over the
    21 landmarks and frames, in hand sizes: how consistent the hand estimator's rotation is with its image."""
    import torch

    from tamaththul3d import schemas
    from tamaththul3d.kinematics.rotations import mirror_points
    from tamaththul3d.operators.backends.hand_ik import hand_keypoints_fk, hand_skeleton

    mirrored = (hands.schema.metadata or {}).get(b"left_hand_mirrored", b"false") == b"true"
    out: dict[str, float | None] = {}
    for side in ("left", "right"):
        present = hands.column(f"{side}_present").to_numpy(zero_copy_only=False).astype(bool)
        if not present.any():
            out[side] = None
            continue
        go = torch.from_numpy(schemas.column_to_numpy(hands, f"{side}_global_orient", np.float64)[present])
        hp = torch.from_numpy(schemas.column_to_numpy(hands, f"{side}_hand_pose", np.float64)[present])
        skel_side = "right" if (side == "left" and mirrored) else side
        pts = hand_keypoints_fk(go, hp, hand_skeleton(body_model, skel_side))
        if side == "left" and mirrored:
            pts = mirror_points(pts)
        xy = pts.numpy()[..., :2]
        uv = schemas.column_to_numpy(hands, f"{side}_keypoints_2d", np.float64)[present]
        size = np.linalg.norm(uv[:, 9] - uv[:, 0], axis=-1)
        a, b = xy - xy.mean(1, keepdims=True), uv - uv.mean(1, keepdims=True)
        scale = (a * b).sum((1, 2)) / np.maximum((a * a).sum((1, 2)), 1e-12)
        err = np.linalg.norm(scale[:, None, None] * a - b, axis=-1).mean(-1) / np.maximum(size, 1e-6)
        out[side] = _r(float(np.nanmean(err)))
    return out


def detector_wrist_disagreement(keypoints: Any, hands: Any) -> dict[str, float | None]:
    """Per side: the distance between MediaPipe Pose's wrist (confidence >= 0.5) and the hand estimator's wrist
    landmark, in hand sizes, mean over frames with both: how far apart the two detections the avatar's wrist is
    asked to meet are."""
    from tamaththul3d import schemas

    kp = schemas.column_to_numpy(keypoints, "keypoints_2d", np.float64)
    conf = schemas.column_to_numpy(keypoints, "keypoints_conf", np.float64)
    out: dict[str, float | None] = {}
    for side, landmark in (("left", 15), ("right", 16)):
        lm = schemas.column_to_numpy(hands, f"{side}_keypoints_2d", np.float64)
        size = np.linalg.norm(lm[:, 9] - lm[:, 0], axis=-1)
        d = np.linalg.norm(kp[:, landmark] - lm[:, 0], axis=-1) / np.where(size > 0, size, np.nan)
        ok = np.isfinite(d) & (conf[:, landmark] >= 0.5)
        out[side] = _r(float(d[ok].mean())) if ok.any() else None
    return out


def detector_wrist_offset(keypoints: Any, hands: Any) -> dict[str, dict[str, float | None] | None]:
    """Per side: MediaPipe Pose's wrist (confidence >= 0.5) minus the hand estimator's wrist landmark, in the hand's
    own 2D frame (x along wrist -> middle knuckle, y across), in hand sizes: {frames, along_mean, along_std,
    across_mean, across_std} over frames with both, None where there are fewer than 3."""
    from tamaththul3d import schemas

    kp = schemas.column_to_numpy(keypoints, "keypoints_2d", np.float64)
    conf = schemas.column_to_numpy(keypoints, "keypoints_conf", np.float64)
    out: dict[str, dict[str, float | None] | None] = {}
    for side, landmark in (("left", 15), ("right", 16)):
        lm = schemas.column_to_numpy(hands, f"{side}_keypoints_2d", np.float64)
        axis = lm[:, 9] - lm[:, 0]
        size = np.linalg.norm(axis, axis=-1)
        ok = np.isfinite(size) & (size > 0) & np.isfinite(kp[:, landmark]).all(-1) & (conf[:, landmark] >= 0.5)
        if ok.sum() < 3:
            out[side] = None
            continue
        unit = axis[ok] / size[ok, None]
        offset = (kp[ok, landmark] - lm[ok, 0]) / size[ok, None]
        along = (offset * unit).sum(-1)
        across = offset[:, 1] * unit[:, 0] - offset[:, 0] * unit[:, 1]
        out[side] = {"frames": int(ok.sum()),
                     "along_mean": _r(float(along.mean())), "along_std": _r(float(along.std())),
                     "across_mean": _r(float(across.mean())), "across_std": _r(float(across.std()))}
    return out


def hand_landmark_noise(hands: Any) -> dict[str, dict[str, float | None]]:
    """Per side: the hand estimator's own frame-to-frame landmark noise (sigma per coordinate from the 2nd, 3rd and
    4th differences, in hand sizes) and the hand error that noise alone gives a noise-free avatar
    (`image_agreement.landmark_noise`): the floor under the hand figures above."""
    from tamaththul3d import schemas
    from tamaththul3d.operators.image_agreement import landmark_noise

    out = {}
    for side in ("left", "right"):
        present = hands.column(f"{side}_present").to_numpy(zero_copy_only=False).astype(bool)
        noise = landmark_noise(schemas.column_to_numpy(hands, f"{side}_keypoints_2d", np.float64), present)
        out[side] = {k: _r(v) for k, v in noise.items()}
    return out


def _r(v: float | None, digits: int = 4) -> float | None:
    return None if v is None or not np.isfinite(v) else round(float(v), digits)


def floors(per_clip: dict[str, Any]) -> dict[str, Any]:
    hand_ok, arm_ok, arm_pose_ok, arm_all_ok, smooth_ok, artic_ok = True, True, True, True, True, True
    worst: dict[str, Any] = {}
    for clip, fig in per_clip.items():
        final, refined = fig["stages"]["smooth"], fig["stages"]["refine"]
        for side in ("left", "right"):
            h = final[side]["hand_sizes"]
            if h is not None and h > FLOOR_HAND_SIZES:
                hand_ok = False
            a = final[side]["arm_worst_box_percent"]
            arm_ok &= a is None or a <= FLOOR_ARM_BOX_PERCENT
            a_pose = final[side]["arm_pose_worst_box_percent"]
            arm_pose_ok &= a_pose is None or a_pose <= FLOOR_ARM_BOX_PERCENT
            a_all = final[side]["arm_worst_box_percent_including_off_image"]
            if a_all is not None and a_all > FLOOR_ARM_BOX_PERCENT:
                arm_all_ok = False
            for joint, v in final[side]["arm_pose"].items():
                r = refined[side]["arm_pose"][joint]["px"]
                if v["px"] is not None and r is not None and v["px"] > SMOOTH_TOLERANCE * r:
                    smooth_ok = False
            hr, hs = refined[side]["hand_px"], final[side]["hand_px"]
            if hr is not None and hs is not None and hs > SMOOTH_TOLERANCE * hr:
                smooth_ok = False
            pr, ps = refined[side]["hand_procrustes_sizes"], final[side]["hand_procrustes_sizes"]
            if pr is not None and ps is not None and ps > SMOOTH_TOLERANCE * pr:
                artic_ok = False
            worst[f"{clip}.{side}"] = {"hand_sizes": h, "arm_worst_box_percent": a,
                                       "arm_pose_worst_box_percent": a_pose,
                                       "arm_worst_box_percent_including_off_image": a_all}
    return {"hand_le_0.15_hand_sizes": hand_ok, "arm_joints_le_2.5_percent_box": arm_ok,
            "arm_joints_le_2.5_percent_box_pose_wrist": arm_pose_ok,
            "arm_joints_le_2.5_percent_box_including_off_image": arm_all_ok,
            "smooth_within_10_percent_of_refine": smooth_ok, "articulation_growth_le_10_percent": artic_ok,
            **contact_floors(per_clip), "smoothing_bound": smoothing_floors(per_clip), "final": worst}


def contact_floors(per_clip: dict[str, Any]) -> dict[str, Any]:
    """The contact floors on the final (smooth) table: labelled hand-head distance, hand-hand distance on contact
    frames, penetration p95 (module docstring); None where no clip has the frames a floor judges."""
    labelled, hand_hand, penetration = [], [], []
    for fig in per_clip.values():
        final = fig["stages"]["smooth"]
        if "contact_labelled" in final:
            labelled.append(final["contact_labelled"]["hand_head_distance_mm"])
        for side in ("left", "right"):
            hand_hand.append(final["contact"][side]["hand_hand_distance_mm"])
            penetration.append(final["contact"][side]["penetration_p95_mm"])

    def floor(values: list[float | None], limit: float) -> bool | None:
        seen = [v for v in values if v is not None]
        return None if not seen else all(v <= limit for v in seen)

    return {"labelled_hand_head_le_30_mm": floor(labelled, FLOOR_CONTACT_HEAD_MM),
            "hand_hand_contact_le_15_mm": floor(hand_hand, FLOOR_CONTACT_HAND_MM),
            "penetration_p95_le_5_mm": floor(penetration, FLOOR_PENETRATION_P95_MM)}


def smoothing_floors(per_clip: dict[str, Any]) -> dict[str, Any]:
    """Per clip the smoothing bound of every side and joint group (`image_agreement.smoothing_within_bound`,
    against the clip's own detections), and `all_within` over the clips."""
    from tamaththul3d.operators.image_agreement import smoothing_within_bound

    out: dict[str, Any] = {}
    for clip, fig in per_clip.items():
        out[clip] = smoothing_within_bound(fig["stages"]["refine"], fig["stages"]["smooth"],
                                           fig["detection_noise_px"])
    out["all_within"] = all(v["all_within"] for v in out.values())
    return out


def clip_paths(folder: Path) -> list[Path]:
    """The .mp4 files of a folder, sorted; exits with what to pass where there are none."""
    videos = sorted(Path(folder).glob("*.mp4"))
    if not videos:
        raise SystemExit(f"no .mp4 videos under {Path(folder).resolve()} (the shared sample data lives in "
                         "../shared/data/videos next to the project root); pass --videos")
    return videos


def embedded_worker(model_dir: Path | None = None, overrides: dict[str, dict[str, Any]] | None = None
                    ) -> tuple[Any, Any, Path]:
    """(ShardWorker set up, its Config, the body-model folder): the embedded default in this process, torch and
    OpenCV on one thread (one worker per core, as in a run), the body model from model_dir (a folder with
    smplx/SMPLX_NEUTRAL.npz) or a fresh stand-in in a temp folder, config `overrides` as `--set` gives them."""
    os.environ.setdefault("MPLCONFIGDIR", tempfile.mkdtemp(prefix="mpl_"))
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    from tamaththul3d.kinematics.standin import write_standin_model
    from tamaththul3d.workflow.config import Config
    from tamaththul3d.workflow.run.runner import ShardWorker

    if model_dir is None:
        model_dir = Path(tempfile.mkdtemp(prefix="bench_standin_"))
        write_standin_model(model_dir)
    config = Config().replace(body_model={"path": str(model_dir), "allow_standin": False}, **(overrides or {}))
    worker = ShardWorker(config)
    worker.setup()
    return worker, config, model_dir


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--videos", type=Path, default=DEFAULT_VIDEOS, help="folder of .mp4 files")
    ap.add_argument("--model-dir", type=Path, default=None,
                    help="folder with smplx/SMPLX_NEUTRAL.npz (default: a fresh stand-in in a temp folder)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="config override (repeatable)")
    ap.add_argument("--hand-backends", default=None, metavar="A,B",
                    help="run once per hand backend ([hand] backend) and compare them, e.g. mediapipe,litert")
    ap.add_argument("--keypoints-backends", default=None, metavar="A,B",
                    help="run once per keypoints backend ([keypoints] backend) and compare them, e.g. mediapipe,litert")
    ap.add_argument("--json", action="store_true", help="print the JSON object only, on one line")
    args = ap.parse_args(argv)
    if args.hand_backends is not None and args.keypoints_backends is not None:
        ap.error("give --hand-backends or --keypoints-backends, not both (each compares one operator's backends)")

    videos = clip_paths(args.videos)
    overrides = parse_sets(args.set)
    if args.keypoints_backends is not None:
        runs = {name: run_clips(videos, args.model_dir, {**overrides, "keypoints": {
                    **overrides.get("keypoints", {}), "backend": name}})
                for name in (b.strip() for b in args.keypoints_backends.split(",") if b.strip())}
        out = {"benchmark": "image agreement of the avatar on the shared real clips, per keypoints backend",
               "config_overrides": overrides, "keypoints_backend_comparison": compare_hand_backends(runs),
               "per_keypoints_backend": runs}
    elif args.hand_backends is None:
        out = run_clips(videos, args.model_dir, overrides)
    else:
        runs = {name: run_clips(videos, args.model_dir, {**overrides, "hand": {**overrides.get("hand", {}),
                                                                               "backend": name}})
                for name in (b.strip() for b in args.hand_backends.split(",") if b.strip())}
        out = {"benchmark": "image agreement of the avatar on the shared real clips, per hand backend",
               "config_overrides": overrides, "hand_backend_comparison": compare_hand_backends(runs),
               "per_hand_backend": runs}
    print(json.dumps(out, indent=None if args.json else 1))
    return out


def run_clips(videos: list[Path], model_dir: Path | None, overrides: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Every clip through the shard worker's path under `overrides`: per-clip figures, floors, seconds."""
    worker, config, model_dir = embedded_worker(model_dir, overrides)
    from tamaththul3d.kinematics.body_model import load_body_model

    body_model = load_body_model(model_dir)
    per_clip, seconds = {}, {}
    for path in videos:
        t0 = time.perf_counter()
        result = worker.annotate_video(path.stem, str(path))
        tables = {**result.tables, **worker.run_geometry(result.tables)}
        seconds[path.stem] = round(time.perf_counter() - t0, 2)
        per_clip[path.stem] = clip_figures(tables, body_model, config.body.camera,
                                        LABELLED_CONTACT.get(path.stem))
        per_clip[path.stem]["hand_found_where_wrist_in_view"] = hand_found_where_wrist_in_view(tables)
    return {"benchmark": "image agreement of the avatar on the shared real clips (embedded default)",
            "config_overrides": overrides, "body_model": str(body_model.identity), "seconds": seconds,
            "per_clip": per_clip, "floors": floors(per_clip)}


def hand_found_where_wrist_in_view(tables: dict[str, Any]) -> dict[str, dict[str, int]]:
    """Per side: frames whose pose wrist is in view (inside the frame, visibility >= 0.5) and how many of them have
    a hand from the hand estimator (the hands table's own detections, before align fills or falls back)."""
    from tamaththul3d import schemas
    from tamaththul3d.operators.backends.pose_landmarks import MIN_VISIBILITY
    from tamaththul3d.operators.keypoints import L_WRIST, R_WRIST, table_landmarks_in_image

    keypoints, hands = tables["keypoints"], tables["hands"]
    conf = schemas.column_to_numpy(keypoints, "keypoints_conf")
    inside = table_landmarks_in_image(keypoints)
    out = {}
    for side, wrist in (("left", L_WRIST), ("right", R_WRIST)):
        view = inside[:, wrist] & (conf[:, wrist] >= MIN_VISIBILITY)
        present = hands.column(f"{side}_present").to_numpy(zero_copy_only=False).astype(bool)
        out[side] = {"wrist_in_view": int(view.sum()), "hand_found": int((view & present).sum())}
    return out


def compare_hand_backends(runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Per clip and side, each backend's coverage where the wrist is in view and its final (smooth) figures."""
    first = next(iter(runs.values()))
    out: dict[str, Any] = {}
    for clip in first["per_clip"]:
        for side in ("left", "right"):
            row = {}
            for name, run in runs.items():
                fig = run["per_clip"][clip]
                final = fig["stages"]["smooth"]
                row[name] = {**fig["hand_found_where_wrist_in_view"][side],
                             "final_hand_coverage": final.get("hand_coverage", {}).get(side),
                             "hand_sizes": final[side]["hand_sizes"],
                             "hand_procrustes_sizes": final[side]["hand_procrustes_sizes"],
                             "arm_worst_box_percent": final[side]["arm_worst_box_percent"],
                             "seconds": run["seconds"][clip]}
            out[f"{clip}.{side}"] = row
    return out


if __name__ == "__main__":
    main()
