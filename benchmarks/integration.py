"""Benchmark of the Tamaththul3D integration (align -> refine -> smooth) on the synthetic corpus (issue 3).

    python benchmarks/integration.py --json [--videos 20 --frames 150 --seed 0 --reference-frames 20]

Prints one JSON object. Everything runs on one thread (torch.set_num_threads(1)). Figures:
- align/refine/smooth_us_per_frame: wall time of each operator's call (schema checks included) over the whole shard
  (videos x frames), divided by the frames; a warm-up call on a slice comes first.
- speedup_vs_per_frame_reference: a paper-style script timed on `--reference-frames` frames (default 20, after
  one untimed warm-up frame, as our chain's operators get a warm-up call): one frame at a time, 50 Adam steps
  (lr 1e-2) on the shoulder rotations, each step a FULL-MESH forward through the smplx package plus backward;
  divided by our align + refine + smooth time per frame.
- speedup_vs_batched_smplx_reference: the best simple alternative, the same refinement with smplx on
  `--batched-reference-frames` frames in one batch (one mesh forward + backward per step for all of them, after a
  warm-up step); our chain also aligns and smooths, so this ratio understates the refinement's own gain.
- wrist_rotation_error_max_rad: max geodesic distance between the SMPL-X wrist's global rotation and the hand
  estimator's (converted, mirrored back) over every frame whose hand came from the hand estimator, after align
  and after refine (the chain that carries the invariant). Smoothing then deliberately smooths the wrist
  orientation too: `wrist_rotation_after_smooth` reports how far it moved from the raw estimate and that the
  smoothed wrists carry the smoothed target exactly.
- broken_wrist_rate_naive: plain substitution of the hand estimator's wrist rotation into the body's wrist;
  broken_wrist_rate_aligned: the final (smoothed) table's wrist twists. Threshold 45 degrees.
- jitter_reduction = 1 - jitter(smoothed) / jitter(refined), all 55 joints, camera frame, windows inside one
  segment; mpjpe_mm_unsmoothed / _smoothed: pelvis-relative MPJPE of refined / smoothed against the truth.
- refined_arm_noise_deg: the refined arms' rotation noise per video (`fit.noise.arm_noise_deg`), min / median /
  max over the corpus, beside `smooth.body_reference_noise_deg` (the noise the body weights hold at; it is chosen
  at or below the min, so the body-noise-adaptive smoother smooths every synthetic video as configured).
- ablation: PA-MPVPE per region (mm) against the synthetic truth for body_only (the body estimator as is),
  coord_conversion (hand estimator's fingers converted and substituted, wrist untouched), geometric_alignment,
  refinement, full (smoothed); and cam_mpvpe_l/rhand_mm, the hands' vertex error in the camera frame after pelvis
  alignment only (operators.metrics.hand_mpvpe_pelvis_aligned_mm), which also sees the arm and the wrist rotation.
- refinement: arm-joint error (elbows and wrists, pelvis-relative, mm) before/after refine on the corpus as
  observed, and with the shoulders additionally perturbed by `--shoulder-perturbation-deg`.
- align_methods: both forearm methods (align.forearm) through the whole chain: after align and after smoothing the
  arm-joint error, the broken-wrist rate, the distributions (|deg| p50/p90/p99/max over hand-estimator frames) of
  the wrist's swing and twist about the forearm axis, the mean error of the elbow's and of the wrist's twist
  against the ground truth's split (synthetic/motion.py puts a per-signer share of the twist at the wrist), the
  final PA-MPVPE and camera-frame hand errors; `ground_truth` gives the truth's own distributions, and
  `twist_limited_rate` the share of frames where align.forearm_twist_limit_deg cut the hand estimator's turn
  (those frames are left out of wrist_rotation_error_max_rad, by design not exact), `twist_limit_after_align` the
  camera-frame hand error after align with the limit and without it.
  The ablation's `diagnostic_elbow_solve_only_eq4` row is Eq. 4 alone (the old `paper` mode, forearm swung).
- modularity: the full chain with the "good" and the "poor" synthetic body estimator and the same hand estimator;
  hand_difference_mm on per-hand PA-MPVPE, hand_difference_cam_mm on the camera-frame hand error.
- depth_and_contact (new scenes and observations: the figures above do not change):
  `wrist_depth_error_mm`: mean |error| of each wrist's depth (camera z) relative to the pelvis and relative to the
  head joint, per stage (body, aligned, refined, smoothed) and for the observed MediaPipe world landmarks (hip-
  relative wrist depth), on `--depth-videos` corpus videos observed as the corpus is, with a faces table as the
  pipeline's face operator gives one (`default`), the same with MediaPipe-like world-landmark depth errors
  (`mediapipe_like_depth`: synthetic.observations.MEDIAPIPE_LIKE_DEPTH, depth pulled halfway to the torso plane,
  noise a quarter of the distance from it), and without the faces table (`without_faces`: no head estimate, so no
  head row and the wrists' targets absolute); per stage also `head_depth_profile_percent`: the standard deviation
  over each video's frames of log(head depth / true head depth), x 100, averaged over the videos (how far the
  avatar's distance from the camera wanders from frame to frame; a constant factor per video is not counted) and
  `head_rotation_error_deg`: the mean angle between the avatar's and the truth's global head rotation (camera
  frame);
  `contact`: `--contact-scenes` scenes per kind (synthetic.motion.contact_sequence: the right index fingertip on
  the chin, "face", or on the left palm, "hand", frames 35-65 of 90), observed with the MediaPipe-like depth
  errors, through the chain: the median right-hand surface distance to the head / the left hand over the contact
  frames (mm, 0 where they overlap; operators.contact_metrics.surface_gaps) and the penetration p95 over all
  frames (mm), for the ground truth itself and per stage. The scenes' observations carry a faces table
  (synthetic.observations.observe(faces=True)), which align's face fit and the depth operator read;
  `depth_classified_as_<kind>`: the share of the contact frames (and of the other frames) on which the depth
  operator classifies the right hand's contact as that kind.
  `contact_selfie_distance`: the same scenes at a selfie's 0.5 m (contact_sequence's signer_depth_m: the signer
  that far with the face in the middle of the image, or, for the hand scenes, the touching palm on the optical
  axis that far), where the depth operator can decide contact.
  `ground_truth_penetration_mm`: the depth corpus's truth itself (full mesh, contact_metrics.surface_gaps):
  p95 and max over frames and hands, and the share of frame-sides deeper than 5 mm.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tamaththul3d import schemas  # noqa: E402
from tamaththul3d.kinematics.body_model import load_body_model, load_body_model_or_standin  # noqa: E402
from tamaththul3d.kinematics.fk import local_to_global  # noqa: E402
from tamaththul3d.kinematics.rotations import (  # noqa: E402
    geodesic_distance, project_weak_perspective, rotmat_to_rotvec, rotvec_to_rotmat, twist_angle,
)
from tamaththul3d.kinematics.skeleton import L_ELBOW, L_SHOULDER, L_WRIST, R_ELBOW, R_SHOULDER, R_WRIST  # noqa: E402
from tamaththul3d.operators.fit import indices as ix  # noqa: E402
from tamaththul3d.operators.fit.noise import arm_noise_deg  # noqa: E402
from tamaththul3d.operators.fit.temporal import sampling_times  # noqa: E402
from tamaththul3d.operators.fit import arm_chain as ac  # noqa: E402
from tamaththul3d.operators import align as al  # noqa: E402
from tamaththul3d.operators import depth as dp  # noqa: E402
from tamaththul3d.operators import metrics as m  # noqa: E402
from tamaththul3d.operators import refine as rf  # noqa: E402
from tamaththul3d.operators import smooth as sm  # noqa: E402
from tamaththul3d.synthetic import generate_corpus  # noqa: E402
from tamaththul3d.synthetic.observations import ground_truth_table, observe  # noqa: E402
from tamaththul3d.workflow.config import Config  # noqa: E402

SIDES = ix.SIDES
#: Signer distance (m) of the `contact_selfie_distance` scenes: a selfie video's, near enough for the depth
#: operator to decide contact from apparent size (it does so for hands within ~0.6 m; DepthConfig.resolved_gap_m).
SELFIE_SIGNER_DEPTH_M = 0.5
ARM_JOINTS = [L_ELBOW, R_ELBOW, L_WRIST, R_WRIST]


def build_shard(body_model, seed: int, videos: int, frames: int, body_quality: str,
                wrist_range_scale: float = 1.0) -> dict[str, pa.Table]:
    corpus = generate_corpus(seed, videos, (frames, frames), wrist_range_scale=wrist_range_scale,
                             body_model=body_model)
    obs = [observe(seq, body_model, seed, body_quality=body_quality) for _, seq in corpus]
    tables = {k: pa.concat_tables([o[k] for o in obs]) for k in obs[0]}
    tables["gt"] = pa.concat_tables([ground_truth_table(seq, body_model) for _, seq in corpus])
    return tables


def wrist_depth_errors_mm(table: pa.Table, gt_joints: np.ndarray, gt_head_rotmats: np.ndarray, body_model,
                          ) -> dict[str, float]:
    """Mean |error| (mm) of the wrists' camera depth relative to the pelvis and to the head joint, both sides,
    `head_depth_profile_percent` and `head_rotation_error_deg` (module docstring)."""
    from tamaththul3d.kinematics.rotations import geodesic_distance
    from tamaththul3d.kinematics.skeleton import HEAD
    from tamaththul3d.operators.face_align import head_rotmats

    joints = m.posed_joints(m.table_params(table), body_model)
    out = {}
    for name, ref in (("pelvis_relative", 0), ("head_relative", HEAD)):
        pred = joints[:, [L_WRIST, R_WRIST], 2] - joints[:, [ref], 2]
        true = gt_joints[:, [L_WRIST, R_WRIST], 2] - gt_joints[:, [ref], 2]
        out[name] = float(np.abs(pred - true).mean() * 1000.0)
    videos = table.column("video_id").to_numpy(zero_copy_only=False)
    log_ratio = np.log(joints[:, HEAD, 2] / gt_joints[:, HEAD, 2])
    out["head_depth_profile_percent"] = float(np.mean([log_ratio[videos == v].std() for v in np.unique(videos)])
                                              * 100.0)
    head = head_rotmats(torch.from_numpy(np.asarray(schemas.column_to_numpy(table, "global_orient", np.float64))),
                        torch.from_numpy(schemas.column_to_numpy(table, "body_pose", np.float64).reshape(-1, 21, 3)))
    out["head_rotation_error_deg"] = float(torch.rad2deg(geodesic_distance(head[:, 5], torch.from_numpy(
        gt_head_rotmats))).mean())
    return out


def observed_wrist_depth_error_mm(keypoints: pa.Table, gt_joints: np.ndarray) -> float:
    """Mean |error| (mm) of MediaPipe's world-landmark wrist depth (15, 16) relative to its hip midpoint (its
    origin) against the truth's wrist depth relative to the hip-joint midpoint."""
    from tamaththul3d.kinematics.skeleton import L_HIP, R_HIP

    world = schemas.column_to_numpy(keypoints, "world_landmarks", np.float64)
    observed = world[:, [15, 16], 2]
    true = gt_joints[:, [L_WRIST, R_WRIST], 2] - 0.5 * (gt_joints[:, [L_HIP], 2] + gt_joints[:, [R_HIP], 2])
    return float(np.nanmean(np.abs(observed - true)) * 1000.0)


def depth_corpus_truth(body_model, seed: int, videos: int, frames: int) -> tuple[list, pa.Table, np.ndarray,
                                                                                np.ndarray]:
    """The depth corpus (`generate_corpus`, every video `frames` long) and its truth: (corpus, the ground-truth
    table, its posed joints (N, J, 3) m camera frame, the head's global rotations (N, 3, 3))."""
    from tamaththul3d.operators.face_align import head_rotmats

    corpus = generate_corpus(seed, videos, (frames, frames), body_model=body_model)
    gt = pa.concat_tables([ground_truth_table(seq, body_model) for _, seq in corpus])
    gt_joints = m.posed_joints(m.table_params(gt), body_model)
    gt_head = head_rotmats(torch.from_numpy(schemas.column_to_numpy(gt, "global_orient", np.float64)),
                           torch.from_numpy(schemas.column_to_numpy(gt, "body_pose", np.float64).reshape(-1, 21, 3))
                           )[:, 5].numpy()
    return corpus, gt, gt_joints, gt_head


def depth_figures(body_model, ops, seed: int, videos: int, frames: int) -> dict[str, Any]:
    """`wrist_depth_error_mm` of the module docstring: per observation model, per stage."""
    from tamaththul3d.synthetic.observations import MEDIAPIPE_LIKE_DEPTH, KeypointNoise

    from tamaththul3d.kinematics.surface import part_vertex_ids
    from tamaththul3d.operators.contact_metrics import surface_gaps

    corpus, gt, gt_joints, gt_head = depth_corpus_truth(body_model, seed, videos, frames)
    penetration = surface_gaps(m.posed_vertices(m.table_params(gt), body_model), np.asarray(body_model.faces),
                               part_vertex_ids(body_model))["penetration"] * 1000.0
    out: dict[str, Any] = {"ground_truth_penetration_mm": {
        "p95": float(np.percentile(penetration, 95)), "max": float(penetration.max()),
        "share_over_5mm": float((penetration > 5.0).mean())}}
    for name, noise, faces in (("default", KeypointNoise(), True),
                               ("mediapipe_like_depth", KeypointNoise(**MEDIAPIPE_LIKE_DEPTH), True),
                               ("without_faces", KeypointNoise(), False)):
        obs = [observe(seq, body_model, seed, keypoint_noise=noise, faces=faces) for _, seq in corpus]
        tables = {k: pa.concat_tables([o[k] for o in obs]) for k in obs[0]}
        chain = run_chain(ops, tables)
        out[name] = {"observed_world_landmarks": observed_wrist_depth_error_mm(tables["keypoints"], gt_joints),
                     **{stage: wrist_depth_errors_mm(t, gt_joints, gt_head, body_model) for stage, t in (
                         ("body", body_as_table(tables)), ("aligned", chain["aligned"]),
                         ("refined", chain["refined"]), ("smoothed", chain["smoothed"]))}}
    out["videos"], out["frames_per_video"] = videos, frames
    return out


def contact_figures(body_model, ops, seed: int, scenes: int, signer_depth_m: float | None = None) -> dict[str, Any]:
    """`contact` of the module docstring: per kind, the truth's and each stage's contact distance and penetration."""
    from tamaththul3d.kinematics.surface import part_vertex_ids
    from tamaththul3d.operators.contact_metrics import surface_gaps
    from tamaththul3d.synthetic.motion import CONTACT_KINDS, contact_sequence
    from tamaththul3d.synthetic.observations import MEDIAPIPE_LIKE_DEPTH, KeypointNoise

    parts, faces = part_vertex_ids(body_model), np.asarray(body_model.faces)
    span = (35, 65)
    out: dict[str, Any] = {"contact_frames": list(span), "scenes_per_kind": scenes}
    for kind in CONTACT_KINDS:
        per_stage: dict[str, dict[str, list[np.ndarray]]] = {}
        classified: dict[str, list[np.ndarray]] = {}
        for i in range(scenes):
            seq = contact_sequence(seed + i, body_model, kind, contact_span=span, signer_depth_m=signer_depth_m)
            tables = observe(seq, body_model, seed, keypoint_noise=KeypointNoise(**MEDIAPIPE_LIKE_DEPTH),
                             faces=True)
            chain = run_chain(ops, tables)
            code = np.asarray(chain["hand_depth"].column("right_hand_contact").to_pylist())
            classified.setdefault("contact_frames", []).append(code[span[0]:span[1] + 1] == kind)
            classified.setdefault("other_frames", []).append(np.delete(code, np.arange(span[0], span[1] + 1))
                                                             == kind)
            for stage, table in (("ground_truth", ground_truth_table(seq, body_model)),
                                 ("body", body_as_table(tables)), ("refined", chain["refined"]),
                                 ("smoothed", chain["smoothed"])):
                gaps = surface_gaps(m.posed_vertices(m.table_params(table), body_model), faces, parts)
                gap = gaps["head" if kind == "face" else "hand"][span[0]:span[1] + 1, 1]
                slot = per_stage.setdefault(stage, {"distance": [], "penetration": []})
                slot["distance"].append(np.maximum(gap, 0.0))
                slot["penetration"].append(gaps["penetration"].ravel())
        out[kind] = {stage: {"distance_mm": float(np.median(np.concatenate(v["distance"])) * 1000.0),
                             "penetration_p95_mm": float(np.percentile(np.concatenate(v["penetration"]), 95) * 1000.0)}
                     for stage, v in per_stage.items()}
        out[kind]["depth_classified_as_" + kind] = {k: float(np.concatenate(v).mean()) for k, v in classified.items()}
    return out


def make_operators(config: Config, body_model) -> dict[str, Any]:
    ops = {"align": al.AlignOperator.from_run_config(config), "depth": dp.DepthOperator.from_run_config(config),
           "refine": rf.RefineOperator.from_run_config(config), "smooth": sm.SmoothOperator.from_run_config(config)}
    for op in ops.values():
        op._heavy_body_model = body_model  # the same model for every stage, loaded once
        op._heavy_vposer = None
        op._identity = op.identity()
        op._ready = True
    return ops


def run_chain(ops, tables) -> dict[str, pa.Table]:
    faces = {"faces": tables["faces"]} if "faces" in tables else {}
    aligned = ops["align"]({"body": tables["body"], "hands": tables["hands"], "keypoints": tables["keypoints"],
                            "detections": tables["detections"], **faces})
    # The depth operator as the pipeline runs it (after align, before refine); without a faces table (the
    # corpus's observations) it gives the hands' depths and hand-hand contacts only.
    hand_depth = ops["depth"]({"aligned": aligned, "hands": tables["hands"], "keypoints": tables["keypoints"],
                               **faces})
    refined = ops["refine"]({"aligned": aligned, "keypoints": tables["keypoints"], "hands": tables["hands"],
                             "hand_depth": hand_depth})
    smoothed = ops["smooth"]({**smooth_inputs(refined, tables), "hand_depth": hand_depth})
    return {"aligned": aligned, "hand_depth": hand_depth, "refined": refined, "smoothed": smoothed}


def smooth_inputs(refined: pa.Table, tables: dict[str, pa.Table]) -> dict[str, pa.Table]:
    """The smooth operator's inputs: the refined table, the detections, and the 2D evidence of its final
    image-consistency pass (keypoints, hands), as the shard worker gives them."""
    return {"refined": refined, "detections": tables["detections"], "keypoints": tables["keypoints"],
            "hands": tables["hands"]}


def parse_sets(items: list[str]) -> dict[str, dict[str, Any]]:
    """--set section.key=value, read as the CLI reads it (values as TOML, bare words as strings)."""
    from tamaththul3d.workflow.cli import parse_overrides
    return parse_overrides(items)


def timed_chain(ops, tables, warmup_rows: int = 150) -> tuple[dict[str, pa.Table], dict[str, float]]:
    warm = {k: v.slice(0, warmup_rows) for k, v in tables.items()}
    run_chain(ops, warm)
    seconds = {}
    t = time.perf_counter()
    aligned = ops["align"]({"body": tables["body"], "hands": tables["hands"], "keypoints": tables["keypoints"],
                            "detections": tables["detections"]})
    seconds["align"] = time.perf_counter() - t
    t = time.perf_counter()
    refined = ops["refine"]({"aligned": aligned, "keypoints": tables["keypoints"], "hands": tables["hands"]})
    seconds["refine"] = time.perf_counter() - t
    t = time.perf_counter()
    smoothed = ops["smooth"](smooth_inputs(refined, tables))
    seconds["smooth"] = time.perf_counter() - t
    return {"aligned": aligned, "refined": refined, "smoothed": smoothed}, seconds


# ---------------------------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------------------------

def arm_noise_figures(refined: pa.Table, reference_deg: float) -> dict[str, float]:
    """The refined arms' rotation noise per video (`fit.noise.arm_noise_deg`, degrees per component and frame):
    min / median / max over the corpus, beside `smooth.body_reference_noise_deg`, which must not exceed the min
    (then every synthetic video is smoothed as configured)."""
    vids = refined.column("video_id").to_numpy(zero_copy_only=False)
    valid = refined.column("body_valid").to_numpy(zero_copy_only=False).astype(bool)
    sigma, _ = arm_noise_deg(schemas.column_to_numpy(refined, "body_pose", np.float64), valid, vids,
                             sampling_times(vids, refined.column("timestamp_s").to_numpy()))
    per_video = np.array([sigma[vids == v][0] for v in np.unique(vids)])
    return {"min": float(np.nanmin(per_video)), "median": float(np.nanmedian(per_video)),
            "max": float(np.nanmax(per_video)), "body_reference_noise_deg": reference_deg}


def hand_targets(tables, body_model):
    """(N, 2, 3, 3) hand-estimator wrist rotations (subject's frame) and (N, 2) masks of usable hands."""
    hands = al.convert_hands(tables["hands"], body_model.hands_mean_left, body_model.hands_mean_right)
    rot = np.stack([hands[s]["wrist_rotvecs"] for s in SIDES], 1)
    return rotvec_to_rotmat(torch.from_numpy(np.nan_to_num(rot))), hands


def uses_hand(table) -> np.ndarray:
    return np.stack([table.column(f"{s}_hand_source").to_numpy(zero_copy_only=False) == "hand_estimator"
                     for s in SIDES], 1)


def wrist_error_max(table, targets, keep: np.ndarray | None = None) -> float:
    go = torch.from_numpy(schemas.column_to_numpy(table, "global_orient", np.float64))
    bp = torch.from_numpy(schemas.column_to_numpy(table, "body_pose", np.float64))
    err = geodesic_distance(ac.wrist_glob_rotmats(go, bp), targets).numpy()
    use = uses_hand(table) & (True if keep is None else keep)
    return float(err[use].max()) if use.any() else math.nan


def naive_broken_rate(tables, body_model, targets, hands, threshold_deg) -> float:
    body = tables["body"]
    go = torch.from_numpy(schemas.column_to_numpy(body, "global_orient", np.float64))
    bp = torch.from_numpy(schemas.column_to_numpy(body, "body_pose", np.float64))
    local = ac.local_arm_rotmats(go, bp)
    glob = local_to_global(local, ix.ARM_TREE_PARENTS)
    wrist = al.substitute_wrist(glob[:, list(ix.ARM_SLOTS["shoulder"])], local[:, list(ix.ARM_SLOTS["elbow"])], targets)
    rest = body_model.rest_joints(torch.from_numpy(schemas.column_to_numpy(body, "betas", np.float64)))
    twist = twist_angle(wrist, ac.arm_rest_bones(rest)["forearm_axes"]).numpy()
    has = np.stack([hands[s]["present"] & hands[s]["finite"] for s in SIDES], 1)
    return m.broken_wrist_rate(twist, has, threshold_deg)


def arm_error_mm(table, gt_joints, body_model) -> float:
    j = m.posed_joints(m.table_params(table), body_model)
    rel = j - j[:, :1]
    gt_rel = gt_joints - gt_joints[:, :1]
    return float(np.linalg.norm(rel[:, ARM_JOINTS] - gt_rel[:, ARM_JOINTS], axis=-1).mean() * 1000)


def region_errors(table, gt_vertices, body_model, rows, gt_pelvis) -> dict[str, float]:
    """PA-MPVPE per region, and the hands' vertex error in the camera frame after pelvis alignment only."""
    params = m.table_params(table, rows)
    verts = m.posed_vertices(params, body_model)
    r = m.region_pa_mpvpe_mm(verts, gt_vertices, body_model.hand_vertex_ids)
    pelvis = m.posed_joints(params, body_model)[:, 0]
    c = m.hand_mpvpe_pelvis_aligned_mm(verts, gt_vertices, pelvis, gt_pelvis, body_model.hand_vertex_ids)
    return {"pa_mpvpe_body_mm": float(r["body"].mean()), "pa_mpvpe_lhand_mm": float(r["left_hand"].mean()),
            "pa_mpvpe_rhand_mm": float(r["right_hand"].mean()),
            "cam_mpvpe_lhand_mm": float(c["left_hand"].mean()), "cam_mpvpe_rhand_mm": float(c["right_hand"].mean())}


def wrist_angles_deg(table, body_model) -> dict[str, np.ndarray]:
    """Per frame and side (N, 2), degrees: the wrist's local rotation split about the rest forearm axis into its
    swing (flexion/deviation) and |twist|, and the elbow's signed twist."""
    p = {c: torch.from_numpy(schemas.column_to_numpy(table, c, np.float64)) for c in ("global_orient", "body_pose",
                                                                                       "betas")}
    local = ac.local_arm_rotmats(p["global_orient"], p["body_pose"])
    axes = ac.arm_rest_bones(body_model.rest_joints(p["betas"]))["forearm_axes"]
    wrist, elbow = local[:, list(ix.ARM_SLOTS["wrist"])], local[:, list(ix.ARM_SLOTS["elbow"])]
    swing, twist = ac.shoulder_swing_twist_angles(rotmat_to_rotvec(wrist), axes)
    return {"wrist_swing": np.degrees(swing.numpy()), "wrist_twist": np.degrees(twist.numpy()),
            "elbow_twist": np.degrees(twist_angle(elbow, axes).numpy())}


def distribution(values: np.ndarray) -> dict[str, float]:
    v = np.abs(np.asarray(values, np.float64).ravel())
    return {"p50": float(np.percentile(v, 50)), "p90": float(np.percentile(v, 90)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max())}


def wrapped_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs((a - b + 180.0) % 360.0 - 180.0)


def method_figures(chain, gt_angles, gt_joints, gt_vertices, gt_pelvis, body_model, rows, threshold,
                   targets) -> dict[str, Any]:
    """One forearm method's figures against the ground truth (see the module docstring)."""
    out: dict[str, Any] = {}
    for stage in ("aligned", "smoothed"):
        t = chain[stage]
        ang = wrist_angles_deg(t, body_model)
        tw = np.stack([t.column(f"{s}_wrist_twist_rad").to_numpy() for s in SIDES], 1)
        use = uses_hand(t)
        out[stage] = {
            "arm_joint_error_mm": arm_error_mm(t, gt_joints, body_model),
            "broken_wrist_rate": m.broken_wrist_rate(tw, use, threshold),
            "wrist_swing_deg": distribution(ang["wrist_swing"][use]),
            "wrist_twist_deg": distribution(ang["wrist_twist"][use]),
            "elbow_twist_error_deg": float(wrapped_deg(ang["elbow_twist"], gt_angles["elbow_twist"])[use].mean()),
            "wrist_twist_error_deg": float(wrapped_deg(ang["wrist_twist"], gt_angles["wrist_twist"])[use].mean()),
        }
    out["aligned"]["wrist_rotation_error_max_rad"] = wrist_error_max(chain["aligned"], targets)
    out["smoothed"].update(region_errors(chain["smoothed"], gt_vertices, body_model, rows, gt_pelvis))
    return out


def elbow_solve_only(aligned_coord: pa.Table, targets: torch.Tensor) -> pa.Table:
    """Diagnostic: the paper's Eq. 4 alone (the elbow's whole local rotation solved, R_elbow = G_sh^T R_target
    R_wrist^T, the body's wrist kept), applied to the hand-estimator frames of the coord_conversion table: the old
    `paper` mode, which swings the forearm (and moves the wrist) instead of only turning it."""
    go = torch.from_numpy(schemas.column_to_numpy(aligned_coord, "global_orient", np.float64))
    bp = torch.from_numpy(schemas.column_to_numpy(aligned_coord, "body_pose", np.float64)).clone()
    local = ac.local_arm_rotmats(go, bp)
    glob = local_to_global(local, ix.ARM_TREE_PARENTS)
    sh, wr = list(ix.ARM_SLOTS["shoulder"]), list(ix.ARM_SLOTS["wrist"])
    elbow = glob[:, sh].transpose(-1, -2) @ targets @ local[:, wr].transpose(-1, -2)
    use = torch.from_numpy(uses_hand(aligned_coord))
    for k, side in enumerate(SIDES):
        j = ix.SIDE_JOINTS[side][2] - 1
        bp[:, j] = torch.where(use[:, k, None], rotmat_to_rotvec(elbow[:, k]), bp[:, j])
    i = aligned_coord.schema.get_field_index("body_pose")
    return aligned_coord.set_column(i, aligned_coord.schema.field(i),
                                    schemas.numpy_to_column(bp.numpy(), aligned_coord.schema.field(i)))


def body_as_table(tables) -> pa.Table:
    """The body estimator's own output, as is (its own hands, no alignment), for the body_only row."""
    return tables["body"]


def per_frame_reference(aligned: pa.Table, keypoints: pa.Table, body_model, frames: int, iterations: int = 50,
                        lr: float = 1e-2) -> float:
    """Seconds per frame of a paper-style refinement: one frame at a time, `iterations` Adam steps, each a full
    smplx mesh forward + backward (the joints then come from the mesh model, as a straightforward script does)."""
    layer = body_model.smplx_layer(batch_size=1)
    params = m.table_params(aligned)
    kp = schemas.column_to_numpy(keypoints, "keypoints_2d", np.float64)[:, list(ix.SUPERVISED_MEDIAPIPE)]
    conf = schemas.column_to_numpy(keypoints, "keypoints_conf", np.float64)[:, list(ix.SUPERVISED_MEDIAPIPE)]
    cam_all = schemas.column_to_numpy(aligned, "camera_weak_perspective", np.float64)
    sup = list(ix.SUPERVISED_SMPLX)
    frames = min(frames, aligned.num_rows)
    # The same warm-up our chain gets: one untimed frame (first calls allocate and pick kernels).
    frame_range = [0] + list(range(frames))
    start = None
    for n_done, i in enumerate(frame_range):
        if n_done == 1:
            start = time.perf_counter()
        p = {k: torch.tensor(v[i:i + 1], dtype=torch.float32) for k, v in params.items()}
        shoulders = p["body_pose"][:, 45:51].clone().requires_grad_(True)
        init = shoulders.detach().clone()
        target = torch.tensor(np.nan_to_num(kp[i]), dtype=torch.float32)
        c = torch.tensor(np.nan_to_num(conf[i]), dtype=torch.float32)
        cam = torch.tensor(cam_all[i], dtype=torch.float32)
        opt = torch.optim.Adam([shoulders], lr=lr)
        for _ in range(iterations):
            opt.zero_grad()
            body_pose = torch.cat([p["body_pose"][:, :45], shoulders, p["body_pose"][:, 51:]], dim=1)
            out = layer(global_orient=p["global_orient"], body_pose=body_pose, jaw_pose=p["jaw_pose"],
                        left_hand_pose=p["left_hand_pose"], right_hand_pose=p["right_hand_pose"],
                        betas=p["betas"], expression=p["expression"], transl=p["transl"], return_verts=True)
            uv = project_weak_perspective(out.joints[0, sup], cam)
            loss = (c * (uv - target).abs().sum(-1)).sum() / cam[0] + ((shoulders - init) ** 2).sum()
            loss.backward()
            opt.step()
    return (time.perf_counter() - start) / frames


def batched_reference(aligned: pa.Table, keypoints: pa.Table, body_model, frames: int, iterations: int = 50,
                      lr: float = 1e-2) -> float:
    """Seconds per frame of the best simple alternative: the same refinement with the smplx package, but all
    `frames` frames in ONE batch (one mesh forward + backward per Adam step for the whole batch), after one
    untimed warm-up step. What a careful script would write; our chain is compared with it too."""
    frames = min(frames, aligned.num_rows)
    layer = body_model.smplx_layer(batch_size=frames)
    params = {k: torch.tensor(v[:frames], dtype=torch.float32) for k, v in m.table_params(aligned).items()}
    kp = schemas.column_to_numpy(keypoints, "keypoints_2d", np.float64)[:frames, list(ix.SUPERVISED_MEDIAPIPE)]
    conf = schemas.column_to_numpy(keypoints, "keypoints_conf", np.float64)[:frames, list(ix.SUPERVISED_MEDIAPIPE)]
    cam = torch.tensor(schemas.column_to_numpy(aligned, "camera_weak_perspective", np.float64)[:frames],
                       dtype=torch.float32)
    target, c = torch.tensor(np.nan_to_num(kp), dtype=torch.float32), torch.tensor(np.nan_to_num(conf),
                                                                                  dtype=torch.float32)
    sup = list(ix.SUPERVISED_SMPLX)

    def run(steps: int) -> None:
        shoulders = params["body_pose"][:, 45:51].clone().requires_grad_(True)
        init = shoulders.detach().clone()
        opt = torch.optim.Adam([shoulders], lr=lr)
        for _ in range(steps):
            opt.zero_grad()
            body_pose = torch.cat([params["body_pose"][:, :45], shoulders, params["body_pose"][:, 51:]], dim=1)
            out = layer(global_orient=params["global_orient"], body_pose=body_pose, jaw_pose=params["jaw_pose"],
                        left_hand_pose=params["left_hand_pose"], right_hand_pose=params["right_hand_pose"],
                        betas=params["betas"], expression=params["expression"], transl=params["transl"],
                        return_verts=True)
            uv = project_weak_perspective(out.joints[:, sup], cam)
            loss = ((c * (uv - target).abs().sum(-1)).sum(-1) / cam[:, 0]).sum() + ((shoulders - init) ** 2).sum()
            loss.backward()
            opt.step()

    run(1)  # warm-up
    start = time.perf_counter()
    run(iterations)
    return (time.perf_counter() - start) / frames


def perturb_shoulders(table: pa.Table, deg: float, seed: int) -> pa.Table:
    rng = np.random.default_rng(seed)
    bp = schemas.column_to_numpy(table, "body_pose", np.float64).copy()
    for j in (L_SHOULDER, R_SHOULDER):
        r = rotvec_to_rotmat(torch.from_numpy(bp[:, j - 1]))
        noise = rotvec_to_rotmat(torch.from_numpy(rng.normal(0, math.radians(deg), (len(bp), 3))))
        bp[:, j - 1] = rotmat_to_rotvec(r @ noise).numpy()
    i = table.schema.get_field_index("body_pose")
    return table.set_column(i, table.schema.field(i), schemas.numpy_to_column(bp, table.schema.field(i)))


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print only the JSON object")
    ap.add_argument("--videos", type=int, default=20)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reference-frames", type=int, default=20, help="frames of the per-frame reference (>= 20)")
    ap.add_argument("--batched-reference-frames", type=int, default=300,
                    help="frames of the batched smplx reference (one batch)")
    ap.add_argument("--mesh-stride", type=int, default=1, help="PA-MPVPE on every N-th frame (1: all)")
    ap.add_argument("--shoulder-perturbation-deg", type=float, default=15.0)
    ap.add_argument("--wrist-range-scale", type=float, default=1.0,
                    help="scale the synthetic signs' wrist flexion/deviation (2: near anatomical extremes; a stress "
                         "test where the forearm methods drift apart)")
    ap.add_argument("--model", default=None, help="SMPLX_NEUTRAL.npz or its folder (default: official, else stand-in)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="config override (repeatable), e.g. refine.joints=shoulders_elbows")
    ap.add_argument("--depth-videos", type=int, default=4, help="corpus videos of the wrist depth figures (0: off)")
    ap.add_argument("--contact-scenes", type=int, default=2, help="contact scenes per kind (0: off)")
    args = ap.parse_args(argv)
    if args.videos < 20 or args.frames < 150:
        print("note: issue 3 asks for at least 20 videos x 150 frames", file=sys.stderr)
    torch.set_num_threads(1)
    body_model = load_body_model(args.model) if args.model else load_body_model_or_standin()
    overrides = parse_sets(args.set)
    config = Config().replace(**overrides) if overrides else Config()
    threshold = config.align.broken_wrist_deg

    tables = build_shard(body_model, args.seed, args.videos, args.frames, "good", args.wrist_range_scale)
    n = tables["body"].num_rows
    ops = make_operators(config, body_model)
    out, seconds = timed_chain(ops, tables)
    us = {k: v / n * 1e6 for k, v in seconds.items()}
    ref_s = per_frame_reference(out["aligned"], tables["keypoints"], body_model, args.reference_frames)
    batched_s = batched_reference(out["aligned"], tables["keypoints"], body_model, args.batched_reference_frames)

    targets, hands = hand_targets(tables, body_model)
    gt = tables["gt"]
    gt_joints = m.posed_joints(m.table_params(gt), body_model)
    seq = m.sequence_ids(out["smoothed"].column("video_id").to_numpy(zero_copy_only=False),
                         out["smoothed"].column("segment_id").to_numpy())
    joints_refined = m.posed_joints(m.table_params(out["refined"]), body_model)
    joints_smoothed = m.posed_joints(m.table_params(out["smoothed"]), body_model)
    fps = m.fps_of(gt)
    jit_refined = m.jitter(joints_refined, seq, fps)
    jit_smoothed = m.jitter(joints_smoothed, seq, fps)
    smoothed_targets = ac.wrist_glob_rotmats(
        torch.from_numpy(schemas.column_to_numpy(out["smoothed"], "global_orient", np.float64)),
        torch.from_numpy(schemas.column_to_numpy(out["smoothed"], "body_pose", np.float64)))
    use = uses_hand(out["smoothed"])
    moved = geodesic_distance(smoothed_targets, targets).numpy()[use]
    final_twist = np.stack([out["smoothed"].column(f"{s}_wrist_twist_rad").to_numpy() for s in SIDES], 1)

    rows = np.arange(0, n, args.mesh_stride)
    gt_vertices = m.posed_vertices(m.table_params(gt, rows), body_model)
    gt_pelvis = gt_joints[rows, 0]
    coord = schemas.build_table("aligned", al.align_tables(
        tables["body"], tables["hands"], body_model, method=config.align.forearm,
        twist_limit_rad=math.radians(config.align.forearm_twist_limit_deg), max_gap_s=config.hand.max_gap_s,
        blend_s=config.hand.fallback_blend_s, align_forearm=False))
    ablation = {name: region_errors(t, gt_vertices, body_model, rows, gt_pelvis) for name, t in (
        ("body_only", body_as_table(tables)), ("coord_conversion", coord), ("geometric_alignment", out["aligned"]),
        ("refinement", out["refined"]), ("full", out["smoothed"]),
        ("diagnostic_elbow_solve_only_eq4", elbow_solve_only(coord, targets)))}

    perturbed = perturb_shoulders(out["aligned"], args.shoulder_perturbation_deg, args.seed)
    perturbed_refined = ops["refine"]({"aligned": perturbed, "keypoints": tables["keypoints"],
                                       "hands": tables["hands"]})
    refinement = {
        "arm_joint_error_mm_aligned": arm_error_mm(out["aligned"], gt_joints, body_model),
        "arm_joint_error_mm_refined": arm_error_mm(out["refined"], gt_joints, body_model),
        "arm_joint_error_mm_smoothed": arm_error_mm(out["smoothed"], gt_joints, body_model),
        "perturbation_deg": args.shoulder_perturbation_deg,
        "arm_joint_error_mm_perturbed": arm_error_mm(perturbed, gt_joints, body_model),
        "arm_joint_error_mm_perturbed_refined": arm_error_mm(perturbed_refined, gt_joints, body_model),
        "reproj_error_px_initial": float(np.nanmean(out["refined"].column("reproj_error_initial_px").to_numpy(
            zero_copy_only=False).astype(float))),
        "reproj_error_px_refined": float(np.nanmean(out["refined"].column("reproj_error_px").to_numpy(
            zero_copy_only=False).astype(float))),
    }

    # Both forearm methods through the whole chain on the same shard, against the ground truth's own split.
    gt_angles = wrist_angles_deg(gt, body_model)
    methods: dict[str, Any] = {"ground_truth": {"wrist_swing_deg": distribution(gt_angles["wrist_swing"]),
                                                "wrist_twist_deg": distribution(gt_angles["wrist_twist"]),
                                                "elbow_twist_deg": distribution(gt_angles["elbow_twist"])}}
    for method in al.FOREARM_METHODS:
        chain = out if method == config.align.forearm else run_chain(
            make_operators(config.replace(align={"forearm": method}), body_model), tables)
        methods[method] = method_figures(chain, gt_angles, gt_joints, gt_vertices, gt_pelvis, body_model, rows,
                                         threshold, targets)
    # Frames where the forearm twist limit cut the hand estimator's turn (align with and without the limit).
    unlimited = make_operators(config.replace(align={"forearm_twist_limit_deg": 180.0}), body_model)["align"](
        {"body": tables["body"], "hands": tables["hands"]})
    differs = np.abs(schemas.column_to_numpy(unlimited, "body_pose", np.float64)
                     - schemas.column_to_numpy(out["aligned"], "body_pose", np.float64)).max(axis=(1, 2)) > 1e-6
    limited = np.stack([differs, differs], 1) & uses_hand(out["aligned"])
    methods["twist_limited_rate"] = float(limited.any(1).mean())
    # What the limit does to the hands where it cuts (palm flips of the synthetic hand estimator), after align.
    methods["twist_limit_after_align"] = {
        f"{config.align.forearm_twist_limit_deg:g}_deg": {k: v for k, v in ablation["geometric_alignment"].items()
                                                          if k.startswith("cam_")},
        "off_180_deg": {k: v for k, v in region_errors(unlimited, gt_vertices, body_model, rows, gt_pelvis).items()
                        if k.startswith("cam_")}}

    modularity = {}
    for quality in ("good", "poor"):
        tq = tables if quality == "good" else build_shard(body_model, args.seed, args.videos, args.frames, quality,
                                                          args.wrist_range_scale)
        chain = out if quality == "good" else run_chain(ops, tq)
        modularity[quality] = region_errors(chain["smoothed"], gt_vertices, body_model, rows, gt_pelvis)
    modularity["hand_difference_mm"] = max(
        abs(modularity["good"][k] - modularity["poor"][k]) for k in ("pa_mpvpe_lhand_mm", "pa_mpvpe_rhand_mm"))
    # Where body quality can leak into the hands: their vertices in the camera frame after pelvis alignment.
    modularity["hand_difference_cam_mm"] = max(
        abs(modularity["good"][k] - modularity["poor"][k]) for k in ("cam_mpvpe_lhand_mm", "cam_mpvpe_rhand_mm"))
    modularity["body_difference_mm"] = abs(modularity["good"]["pa_mpvpe_body_mm"]
                                           - modularity["poor"]["pa_mpvpe_body_mm"])

    ours_us = us["align"] + us["refine"] + us["smooth"]
    report = {
        "videos": args.videos, "frames_per_video": args.frames, "frames": n, "threads": torch.get_num_threads(),
        "config_overrides": overrides,
        "body_model": body_model.identity,
        "align_us_per_frame": us["align"], "refine_us_per_frame": us["refine"], "smooth_us_per_frame": us["smooth"],
        "chain_us_per_frame": ours_us,
        "per_frame_reference_us_per_frame": ref_s * 1e6, "per_frame_reference_frames": args.reference_frames,
        "speedup_vs_per_frame_reference": ref_s * 1e6 / ours_us,
        "batched_smplx_reference_us_per_frame": batched_s * 1e6,
        "batched_smplx_reference_frames": args.batched_reference_frames,
        "speedup_vs_batched_smplx_reference": batched_s * 1e6 / ours_us,
        # Over the frames the forearm twist limit did not cut (see align_methods.twist_limited_rate).
        "wrist_rotation_error_max_rad": max(wrist_error_max(out["aligned"], targets, ~limited),
                                            wrist_error_max(out["refined"], targets, ~limited)),
        "wrist_rotation_after_smooth": {
            "max_rad_vs_smoothed_target": float(
                geodesic_distance(ac.wrist_glob_rotmats(
                    torch.from_numpy(schemas.column_to_numpy(out["smoothed"], "global_orient", np.float64)),
                    torch.from_numpy(schemas.column_to_numpy(out["smoothed"], "body_pose", np.float64))),
                    smoothed_targets).max()),
            "mean_rad_vs_raw_hand_estimate": float(moved.mean()) if moved.size else math.nan},
        "broken_wrist_rate_naive": naive_broken_rate(tables, body_model, targets, hands, threshold),
        "broken_wrist_rate_aligned": m.broken_wrist_rate(final_twist, use, threshold),
        "jitter_mm_per_frame3": {"refined": jit_refined["mm_per_frame3"], "smoothed": jit_smoothed["mm_per_frame3"],
                                 "ground_truth": m.jitter(gt_joints, seq, fps)["mm_per_frame3"]},
        "jitter_m_per_s3": {"refined": jit_refined["m_per_s3"], "smoothed": jit_smoothed["m_per_s3"]},
        "jitter_reduction": 1.0 - jit_smoothed["mm_per_frame3"] / jit_refined["mm_per_frame3"],
        "refined_arm_noise_deg": arm_noise_figures(out["refined"], config.smooth.body_reference_noise_deg),
        "mpjpe_mm_unsmoothed": float(m.mpjpe_mm(joints_refined, gt_joints).mean()),
        "mpjpe_mm_smoothed": float(m.mpjpe_mm(joints_smoothed, gt_joints).mean()),
        "pa_mpjpe_mm_smoothed": float(m.pa_mpjpe_mm(joints_smoothed, gt_joints).mean()),
        "rte_paper_mm_per_frame": {"refined": m.rte_paper_mm_per_frame(m.wrists_of(joints_refined), seq),
                                   "smoothed": m.rte_paper_mm_per_frame(m.wrists_of(joints_smoothed), seq),
                                   "ground_truth": m.rte_paper_mm_per_frame(m.wrists_of(gt_joints), seq)},
        "ablation": ablation,
        "refinement": refinement,
        "align_methods": methods,
        "modularity": modularity,
        "mesh_stride": args.mesh_stride, "wrist_range_scale": args.wrist_range_scale,
        "depth_and_contact": {
            "wrist_depth_error_mm": depth_figures(body_model, ops, args.seed + 1000, args.depth_videos, args.frames)
            if args.depth_videos > 0 else None,
            "contact": contact_figures(body_model, ops, args.seed, args.contact_scenes)
            if args.contact_scenes > 0 else None,
            "contact_selfie_distance": contact_figures(body_model, ops, args.seed, args.contact_scenes,
                                                       SELFIE_SIGNER_DEPTH_M)
            if args.contact_scenes > 0 else None},
    }
    floors = {
        "chain_us_per_frame<=1000": ours_us <= 1000,
        "speedup>=100": report["speedup_vs_per_frame_reference"] >= 100,
        "wrist_error<1e-5": report["wrist_rotation_error_max_rad"] < 1e-5,
        "broken_aligned==0_where_naive>0": report["broken_wrist_rate_naive"] > 0
        and report["broken_wrist_rate_aligned"] == 0,
        "jitter_reduction>=0.8": report["jitter_reduction"] >= 0.8,
        "mpjpe_smoothed<=unsmoothed": report["mpjpe_mm_smoothed"] <= report["mpjpe_mm_unsmoothed"],
        "hand_pa_mpvpe_falls_with_conversion": all(
            ablation["coord_conversion"][k] < ablation["body_only"][k] for k in ("pa_mpvpe_lhand_mm", "pa_mpvpe_rhand_mm")),
        "refinement_lowers_arm_error_under_perturbation":
            refinement["arm_joint_error_mm_perturbed_refined"] < refinement["arm_joint_error_mm_perturbed"],
        "modularity_hands_within_0.2mm": modularity["hand_difference_mm"] <= 0.2,
        "modularity_body_differs": modularity["body_difference_mm"] > 0.2,
    }
    report["floors"] = floors
    report["floors_met"] = all(floors.values())
    if args.json:
        print(json.dumps(report, indent=2, sort_keys=True))
    else:
        for k, v in report.items():
            print(f"{k}: {v}")
    return report


if __name__ == "__main__":
    main()
