"""Contact from 2D overlap and 3D depth: is a hand on the face, on the other hand, on the body, or on none?

Per frame and hand, vectorised over any batch shape (numpy, float64):
1. 2D evidence: a finger landmark ("tip" below: a fingertip, or a knuckle a sign touches with) lies on a surface's
   image region: inside the face's outline (MediaPipe Face
   Mesh's face oval) or within `radius_px` of it; within `radius_px` of a bone of the other hand's 2D skeleton;
   inside the torso's quadrilateral of the pose keypoints (shoulders, hips) or within `radius_px` of it;
2. depth evidence: the fingertip's depth (from the hand's perspective fit, `operators.hand_depth`) against the
   surface's depth at the fingertip's pixel (interpolated from the surface's fitted 3D points nearest in the
   image), gap = tip - surface (m; < 0: the tip is nearer the camera). The tip TOUCHES where
   gap >= -(z_score * gap_std + slack): the depths agree within their uncertainty (gap_std combines both ray
   standard deviations), with `slack` the distance between a touching fingertip's landmark (the finger's axis)
   and the surface. A gap beyond that on the near side means the hand is clearly in front: no contact (a hand
   in front of the face in selfie video stays in front). A tip estimated BEHIND a surface it is seen over still
   counts as touching: it is visible there, so it cannot be behind it; the depth overshoots. Where the margin
   exceeds `resolved_gap_m` (a small hand far from the camera: its depth cannot tell a touch from a hand that far
   in front), contact is not decided: none.
3. class: the first of face, hand, body that some touching fingertip supports (a sign's location on the face is
   the linguistically informative one), else none;
4. a touch held (`held_touches`): a frame between two frames of one video that touch the face (or both the other
   hand), on which and on every frame between them the fingers stay on a surface in the image, touches it too:
   the depth test, taken frame by frame at its 95 % margin, misses some frames of one held touch, and a hand does
   not leave a face and come back without its fingers leaving the face's outline. Touches of the body are not
   held: the torso's outline covers the signing space in front of the chest, where the hands are for most signs,
   so fingers inside it in the image say little about where they are in depth.
"""
from __future__ import annotations

import numpy as np

from tamaththul3d.schemas.hand_depth import CONTACT_CLASSES  # noqa: F401  (re-exported) the classes, in precedence

from .fit.temporal import flagged_runs

#: Codes: indices into CONTACT_CLASSES.
NONE, FACE, HAND, BODY = (CONTACT_CLASSES.index(c) for c in ("none", "face", "hand", "body"))

#: MediaPipe Face Mesh's face oval (its FACEMESH_FACE_OVAL connections walked in order): the face's outline.
FACE_OVAL = (10, 338, 297, 332, 284, 251, 389, 356, 454, 323, 361, 288, 397, 365, 379, 378, 400, 377, 152, 148, 176,
             149, 150, 136, 172, 58, 132, 93, 234, 127, 162, 21, 54, 103, 67, 109)
#: MediaPipe Pose landmarks of the torso's outline: left shoulder, right shoulder, right hip, left hip.
TORSO_OUTLINE = (11, 12, 24, 23)
#: MediaPipe hand landmarks around the palm: wrist, thumb CMC, index / middle / ring / pinky knuckles.
PALM_OUTLINE = (0, 1, 5, 9, 13, 17)
#: The hand's 20 bones in MediaPipe order (parent, child).
HAND_BONES = ((0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (0, 9), (9, 10), (10, 11), (11, 12),
              (0, 13), (13, 14), (14, 15), (15, 16), (0, 17), (17, 18), (18, 19), (19, 20))


def points_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(..., Q) bool: points (..., Q, 2) inside a closed polygon (..., P, 2) (crossing number; NaN: outside)."""
    a = polygon[..., None, :, :]                                     # (..., 1, P, 2)
    b = np.roll(polygon, -1, axis=-2)[..., None, :, :]
    p = points[..., :, None, :]                                      # (..., Q, 1, 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        straddles = (a[..., 1] > p[..., 1]) != (b[..., 1] > p[..., 1])
        x_cross = a[..., 0] + (p[..., 1] - a[..., 1]) * (b[..., 0] - a[..., 0]) / (b[..., 1] - a[..., 1])
        crossings = (straddles & (p[..., 0] < x_cross)).sum(-1)
    return (crossings % 2 == 1) & np.isfinite(points).all(-1)


def segment_distances(points: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances (..., Q, S) from points (..., Q, D) to segments (..., S, D) from `starts` to `ends`, and the
    position (..., Q, S) in [0, 1] of the nearest point along each segment."""
    d = ends - starts                                                # (..., S, D)
    rel = points[..., :, None, :] - starts[..., None, :, :]          # (..., Q, S, D)
    length2 = (d * d).sum(-1)[..., None, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.clip((rel * d[..., None, :, :]).sum(-1) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
    nearest = starts[..., None, :, :] + s[..., None] * d[..., None, :, :]
    return np.linalg.norm(points[..., :, None, :] - nearest, axis=-1), s


def polygon_overlap(points: np.ndarray, polygon: np.ndarray, radius_px: np.ndarray) -> np.ndarray:
    """(..., Q) bool: points (..., Q, 2) inside the polygon (..., P, 2) or within radius_px (...,) of its outline."""
    dist, _ = segment_distances(points, polygon, np.roll(polygon, -1, axis=-2))
    with np.errstate(invalid="ignore"):
        near = np.nanmin(np.where(np.isfinite(dist), dist, np.inf), axis=-1) <= radius_px[..., None]
    return (points_in_polygon(points, polygon) | near) & np.isfinite(points).all(-1)


def hand_overlap(points: np.ndarray, hand_landmarks: np.ndarray, radius_px: np.ndarray) -> np.ndarray:
    """(..., Q) bool: points (..., Q, 2) on a hand seen at landmarks (..., 21, 2) px: inside its palm outline or
    within radius_px (...,) of one of its bones."""
    bones = np.asarray(HAND_BONES)
    dist, _ = segment_distances(points, hand_landmarks[..., bones[:, 0], :], hand_landmarks[..., bones[:, 1], :])
    with np.errstate(invalid="ignore"):
        near = np.nanmin(np.where(np.isfinite(dist), dist, np.inf), axis=-1) <= radius_px[..., None]
    palm = points_in_polygon(points, hand_landmarks[..., list(PALM_OUTLINE), :])
    return (near | palm) & np.isfinite(points).all(-1)


def surface_depth_at(pixels: np.ndarray, surface_pixels: np.ndarray, surface_depth: np.ndarray,
                     surface_std: np.ndarray, neighbours: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """The depth (..., Q) m of a surface at image points (..., Q, 2) px, and its standard deviation (..., Q) m.

    The surface is a set of fitted 3D points: their pixels (..., S, 2), depths (..., S) and ray standard deviations
    (..., S) (NaN: absent). The depth at a pixel is the inverse-square-distance weighted mean of the `neighbours`
    surface points nearest in the image; its standard deviation the same mean of theirs (the points share one pose
    fit, so their errors are correlated: no averaging down)."""
    # Squared image distances (..., Q, S), from the two coordinates apart (no (..., Q, S, 2) intermediate); the
    # nearest are the same as by distance, whose square root is taken for the k chosen only.
    dist2 = ((pixels[..., :, None, 0] - surface_pixels[..., None, :, 0]) ** 2
             + (pixels[..., :, None, 1] - surface_pixels[..., None, :, 1]) ** 2)
    ok = np.isfinite(dist2) & (np.isfinite(surface_depth) & np.isfinite(surface_std))[..., None, :]
    dist2 = np.where(ok, dist2, np.inf)
    k = min(neighbours, dist2.shape[-1])
    idx = np.argpartition(dist2, k - 1, axis=-1)[..., :k]   # the k nearest, in any order (a weighted mean)
    near = np.sqrt(np.take_along_axis(dist2, idx, -1))
    w = np.where(np.isfinite(near), 1.0 / np.maximum(near, 1e-3) ** 2, 0.0)
    total = w.sum(-1)

    def gather(values: np.ndarray) -> np.ndarray:
        full = np.broadcast_to(values[..., None, :], dist2.shape)
        with np.errstate(invalid="ignore"):
            return (w * np.nan_to_num(np.take_along_axis(full, idx, -1))).sum(-1) / np.where(total > 0, total, np.nan)

    return gather(surface_depth), gather(surface_std)


def touching(gap_m: np.ndarray, gap_std_m: np.ndarray, slack_m: float, z_score: float,
             resolved_gap_m: float = np.inf) -> np.ndarray:
    """(...) bool: a tip seen over a surface touches it where its depth is not clearly nearer (module docstring).

    The margin z_score * gap_std + slack must stay within `resolved_gap_m`, the nearest distance in front of a
    surface at which a hand must not be called touching: where the depths are too uncertain to tell that apart,
    contact is not decided (False). NaN gaps (no depth) never touch."""
    margin = z_score * gap_std_m + slack_m
    with np.errstate(invalid="ignore"):
        return np.isfinite(gap_m) & (gap_m >= -margin) & (margin <= resolved_gap_m)


def contact_class(face: np.ndarray, hand: np.ndarray, body: np.ndarray) -> np.ndarray:
    """(...) int8 codes into CONTACT_CLASSES from per-surface touch flags (...) bool, in order of precedence."""
    return np.where(face, FACE, np.where(hand, HAND, np.where(body, BODY, NONE))).astype(np.int8)


def nearest_gap(overlap: np.ndarray, gap_m: np.ndarray, gap_std_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Of the fingertips (..., Q) that overlap a surface in 2D, the gap (..., ) m and its std of the one whose
    gap is nearest 0 in standard deviations (the tip most likely touching); NaN where no tip overlaps."""
    with np.errstate(invalid="ignore", divide="ignore"):
        score = np.where(overlap & np.isfinite(gap_m), np.abs(gap_m) / np.maximum(gap_std_m, 1e-9), np.inf)
    best = np.argmin(score, axis=-1)[..., None]
    found = np.isfinite(np.take_along_axis(score, best, -1))[..., 0]
    gap = np.where(found, np.take_along_axis(gap_m, best, -1)[..., 0], np.nan)
    std = np.where(found, np.take_along_axis(gap_std_m, best, -1)[..., 0], np.nan)
    return gap, std


#: The contact classes a touch is held through missed frames in (`held_touches`, module docstring).
HELD_CLASSES = (FACE, HAND)


def held_touches(codes: np.ndarray, shown: np.ndarray, video: np.ndarray) -> np.ndarray:
    """(N,) int8: `codes` (N,) with each frame between two frames touching with one of HELD_CLASSES set to that class,
    where that frame and every frame between them are `shown` (N,) bool (a finger on a surface in the image) and
    no other touch lies between them; frames of one `video` (N,) (any labels) in frame order (module docstring)."""
    codes = np.asarray(codes, np.int8)
    n = len(codes)
    if n == 0:
        return codes.copy()
    shown = np.asarray(shown, bool) | (codes != NONE)
    run = flagged_runs(shown, video)                 # touches are held within a run of shown frames only
    frame = np.arange(n)
    touch = codes != NONE
    before = np.maximum.accumulate(np.where(touch, frame, -1))                          # last touch at or before
    after = np.minimum.accumulate(np.where(touch, frame, n)[::-1])[::-1]                # first touch at or after
    prev_code = np.where(before >= 0, codes[before.clip(0)], NONE)
    next_code = np.where(after < n, codes[after.clip(max=n - 1)], NONE)
    same_run = (before >= 0) & (after < n) & (run[before.clip(0)] == run) & (run[after.clip(max=n - 1)] == run)
    held = shown & ~touch & same_run & (prev_code == next_code) & np.isin(prev_code, HELD_CLASSES)
    return np.where(held, prev_code, codes).astype(np.int8)
