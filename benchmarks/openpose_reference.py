"""The avatar and the MediaPipe inputs against a detector of another family: OpenPose on a real clip.

    python benchmarks/openpose_reference.py --json [--clip ../shared/data/reference/wlasl_30385] [--model-dir DIR]

The clip folder holds `video.mp4` and `openpose/*_keypoints.json` (OpenPose 1.3 per-frame JSON, one file per frame
in frame order: `pose_keypoints_2d` BODY_25 and `hand_left_keypoints_2d` / `hand_right_keypoints_2d` 21 points
each, x, y, confidence in px; where two people appear, the one with the larger keypoint box is taken). The
embedded default annotates the video through the shard worker's own code path (benchmarks/realvideo.py's
`embedded_worker`), then per joint and side it prints the mean 2D distance from OpenPose, in px and in % of the
torso height, with the frames it rests on:
- `avatar`, per stage (body, align, refine, smooth): the SMPL-X shoulders, elbows and wrists projected with the
  table's camera (`image_agreement.table_joints`, `project_points`), and `hand`: the 16 hand joints (wrist and
  15 finger joints, MANO order) against OpenPose's hand points of the same landmarks, mean over the joints;
- `mediapipe`: the run's own inputs: MediaPipe Pose's shoulders, elbows and wrists (confidence >= 0.5, inside the
  frame, as the image agreement judges them), `wrist_hand_landmark` the hand estimator's wrist landmark, and
  `hand` its 16 landmarks of the same joints;
- `avatar_on_mediapipe_frames`, per stage: the avatar's figures on only the frames where the MediaPipe figure of
  the same joint counts (its keypoint confident and inside the frame; for `wrist` and `hand`, where the hand
  estimator found that hand). MediaPipe is scored on the frames where it sees the joint and the avatar on every
  frame OpenPose does, so `avatar` against `mediapipe` mixes frames; this pair compares like with like;
- `elbow_reach`, per stage and side (`image_agreement.elbow_reach_deficit_m`, `reach_summary`): on how many
  frames the avatar's upper arm, hanging from its shoulder joint, cannot reach the viewing ray of MediaPipe's elbow
  at any rotation, by how much, and both elbows' distance from OpenPose's (% of the torso height) on those frames
  and on the others. It tells an elbow the fit could have put on its keypoint from one that the arm's length and
  the shoulder's position and depth keep off it. The `circle_best_*` figures take the elbows that keep the
  avatar's upper arm and forearm lengths with its shoulder and wrist where they are (`best_elbow_on_circle_px`,
  the arm's swivel) and give the nearest of them to OpenPose's elbow (`circle_best_torso_percent`), the same with
  the shoulder joint moved onto OpenPose's shoulder's viewing ray at its own depth
  (`..._from_openpose_shoulder_...`), and to MediaPipe's, the fit's own evidence (`..._to_mediapipe_...`, beside
  `avatar_elbow_to_mediapipe_torso_percent`). An avatar elbow at its circle's best is held by where the shoulder
  and the wrist are and by the bones' lengths, not by the fit's optimiser or its priors; the moved shoulder says
  how much of the rest the other family's shoulder would take.
- `upper_arm`: where an elbow error comes from. `detectors`, per side: MediaPipe's shoulder and elbow minus
  OpenPose's (median dx, dy px; median distance, % of the torso height), which says whether the two families put
  the joint at the same place; `length_torso_percent`: the median 2D upper arm (shoulder -> elbow) of OpenPose, of
  MediaPipe and of the avatar per stage; `elbow_error`, per stage and side, against each detector: the avatar's
  elbow minus the detector's, split along that detector's upper arm (median, % of the torso height; negative: short
  of the elbow, towards the shoulder) and across it (median of the absolute value). An error along the arm with
  the lengths apart is the arm's length; with the lengths equal and the shoulders apart, the shoulder's.
- `own_detections_box_percent`: the last stage's arm joints against the run's own detections, as
  benchmarks/realvideo.py scores the shared clips (`image_agreement`: % of the signer box; the wrist against the
  hand estimator's wrist landmark where it found the hand).
OpenPose points count where their confidence reaches OpenPose's own default render thresholds
(`OPENPOSE_BODY_THRESHOLD` 0.05, `OPENPOSE_HAND_THRESHOLD` 0.2), the detector's documented defaults.

Torso height (px), one per clip: OpenPose's neck (1) to mid-hip (8) median over frames where both are seen, where
at least half the frames see them; otherwise (an upper-body clip: this one never shows the hips) the clip's median
OpenPose shoulder width (2 -> 5) times the body model's own rest-pose ratio |neck - pelvis| / |left shoulder -
right shoulder| (SMPL-X joints 12, 0, 16, 17; betas 0), which says how tall a torso of that width is. `torso_height`
prints which was used. The signer box (% of the run's detections `person_box` height) is printed too, as the image
agreement's own unit.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))         # realvideo's embedded worker and stage names

DEFAULT_CLIP = Path(__file__).resolve().parents[1] / "../shared/data/reference/wlasl_30385"
#: OpenPose's default render thresholds (its --render_threshold and --hand_render_threshold).
OPENPOSE_BODY_THRESHOLD = 0.05
OPENPOSE_HAND_THRESHOLD = 0.2
#: BODY_25 keypoints per side: (shoulder, elbow, wrist); and the neck, mid-hip.
OPENPOSE_ARM = {"left": (5, 6, 7), "right": (2, 3, 4)}
OPENPOSE_NECK, OPENPOSE_MID_HIP = 1, 8


def read_openpose(folder: Path) -> dict[str, np.ndarray]:
    """{"body": (T, 25, 3), "left_hand", "right_hand": (T, 21, 3)} x, y px and confidence from one JSON per frame
    (sorted by name); frames without a person are NaN with confidence 0."""
    files = sorted(Path(folder).glob("*_keypoints.json"))
    if not files:
        raise SystemExit(f"no OpenPose *_keypoints.json under {Path(folder).resolve()}; pass --clip with the folder "
                         "that holds video.mp4 and openpose/")
    out = {"body": np.zeros((len(files), 25, 3)), "left_hand": np.zeros((len(files), 21, 3)),
           "right_hand": np.zeros((len(files), 21, 3))}
    for t, path in enumerate(files):
        people = json.loads(path.read_text()).get("people", [])
        if not people:
            continue

        def box_area(person: dict) -> float:
            p = np.asarray(person["pose_keypoints_2d"], np.float64).reshape(-1, 3)
            seen = p[p[:, 2] > 0, :2]
            return float(np.prod(seen.max(0) - seen.min(0))) if len(seen) > 1 else 0.0

        person = max(people, key=box_area)
        for key, name in (("body", "pose_keypoints_2d"), ("left_hand", "hand_left_keypoints_2d"),
                          ("right_hand", "hand_right_keypoints_2d")):
            values = np.asarray(person.get(name) or [], np.float64)
            if values.size == out[key][t].size:
                out[key][t] = values.reshape(out[key][t].shape)
    for key, threshold in (("body", OPENPOSE_BODY_THRESHOLD), ("left_hand", OPENPOSE_HAND_THRESHOLD),
                           ("right_hand", OPENPOSE_HAND_THRESHOLD)):
        unseen = out[key][..., 2] < threshold
        out[key][..., :2][unseen] = np.nan
    return out


def torso_height_px(openpose: dict[str, np.ndarray], body_model: Any) -> dict[str, Any]:
    """{"px", "definition"}: the clip's torso height (module docstring)."""
    from tamaththul3d.kinematics.skeleton import L_SHOULDER, NECK, PELVIS, R_SHOULDER

    body = openpose["body"][..., :2]
    neck_hip = np.linalg.norm(body[:, OPENPOSE_NECK] - body[:, OPENPOSE_MID_HIP], axis=-1)
    if np.isfinite(neck_hip).mean() >= 0.5:
        return {"px": float(np.nanmedian(neck_hip)), "definition": "OpenPose neck -> mid-hip, median"}
    width = np.linalg.norm(body[:, OPENPOSE_ARM["left"][0]] - body[:, OPENPOSE_ARM["right"][0]], axis=-1)
    rest = np.asarray(body_model.J_template)
    ratio = np.linalg.norm(rest[NECK] - rest[PELVIS]) / np.linalg.norm(rest[L_SHOULDER] - rest[R_SHOULDER])
    return {"px": float(np.nanmedian(width) * ratio), "shoulder_width_px": float(np.nanmedian(width)),
            "body_model_torso_to_shoulder_ratio": round(float(ratio), 4),
            "definition": "OpenPose shoulder width (median) x the body model's rest torso / shoulder-width ratio "
                          "(the hips are not seen)"}


def _score(pred: np.ndarray, ref: np.ndarray, torso_px: float, box_px: np.ndarray) -> dict[str, Any]:
    """Mean 2D distance of pred from ref ((T, 2) or (T, J, 2), mean over J per frame) over frames where both are
    finite: px, % of the torso height, % of the signer box height, frames."""
    d = np.linalg.norm(pred - ref, axis=-1)
    if d.ndim == 2:
        d = np.where(np.isfinite(d).all(-1), d.mean(-1), np.nan)
    ok = np.isfinite(d)
    if not ok.any():
        return {"px": None, "torso_percent": None, "box_percent": None, "frames": 0}
    return {"px": round(float(d[ok].mean()), 3), "torso_percent": round(float(100.0 * d[ok].mean() / torso_px), 3),
            "box_percent": round(float(100.0 * np.nanmean(d[ok] / box_px[ok])), 3), "frames": int(ok.sum())}


def along_and_across(pred_elbow: np.ndarray, ref_shoulder: np.ndarray, ref_elbow: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The elbow error pred - ref split along the reference upper arm and across it: (along (T,), across (T,)) px.

    pred_elbow, ref_shoulder, ref_elbow: (T, 2) px. along: the error's component on the unit shoulder -> elbow
    direction (negative: the predicted elbow falls short, towards the shoulder); across: the signed component
    perpendicular to it (positive: clockwise from the bone as the image is seen, y down). NaN where a point is not
    finite or the reference bone has no length."""
    bone = ref_elbow - ref_shoulder
    length = np.linalg.norm(bone, axis=-1, keepdims=True)
    unit = np.where(length > 0, bone / np.where(length > 0, length, 1.0), np.nan)
    error = pred_elbow - ref_elbow
    return (error * unit).sum(-1), unit[:, 0] * error[:, 1] - unit[:, 1] * error[:, 0]


def _median(values: np.ndarray, scale: float = 1.0) -> float | None:
    ok = np.isfinite(values)
    return round(float(np.median(values[ok]) * scale), 3) if ok.any() else None


def upper_arm_figures(detected: dict[str, dict[str, np.ndarray]], avatar: dict[str, dict[str, np.ndarray]],
                      torso_px: float) -> dict[str, Any]:
    """The `upper_arm` figures of the module docstring.

    detected: {"mediapipe" | "openpose": {side: (T, 2, 2) px shoulder, elbow (NaN where unseen)}}; avatar: {stage:
    {side: (T, 2, 2) px}} the same joints projected; torso_px: the clip's torso height (the unit of the %)."""
    pct = 100.0 / torso_px
    mp, op = detected["mediapipe"], detected["openpose"]
    out: dict[str, Any] = {"detectors": {}, "length_torso_percent": {}, "elbow_error": {}}
    for side in op:
        out["detectors"][side] = {}
        for j, joint in enumerate(("shoulder", "elbow")):
            d = mp[side][:, j] - op[side][:, j]
            out["detectors"][side][joint] = {"mediapipe_minus_openpose_px": [_median(d[:, 0]), _median(d[:, 1])],
                                             "distance_torso_percent": _median(np.linalg.norm(d, axis=-1), pct)}
        lengths = {name: tracks[side] for name, tracks in detected.items()}
        lengths.update({stage: tracks[side] for stage, tracks in avatar.items()})
        out["length_torso_percent"][side] = {name: _median(np.linalg.norm(pts[:, 1] - pts[:, 0], axis=-1), pct)
                                             for name, pts in lengths.items()}
    for stage, tracks in avatar.items():
        out["elbow_error"][stage] = {}
        for side, pts in tracks.items():
            out["elbow_error"][stage][side] = {}
            for name, ref in detected.items():
                along, across = along_and_across(pts[:, 1], ref[side][:, 0], ref[side][:, 1])
                out["elbow_error"][stage][side][f"against_{name}"] = {
                    "along_torso_percent": _median(along, pct),
                    "abs_across_torso_percent": _median(np.abs(across), pct), "frames": int(np.isfinite(along).sum())}
    return out


def _on_frames(points: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """points ((T, 2) or (T, J, 2) px) with the frames outside `frames` ((T,) bool) set to NaN."""
    shape = (len(frames),) + (1,) * (points.ndim - 1)
    return np.where(frames.reshape(shape), points, np.nan)


def score_clip(tables: dict[str, Any], openpose: dict[str, np.ndarray], body_model: Any, camera: str,
               stages: tuple[str, ...]) -> dict[str, Any]:
    """The figures of the module docstring for one annotated clip (tables by name, as the shard worker returns)."""
    from realvideo import TABLE_OF

    from tamaththul3d import schemas
    from tamaththul3d.operators import image_agreement as ia
    from tamaththul3d.operators.fit.camera import backproject, table_camera

    keypoints, hands, detections = ia.stage_inputs(tables)
    n = keypoints.num_rows
    if len(openpose["body"]) != n:
        raise SystemExit(f"the OpenPose folder has {len(openpose['body'])} frames, the video {n}; they must be "
                         "the same frames")
    torso = torso_height_px(openpose, body_model)
    box_px = ia.signer_box_height_px(detections)
    kp = ia.judged_keypoints(keypoints)
    mano = list(ia.MANO_FROM_MEDIAPIPE)
    out: dict[str, Any] = {"frames": n, "torso_height": torso, "avatar": {}, "mediapipe": {},
                           "avatar_on_mediapipe_frames": {}}
    mp_frames: dict[str, dict[str, np.ndarray]] = {}
    for side in ia.SIDES:
        ref_arm = openpose["body"][:, list(OPENPOSE_ARM[side]), :2]
        ref_hand = openpose[f"{side}_hand"][:, mano, :2]
        lm = schemas.column_to_numpy(hands, f"{side}_keypoints_2d", np.float64)
        found = hands.column(f"{side}_present").to_numpy(zero_copy_only=False).astype(bool)
        lm = np.where(found[:, None, None], lm, np.nan)
        mp = {name: _score(kp[:, landmark], ref_arm[:, j], torso["px"], box_px)
              for j, (name, landmark) in enumerate(zip(ia.ARM_NAMES, ia.ARM_LANDMARKS[side]))}
        mp["wrist_hand_landmark"] = _score(lm[:, 0], ref_arm[:, 2], torso["px"], box_px)
        mp["hand"] = _score(lm[:, mano], ref_hand, torso["px"], box_px)
        out["mediapipe"][side] = mp
        mp_frames[side] = {name: np.isfinite(kp[:, landmark]).all(-1)
                           for name, landmark in zip(ia.ARM_NAMES, ia.ARM_LANDMARKS[side])}
        mp_frames[side]["wrist"] = found
        mp_frames[side]["hand"] = found
    out["elbow_reach"] = {}
    arm_tracks = {"mediapipe": {side: kp[:, list(ia.ARM_LANDMARKS[side][:2])] for side in ia.SIDES},
                  "openpose": {side: openpose["body"][:, list(OPENPOSE_ARM[side][:2]), :2] for side in ia.SIDES}}
    avatar_tracks: dict[str, dict[str, np.ndarray]] = {}
    for stage in stages:
        table = tables[TABLE_OF[stage]]
        joints = ia.table_joints(table, body_model)
        uv = ia.project_points(joints, table, camera)
        avatar_tracks[stage] = {side: uv[:, list(ia.ARM_JOINTS[side][:2])] for side in ia.SIDES}
        deficit, upper_arm = ia.elbow_reach_deficit_m(table, keypoints, joints, camera)
        circle_best_mp = ia.elbow_circle_best_px(table, keypoints, joints, camera)
        out["elbow_reach"][stage] = {}
        weak, focal, principal = table_camera(table)
        for k, side in enumerate(ia.SIDES):
            ref_shoulder, ref_elbow = (openpose["body"][:, j, :2] for j in OPENPOSE_ARM[side][:2])
            mp_elbow = kp[:, ia.ARM_LANDMARKS[side][1]]
            shoulder, elbow, wrist = (joints[:, j] for j in ia.ARM_JOINTS[side])
            forearm = np.linalg.norm(wrist - elbow, axis=-1)
            moved = backproject(ref_shoulder, shoulder[:, 2], weak, focal, principal, camera)

            def on_circle(anchor: np.ndarray, target: np.ndarray) -> np.ndarray:
                return ia.best_elbow_on_circle_px(anchor, upper_arm[:, k], wrist, forearm, target, table, camera)

            errors = {"avatar_elbow_torso_percent": np.linalg.norm(uv[:, ia.ARM_JOINTS[side][1]] - ref_elbow, axis=-1),
                      "mediapipe_elbow_torso_percent": np.linalg.norm(mp_elbow - ref_elbow, axis=-1),
                      "circle_best_torso_percent": on_circle(shoulder, ref_elbow),
                      "circle_best_from_openpose_shoulder_torso_percent": on_circle(moved, ref_elbow),
                      "avatar_elbow_to_mediapipe_torso_percent": np.linalg.norm(uv[:, ia.ARM_JOINTS[side][1]]
                                                                                - mp_elbow, axis=-1),
                      "circle_best_to_mediapipe_torso_percent": circle_best_mp[:, k]}
            out["elbow_reach"][stage][side] = ia.reach_summary(deficit[:, k], upper_arm[:, k], errors,
                                                               100.0 / torso["px"])
        out["avatar"][stage], out["avatar_on_mediapipe_frames"][stage] = {}, {}
        for side in ia.SIDES:
            ref_arm = openpose["body"][:, list(OPENPOSE_ARM[side]), :2]
            points = {name: uv[:, joint] for name, joint in zip(ia.ARM_NAMES, ia.ARM_JOINTS[side])}
            points["hand"] = uv[:, list(ia.HAND_JOINTS[side])]
            refs = {name: ref_arm[:, j] for j, name in enumerate(ia.ARM_NAMES)}
            refs["hand"] = openpose[f"{side}_hand"][:, mano, :2]
            out["avatar"][stage][side] = {name: _score(points[name], refs[name], torso["px"], box_px)
                                          for name in points}
            out["avatar_on_mediapipe_frames"][stage][side] = {
                name: _score(_on_frames(points[name], mp_frames[side][name]), refs[name], torso["px"], box_px)
                for name in points}
    out["upper_arm"] = upper_arm_figures(arm_tracks, avatar_tracks, torso["px"])
    own = ia.summarise(ia.image_agreement(tables[TABLE_OF[stages[-1]]], keypoints, hands, detections, body_model,
                                          camera=camera))
    out["own_detections_box_percent"] = {side: {name: (own[side]["arm"][name] or {}).get("box_percent")
                                                for name in ia.ARM_NAMES} for side in ia.SIDES}
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from realvideo import STAGES, embedded_worker, parse_sets

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clip", type=Path, default=DEFAULT_CLIP, help="folder with video.mp4 and openpose/")
    ap.add_argument("--model-dir", type=Path, default=None,
                    help="folder with smplx/SMPLX_NEUTRAL.npz (default: a fresh stand-in in a temp folder)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="config override (repeatable)")
    ap.add_argument("--json", action="store_true", help="print the JSON object only, on one line")
    args = ap.parse_args(argv)
    video = args.clip / "video.mp4"
    if not video.is_file():
        raise SystemExit(f"{video.resolve()} not found; pass --clip with the folder that holds video.mp4 and "
                         "openpose/ (the shared reference clip is ../shared/data/reference/wlasl_30385)")
    openpose = read_openpose(args.clip / "openpose")
    overrides = parse_sets(args.set)
    worker, config, model_dir = embedded_worker(args.model_dir, overrides)
    from tamaththul3d.kinematics.body_model import load_body_model

    body_model = load_body_model(model_dir)
    result = worker.annotate_video(args.clip.name, str(video))
    tables = {**result.tables, **worker.run_geometry(result.tables)}
    out = {"benchmark": "avatar and MediaPipe inputs against OpenPose BODY_25 + hands (embedded default)",
           "clip": args.clip.name, "config_overrides": overrides, "body_model": str(body_model.identity),
           **score_clip(tables, openpose, body_model, config.body.camera, STAGES)}
    print(json.dumps(out, indent=None if args.json else 1))
    return out


if __name__ == "__main__":
    main()
