"""Field builders shared by the table modules.

Every field carries metadata that a reader can rely on: `unit`, `frame` (coordinate frame), `convention`
(rotation representation or layout), `shape` (the logical shape of a flattened fixed-size list) and `doc`.
"""
from __future__ import annotations

import pyarrow as pa

CAMERA_FRAME = "camera (OpenCV axes: x right, y down, z forward), metres"
IMAGE_FRAME = "image pixels (origin top-left, x right, y down)"
AXIS_ANGLE = "axis-angle (rotation vector), radians"


def _meta(unit: str | None = None, frame: str = "", convention: str = "", shape: str = "",
          doc: str = "") -> dict[bytes, bytes]:
    # unit "" means a dimensionless number and is written as such, so that every value field states its unit.
    out = {b"unit": None if unit is None else (unit or "dimensionless"), b"frame": frame, b"convention": convention,
           b"shape": shape, b"doc": doc}
    return {k: v.encode() for k, v in out.items() if v}


def key_fields() -> list[pa.Field]:
    """The key of every per-frame table: one row per (video_id, frame_index), rows of a video contiguous."""
    return [
        pa.field("video_id", pa.string(), nullable=False, metadata=_meta(doc="video identifier from the manifest")),
        pa.field("frame_index", pa.int32(), nullable=False,
                 metadata=_meta(unit="frame", doc="0-based index of the decoded frame in the source video")),
        pa.field("timestamp_s", pa.float64(), nullable=False,
                 metadata=_meta(unit="s", doc="presentation time from the container")),
    ]


def vec(name: str, shape: tuple[int, ...], *, unit: str, frame: str = "", convention: str = "", doc: str = "",
        nullable: bool = False, dtype: pa.DataType = pa.float32()) -> pa.Field:
    """A fixed-size list of `prod(shape)` values, row-major, with its logical shape in the metadata."""
    size = 1
    for s in shape:
        size *= s
    return pa.field(name, pa.list_(dtype, size), nullable=nullable,
                    metadata=_meta(unit, frame, convention, ",".join(map(str, shape)), doc))


def scalar(name: str, dtype: pa.DataType, *, unit: str | None = None, doc: str = "", nullable: bool = False,
           convention: str = "") -> pa.Field:
    return pa.field(name, dtype, nullable=nullable, metadata=_meta(unit=unit, convention=convention, doc=doc))


def image_size_fields() -> list[pa.Field]:
    return [
        scalar("image_width", pa.int32(), unit="px", doc="width of the decoded (rotation-corrected) frame"),
        scalar("image_height", pa.int32(), unit="px", doc="height of the decoded (rotation-corrected) frame"),
    ]


def smplx_param_fields() -> list[pa.Field]:
    """SMPL-X parameters in the `smplx` package's own layout (flat_hand_mean=False, use_pca=False)."""
    hand_conv = (AXIS_ANGLE + "; SMPL-X convention flat_hand_mean=False: relative to hands_mean "
                 "(stored = axis_angle_flat - hands_mean); joints index1-3, middle1-3, pinky1-3, ring1-3, thumb1-3")
    return [
        vec("global_orient", (3,), unit="rad", frame="camera", convention=AXIS_ANGLE,
            doc="pelvis rotation from the SMPL-X canonical frame (y up) to the camera frame"),
        vec("body_pose", (21, 3), unit="rad", frame="parent joint", convention=AXIS_ANGLE,
            doc="local rotations of joints 1..21 (hips .. wrists)"),
        vec("left_hand_pose", (15, 3), unit="rad", frame="parent joint", convention=hand_conv),
        vec("right_hand_pose", (15, 3), unit="rad", frame="parent joint", convention=hand_conv),
        vec("jaw_pose", (3,), unit="rad", frame="parent joint", convention=AXIS_ANGLE),
        vec("betas", (10,), unit="", convention="SMPL-X shape coefficients (first 10)"),
        vec("expression", (10,), unit="", convention="SMPL-X expression coefficients (first 10)"),
        vec("transl", (3,), unit="m", frame="camera", convention="added to all joints and vertices after posing",
            doc="translation of the model in the camera frame"),
    ]


def camera_fields() -> list[pa.Field]:
    # Which of the two cameras projects is the run's `body.camera` (provenance config; operators/fit/camera.py).
    return [
        vec("camera_weak_perspective", (3,), unit="px/m, px, px", frame=IMAGE_FRAME,
            convention="(s, tx, ty): u = s*x + tx, v = s*y + ty for camera-frame points (transl applied); the "
                       "camera of runs with body.camera = weak_perspective (the paper's), and in perspective runs "
                       "the pinhole linearised at the pelvis depth (s = f / transl_z, (tx, ty) = principal point)"),
        vec("camera_focal_px", (2,), unit="px", frame=IMAGE_FRAME, nullable=True,
            convention="perspective focal (fx, fy): u = fx*x/z + cx, v = fy*y/z + cy for camera-frame points "
                       "(transl applied); the camera of runs with body.camera = perspective; null when the "
                       "estimator gives only a weak-perspective camera"),
        vec("camera_principal_px", (2,), unit="px", frame=IMAGE_FRAME, nullable=True,
            convention="perspective principal point (cx, cy)"),
    ]


#: Where a hand pose comes from. `interpolated` (schema 1.1.0): a short hole between two detections of the same
#: hand, filled by SO(3) geodesic interpolation of the finger rotations and the wrist's global rotation.
HAND_SOURCES = ("hand_estimator", "interpolated", "body_fallback", "missing")


def hand_source_fields() -> list[pa.Field]:
    return [
        scalar(f"{side}_hand_source", pa.string(), convention="|".join(HAND_SOURCES),
               doc=f"where {side}_hand_pose comes from: the hand estimator; interpolated (a hole of at most "
                   "hand.max_gap_s between two detections, SO(3) geodesic interpolation of fingers and wrist); the "
                   "body estimator's own hand (fallback; its first and last hand.fallback_blend_s blended from "
                   "the neighbouring detection); or neither (no person; rest pose)")
        for side in ("left", "right")
    ]


def quality_fields() -> list[pa.Field]:
    return [
        scalar("body_valid", pa.bool_(), doc="the body estimator found the signer in this frame"),
        scalar("body_score", pa.float32(), unit="", doc="body estimator confidence in [0, 1]"),
        scalar("left_hand_score", pa.float32(), unit="", doc="hand estimator confidence in [0, 1], 0 when missing"),
        scalar("right_hand_score", pa.float32(), unit="", doc="hand estimator confidence in [0, 1], 0 when missing"),
        scalar("left_wrist_twist_rad", pa.float32(), unit="rad",
               doc="twist of the left wrist's local rotation about the forearm axis (|x| > 45 deg is a broken wrist)"),
        scalar("right_wrist_twist_rad", pa.float32(), unit="rad", doc="as left_wrist_twist_rad, right side"),
        scalar("lower_body_observed", pa.bool_(),
               doc="hips, knees and ankles of both legs seen in the pose keypoints (visibility >= 0.5); where "
                   "false the legs are not evidence: the embedded body estimator leaves unseen leg joints at the "
                   "rest pose (zero rotations, standing), other estimators' legs are their guess unless "
                   "align.unseen_legs = \"rest\" sets them to the rest pose"),
    ]
