"""Surface contact of the avatar: how far each hand's mesh is from the head and from the other hand where the 2D
evidence shows them touching, and how deep a hand goes into the head, torso or other hand.

For any stage table that carries SMPL-X parameters (body, aligned, refined, smoothed, release), per frame and hand
(the subject's left, right):
- 2D contact evidence: `face_contact` where a fingertip landmark of the hand estimator (`TIP_LANDMARKS`, frames
  where the hand was found) lies inside the face region, the convex hull of the faces table's 478 Face Mesh points,
  or, on frames without a face there, of MediaPipe Pose's face keypoints (`POSE_FACE_LANDMARKS`, confidence >=
  `image_agreement.MIN_KEYPOINT_CONF`; these do not reach the chin, so the region is smaller), grown by one
  finger radius (`FINGER_RADIUS_HAND_SIZES`); `hand_contact` where a fingertip of this hand lies inside the convex
  hull of the other hand's 21 landmarks grown by two finger radii;
- 3D: the full mesh (`BodyModel.mesh_forward`, camera frame, transl applied) and, per hand vertex, its signed
  distance to the head, torso and other hand surfaces (`kinematics.surface.signed_distances`; parts from
  `kinematics.surface.part_vertex_ids`). `head_gap_mm`: the smallest over the hand's vertices of the distance to
  the head (negative where the hand is inside it); `hand_gap_mm` the same to the other hand; `penetration_mm`:
  the deepest hand vertex inside any of the three parts (0 where none is inside).
Frames: every `frame_stride`-th frame of the table (the full mesh and the distances are the costly part); the other
frames are NaN / False.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa
import torch

from tamaththul3d import schemas
from tamaththul3d.kinematics.surface import part_vertex_ids, signed_distances, vertex_normals

from .fit.indices import HAND_SIZE_LANDMARKS, SIDES, TIPS_FROM_MEDIAPIPE
from .image_agreement import MIN_KEYPOINT_CONF

#: Hand landmarks (MediaPipe order) whose presence in a region counts as contact in 2D: the five fingertips.
TIP_LANDMARKS = tuple(sorted(TIPS_FROM_MEDIAPIPE))
#: A finger's radius in hand sizes (the 2D wrist -> middle-knuckle length): about 9 mm over about 100 mm in
#: adult hand anthropometry, not measured on any clip. A fingertip landmark is a finger's centre, so a fingertip
#: touching the face lies about one radius outside the face's surface points, one touching the other hand about
#: two radii outside that hand's landmarks (centres too): the regions are grown by so much.
FINGER_RADIUS_HAND_SIZES = 0.09
#: MediaPipe Pose face keypoints: nose, eyes (inner, centre, outer), ears, mouth corners.
POSE_FACE_LANDMARKS = tuple(range(11))
#: SMPL-X parameter columns the mesh forward reads (eye poses where the table has them).
MESH_COLUMNS = ("global_orient", "body_pose", "jaw_pose", "leye_pose", "reye_pose", "left_hand_pose",
                "right_hand_pose", "betas", "expression", "transl")


@dataclass
class Contact:
    """Per-frame surface contact of one table (N frames); NaN / False on frames not judged.

    face_contact, hand_contact: (N, 2) bool, (left, right) hand; head_gap_mm, hand_gap_mm, penetration_mm: (N, 2)
    mm (module docstring); judged: (N,) bool, the frames whose mesh was computed.
    """
    face_contact: np.ndarray
    hand_contact: np.ndarray
    head_gap_mm: np.ndarray
    hand_gap_mm: np.ndarray
    penetration_mm: np.ndarray
    judged: np.ndarray


def face_region_points(keypoints: pa.Table, faces: pa.Table | None) -> np.ndarray:
    """(N, R, 2) px: the points whose convex hull is each frame's face region (module docstring), NaN where none.

    R = 478 (Face Mesh) when a faces table is given, else 11; frames without a detected face take the pose face
    keypoints (the rest of the row NaN)."""
    kp = schemas.column_to_numpy(keypoints, "keypoints_2d", np.float64)[:, list(POSE_FACE_LANDMARKS)]
    conf = schemas.column_to_numpy(keypoints, "keypoints_conf", np.float64)[:, list(POSE_FACE_LANDMARKS)]
    pose = np.where((conf >= MIN_KEYPOINT_CONF)[..., None], kp, np.nan)
    if faces is None:
        return pose
    mesh = schemas.column_to_numpy(faces, "face_landmarks_2d", np.float64)
    found = faces.column("face_detected").to_numpy(zero_copy_only=False).astype(bool)
    found &= np.isfinite(mesh).all(-1).sum(-1) >= 3
    padded = np.full_like(mesh, np.nan)
    padded[:, :pose.shape[1]] = pose
    return np.where(found[:, None, None], mesh, padded)


def contact_evidence(hands: pa.Table, keypoints: pa.Table, faces: pa.Table | None) -> tuple[np.ndarray, np.ndarray]:
    """(face_contact (N, 2), hand_contact (N, 2)) bool: the 2D contact evidence of each hand (module docstring)."""
    from tamaththul3d.kinematics.surface import in_convex_region

    face = face_region_points(keypoints, faces)
    lm = {s: schemas.column_to_numpy(hands, f"{s}_keypoints_2d", np.float64) for s in SIDES}
    found = {s: hands.column(f"{s}_present").to_numpy(zero_copy_only=False).astype(bool) for s in SIDES}
    face_contact = np.zeros((hands.num_rows, 2), bool)
    hand_contact = np.zeros((hands.num_rows, 2), bool)
    for k, side in enumerate(SIDES):
        other = SIDES[1 - k]
        tips = lm[side][:, list(TIP_LANDMARKS)]
        radius = FINGER_RADIUS_HAND_SIZES * np.linalg.norm(lm[side][:, HAND_SIZE_LANDMARKS[1]]
                                                           - lm[side][:, HAND_SIZE_LANDMARKS[0]], axis=-1)
        radius = np.nan_to_num(radius)
        face_contact[:, k] = found[side] & in_convex_region(tips, face, radius).any(-1)
        other_region = np.where(found[other][:, None, None], lm[other], np.nan)
        hand_contact[:, k] = found[side] & in_convex_region(tips, other_region, 2.0 * radius).any(-1)
    return face_contact, hand_contact


def table_vertices(table: pa.Table, body_model: Any, rows: np.ndarray) -> np.ndarray:
    """(len(rows), V, 3) float64 metres, camera frame (transl applied): the full mesh of the table's rows."""
    params = {c: schemas.column_to_numpy(table, c, np.float64).reshape(table.num_rows, -1)[rows]
              for c in MESH_COLUMNS if c in table.schema.names}
    vertices, _ = body_model.mesh_forward(params)
    return vertices.numpy().astype(np.float64)


def surface_gaps(vertices: np.ndarray, faces: np.ndarray, parts: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per frame and hand, from posed vertices (M, V, 3) metres: {"head", "hand", "penetration"} (M, 2) metres.

    head / hand: the smallest signed distance of the hand's vertices to the head / other hand surface;
    penetration: the largest depth of a hand vertex inside the head, torso or other hand (0 where none).
    faces: (F, 3) the mesh's triangles; parts: `kinematics.surface.part_vertex_ids`. Both hands are queried
    against one tree per frame and part; the torso only on frames where a hand's bounding box meets the torso's
    (outside it no hand vertex can be inside the torso)."""
    vertices = np.asarray(vertices, np.float64)
    normals = vertex_normals(torch.from_numpy(vertices), faces).numpy()
    hand_ids = [parts[f"{side}_hand"] for side in SIDES]
    hands = vertices[:, np.concatenate(hand_ids)]                                      # (M, H_l + H_r, 3)
    split = len(hand_ids[0])

    def per_hand(d: np.ndarray) -> np.ndarray:                                        # (M, H) -> (M, 2) minima
        return np.stack([d[:, :split].min(-1), d[:, split:].min(-1)], -1)

    def to(part: str, pts: np.ndarray, rows: np.ndarray | slice = slice(None)) -> np.ndarray:
        return signed_distances(pts, vertices[rows][:, parts[part]], normals[rows][:, parts[part]])

    head = per_hand(to("head", hands))
    hand = np.stack([to("right_hand", vertices[:, hand_ids[0]]).min(-1),
                     to("left_hand", vertices[:, hand_ids[1]]).min(-1)], -1)
    torso_pts = vertices[:, parts["torso"]]
    lo, hi = torso_pts.min(1), torso_pts.max(1)                                        # (M, 3)
    near = np.zeros(len(vertices), bool)
    for ids in hand_ids:
        near |= ((vertices[:, ids].min(1) <= hi) & (vertices[:, ids].max(1) >= lo)).all(-1)
    torso = np.full_like(head, np.inf)
    rows = np.flatnonzero(near)
    if len(rows):
        torso[rows] = per_hand(to("torso", hands[rows], rows))
    penetration = np.maximum(-np.minimum(np.minimum(head, hand), torso), 0.0)
    return {"head": head, "hand": hand, "penetration": penetration}


def surface_contact(table: pa.Table, hands: pa.Table, keypoints: pa.Table, faces: pa.Table | None, body_model: Any,
                    frame_stride: int = 1, vertices: np.ndarray | None = None) -> Contact:
    """Per-frame surface contact of a stage table (module docstring). All tables hold the same frames in the same
    order; faces may be None (the pose face keypoints then make the face region). vertices: precomputed
    `table_vertices` of the judged rows (optional)."""
    if frame_stride < 1:
        raise ValueError(f"frame_stride must be a positive integer, got {frame_stride}")
    n = table.num_rows
    face_contact, hand_contact = contact_evidence(hands, keypoints, faces)
    rows = np.arange(0, n, frame_stride)
    judged = np.zeros(n, bool)
    judged[rows] = True
    nan = np.full((n, 2), np.nan)
    head, hand, pen = nan.copy(), nan.copy(), nan.copy()
    if len(rows):
        if vertices is None:
            vertices = table_vertices(table, body_model, rows)
        gaps = surface_gaps(np.asarray(vertices, np.float64), np.asarray(body_model.faces),
                            part_vertex_ids(body_model))
        head[rows], hand[rows], pen[rows] = (1000.0 * gaps[k] for k in ("head", "hand", "penetration"))
    return Contact(face_contact & judged[:, None], hand_contact & judged[:, None], head, hand, pen, judged)


def _median(values: np.ndarray) -> float | None:
    v = values[np.isfinite(values)]
    return float(np.median(v)) if v.size else None


def _percentile(values: np.ndarray, q: float) -> float | None:
    v = values[np.isfinite(values)]
    return float(np.percentile(v, q)) if v.size else None


def summarise_contact(contact: Contact, frames: np.ndarray | None = None) -> dict[str, Any]:
    """Per side: frames with 2D face / hand contact, the median hand-head and hand-hand surface distance on them
    (mm, 0 where the surfaces overlap), the median hand-head distance on the judged frames without face contact,
    and the penetration depth's 95th percentile and maximum over the judged frames (mm). frames: optional (N,) bool,
    the frames to summarise (e.g. a labelled contact span); default all."""
    sel = contact.judged if frames is None else contact.judged & np.asarray(frames, bool)
    out: dict[str, Any] = {}
    for k, side in enumerate(SIDES):
        on_face, on_hand = sel & contact.face_contact[:, k], sel & contact.hand_contact[:, k]
        off_face = sel & ~contact.face_contact[:, k]
        head = np.maximum(contact.head_gap_mm[:, k], 0.0)
        hand = np.maximum(contact.hand_gap_mm[:, k], 0.0)
        out[side] = {
            "face_contact_frames": int(on_face.sum()),
            "hand_head_distance_mm": _round(_median(head[on_face])),
            "hand_head_distance_off_face_mm": _round(_median(head[off_face])),
            "hand_contact_frames": int(on_hand.sum()),
            "hand_hand_distance_mm": _round(_median(hand[on_hand])),
            "penetration_p95_mm": _round(_percentile(contact.penetration_mm[sel, k], 95.0)),
            "penetration_max_mm": _round(_percentile(contact.penetration_mm[sel, k], 100.0)),
        }
    return out


def _round(v: float | None, digits: int = 2) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), digits)


def contact_quality_columns(contact: Contact) -> dict[str, float | int | None]:
    """The per-video, per-side contact fields of the video_quality table (schemas.video_quality)."""
    figures = summarise_contact(contact)
    out: dict[str, float | int | None] = {}
    for side in SIDES:
        f = figures[side]
        out[f"{side}_face_contact_frames"] = f["face_contact_frames"]
        out[f"{side}_hand_head_distance_mm"] = f["hand_head_distance_mm"]
        out[f"{side}_hand_head_distance_off_face_mm"] = f["hand_head_distance_off_face_mm"]
        out[f"{side}_hand_contact_frames"] = f["hand_contact_frames"]
        out[f"{side}_hand_hand_distance_mm"] = f["hand_hand_distance_mm"]
        out[f"{side}_penetration_p95_mm"] = f["penetration_p95_mm"]
        out[f"{side}_penetration_max_mm"] = f["penetration_max_mm"]
    return out
