"""The per-video quality figures of a release (quality/video_quality.parquet, schemas/video_quality.py).

Detection and hand-source counts, the frame rate and its irregular steps, reprojection error, jitter, broken
wrists, the face's found and fit rates, and per side the avatar's image agreement with the run's own 2D detections
(operators/image_agreement.py) and its surface contact where the detections show a hand on the face or on the other
hand (operators/contact_metrics.py), read from the run's keypoints, hands, detections (and faces) stage tables.
"""
from __future__ import annotations

import logging
from typing import Any, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from tamaththul3d import schemas
from tamaththul3d.kinematics.skeleton import LEFT_HAND_JOINTS, NUM_BODY_JOINTS, RIGHT_HAND_JOINTS
from tamaththul3d.schemas import video_quality as quality_schema

log = logging.getLogger(__name__)


def video_runs(table: pa.Table) -> list[tuple[str, int, int]]:
    """(video_id, first row, row count) of each contiguous run of rows (schemas.check_frame_keys holds)."""
    if table.num_rows == 0:
        return []
    vids = table.column("video_id").to_numpy(zero_copy_only=False)
    starts = np.flatnonzero(np.r_[True, vids[1:] != vids[:-1]])
    ends = np.r_[starts[1:], len(vids)]
    return [(str(vids[s]), int(s), int(e - s)) for s, e in zip(starts, ends)]


def third_difference_jitter_mm(joints: np.ndarray, segment_id: np.ndarray) -> float | None:
    """Mean |x[t+3] - 3x[t+2] + 3x[t+1] - x[t]| over joints and windows inside one segment, mm/frame^3.

    joints: (T, J, 3) metres; segment_id: (T,) int, windows that cross a segment boundary (a cut) are left out.
    None when no window fits (fewer than 4 frames in every segment).
    """
    if len(joints) < 4:
        return None
    d3 = joints[3:] - 3 * joints[2:-1] + 3 * joints[1:-2] - joints[:-3]
    same = segment_id[3:] == segment_id[:-3]  # segments are contiguous, so equal ends mean one segment
    if not same.any():
        return None
    return float(np.linalg.norm(d3[same], axis=-1).mean() * 1000.0)


def video_quality_row(video: pa.Table, joints: np.ndarray, broken_wrist_rad: float,
                      image_agreement: Mapping[str, float | None] | None = None) -> dict[str, Any]:
    """One row of the video_quality table from a video's release rows and its joints (T, 55, 3) metres.

    image_agreement: `operators.image_agreement.quality_columns` and `operators.contact_metrics.
    contact_quality_columns` of the video (`video_image_agreement`; None: those fields are null and the contact
    counts 0, e.g. when the run's keypoints / hand / detect stages are not there).
    """
    t = video.num_rows
    seg = video.column("segment_id").to_numpy()
    reproj = pc.mean(video.column("reproj_error_px")).as_py()
    twist_l = np.abs(video.column("left_wrist_twist_rad").to_numpy())
    twist_r = np.abs(video.column("right_wrist_twist_rad").to_numpy())
    body_joints = list(range(NUM_BODY_JOINTS + 1))
    hand_joints = list(LEFT_HAND_JOINTS + RIGHT_HAND_JOINTS)

    def count(side: str, source: str) -> int:
        return int(pc.sum(pc.equal(video.column(f"{side}_hand_source"), source)).as_py() or 0)

    return {
        "video_id": video.column("video_id")[0].as_py(),
        "frames": t,
        "body_detection_rate": float(pc.mean(video.column("body_valid").cast(pa.float32())).as_py()),
        "left_hand_detection_rate": count("left", "hand_estimator") / t,
        "right_hand_detection_rate": count("right", "hand_estimator") / t,
        "left_fallback_frames": count("left", "body_fallback"),
        "right_fallback_frames": count("right", "body_fallback"),
        "left_interpolated_frames": count("left", "interpolated"),
        "right_interpolated_frames": count("right", "interpolated"),
        **frame_timing(video.column("timestamp_s").to_numpy()),
        "reproj_error_px": None if reproj is None else float(reproj),
        "jitter_body_mm_per_frame3": third_difference_jitter_mm(joints[:, body_joints], seg),
        "jitter_hands_mm_per_frame3": third_difference_jitter_mm(joints[:, hand_joints], seg),
        "broken_wrist_frames": int(np.count_nonzero((twist_l > broken_wrist_rad) | (twist_r > broken_wrist_rad))),
        **face_quality(video),
        **{name: None if image_agreement is None or image_agreement.get(name) is None else float(image_agreement[name])
           for name in IMAGE_AGREEMENT_FIELDS + CONTACT_FIELDS if name not in _CONTACT_COUNTS},
        **{name: int((image_agreement or {}).get(name) or 0) for name in _CONTACT_COUNTS},
    }


def frame_timing(timestamps_s: np.ndarray) -> dict[str, Any]:
    """frame_rate_fps and irregular_frame_steps of one video's timestamps (T,) s (schemas/video_quality.py)."""
    from tamaththul3d.operators.fit.temporal import STEP_ROUNDING_S

    t = np.asarray(timestamps_s, np.float64)
    steps = np.diff(t)
    steps = steps[np.isfinite(steps) & (steps > 0)]
    if not steps.size:
        return {"frame_rate_fps": None, "irregular_frame_steps": 0}
    median = float(np.median(steps))
    return {"frame_rate_fps": 1.0 / median,
            "irregular_frame_steps": int(np.count_nonzero(np.abs(steps - median) > STEP_ROUNDING_S))}


def face_quality(video: pa.Table) -> dict[str, Any]:
    """Face figures of the video_quality row: face found and fitted rates, mean fit error (face box units)."""
    t = video.num_rows
    source = np.asarray(video.column("face_source").to_pylist())
    err = video.column("face_fit_error").to_numpy(zero_copy_only=False).astype(np.float64)
    valid = video.column("face_valid").to_numpy(zero_copy_only=False).astype(bool)
    found = np.isin(source, ("face_operator", "poor_fit"))
    fitted = valid & (source == "face_operator")
    return {"face_found_rate": float(found.mean()) if t else 0.0,
            "face_fit_rate": float(fitted.mean()) if t else 0.0,
            "face_fit_error": float(err[fitted & np.isfinite(err)].mean()) if (fitted & np.isfinite(err)).any()
            else None}


#: The video_quality fields computed by operators.image_agreement.quality_columns.
IMAGE_AGREEMENT_FIELDS = tuple(f.name for f in quality_schema.SCHEMA if "_image_error_" in f.name
                               or "_articulation_error_" in f.name)
#: The video_quality fields computed by operators.contact_metrics.contact_quality_columns.
CONTACT_FIELDS = tuple(f.name for f in quality_schema.SCHEMA if f.metadata and b"contact_metrics.py" in
                       f.metadata.get(b"convention", b""))
#: Contact counts are 0, not null, where the evidence is missing (the schema's count fields are not nullable).
_CONTACT_COUNTS = tuple(name for name in CONTACT_FIELDS if name.endswith("_frames"))


#: The run's stage tables whose 2D detections the image agreement is measured against.
EVIDENCE_TABLES = ("keypoints", "hands", "detections")
#: Read where the run has it: the face region of the contact evidence (else the pose face keypoints).
OPTIONAL_EVIDENCE_TABLES = ("faces",)


def evidence_tables(rd: Any, shard: str) -> dict[str, tuple[pa.Table, dict[str, tuple[int, int]]]] | None:
    """The shard's keypoints / hands / detections (and, where there, faces) tables with their per-video row runs,
    or None (with a warning) when a required one is missing: the quality table then has null image-agreement and
    contact fields."""
    out = {}
    for table_name in EVIDENCE_TABLES + OPTIONAL_EVIDENCE_TABLES:
        try:
            table = schemas.validate(rd.read_stage(table_name, shard), table_name)
        except Exception as error:  # a run without the stage (or an unreadable one) still exports
            if table_name in OPTIONAL_EVIDENCE_TABLES:
                log.info("shard %s: stage %s not readable (%s); the face region comes from the pose keypoints",
                         shard, table_name, error)
                continue
            log.warning("shard %s: stage %s not readable (%s); image-agreement figures left null", shard,
                        table_name, error)
            return None
        out[table_name] = (table, {v: (s, n) for v, s, n in video_runs(table)})
    return out


def video_image_agreement(evidence: Mapping[str, Any] | None, video_id: str, video: pa.Table, joints: np.ndarray,
                           body_model: Any, camera: str = "weak_perspective") -> dict[str, float | None] | None:
    """The video's image-agreement and surface-contact fields of the video_quality row, from the shard's evidence
    tables (`evidence_tables`); None where a required one does not hold the video's frames."""
    from tamaththul3d.operators import image_agreement as ia

    if evidence is None:
        return None
    from tamaththul3d.operators import contact_metrics as cm

    parts = {}
    for name, (table, runs) in evidence.items():
        if runs.get(video_id, (0, -1))[1] != video.num_rows:
            if name in OPTIONAL_EVIDENCE_TABLES:
                continue
            log.warning("video %s: the %s stage does not hold its %d frames; image agreement left null", video_id,
                        name, video.num_rows)
            return None
        start, count = runs[video_id]
        parts[name] = table.slice(start, count)
    agreement = ia.image_agreement(video, parts["keypoints"], parts["hands"], parts["detections"], body_model,
                                   joints=joints, camera=camera)
    contact = cm.surface_contact(video, parts["hands"], parts["keypoints"], parts.get("faces"), body_model)
    return {**ia.quality_columns(agreement), **cm.contact_quality_columns(contact)}
