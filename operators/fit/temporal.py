"""Time in the fits: sampling times, difference stencils, the banded penalty sum_k l_k D_k^T D_k, banded products,
the exact multi-order Whittaker-Henderson smoother, runs of flagged frames (`flagged_runs`) and the cuts that split a
video into segments (`segment_ids`).

For each channel y (T,) of a segment the smoother minimises
    sum_t w_t (x_t - y_t)^2 + l1 |D1 x|^2 + l2 |D2 x|^2 + l3 |D3 x|^2
(D_k the k-th finite difference, per frame). The normal equations (W + sum_k l_k D_k^T D_k) x = W y are symmetric
positive definite and banded with bandwidth 3, so `scipy.linalg.solveh_banded` (banded Cholesky) gives the exact
minimiser in O(T) per channel, and one factorisation serves every channel that shares the weights.

Far from segment ends and with a constant data weight w the smoother is a linear filter with gain
H(f) = w / (w + sum_k l_k (2 sin(pi f / fps))^(2k)); its -3 dB frequency is where sum_k l_k x^k = (sqrt(2) - 1) w,
x = 4 sin^2(pi f / fps) (`cutoff_hz`). The l_k are per frame at REFERENCE_FPS, and every difference is taken at the
frames' real times (`difference_stencils`), so a cut-off holds in Hz at any frame rate and across dropped frames.
The velocity term l1 pulls towards a constant, l2 towards straight lines, l3 towards parabolas.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from scipy.linalg import solveh_banded

from tamaththul3d.kinematics.rotations import rotmat_to_6d, sixd_to_rotmat

BANDWIDTH = 3
#: Finite-difference stencils of orders 1..3.
DIFFERENCE_STENCILS = {1: (-1.0, 1.0), 2: (1.0, -2.0, 1.0), 3: (-1.0, 3.0, -3.0, 1.0)}
#: The frame rate the configured (per-frame) lambdas are given at; other rates scale them (`frame_rate_scale`,
#: `difference_stencils`).
REFERENCE_FPS = 30.0
#: `sampling_times`: timestamp steps within this of a video's median step are its clock's rounding (seconds).
STEP_ROUNDING_S = 0.0015


def cutoff_hz(lambdas: np.ndarray, fps: float, weight: float = 1.0) -> float:
    """-3 dB frequency (Hz) of the smoother far from segment ends, for data weight `weight` at `fps` frames/s.

    lambdas: (3,) l1, l2, l3 (per frame). Solves sum_k l_k x^k = (sqrt(2) - 1) weight for the smallest x in
    (0, 4], x = 4 sin^2(pi f / fps) (module docstring). inf where no frequency up to Nyquist is damped that much.
    """
    l1, l2, l3 = (float(v) for v in lambdas)
    roots = np.roots([l3, l2, l1, -(math.sqrt(2.0) - 1.0) * weight]) if (l1 or l2 or l3) else np.array([])
    real = [r.real for r in np.atleast_1d(roots) if abs(r.imag) < 1e-9 and 0.0 < r.real <= 4.0]
    if not real:
        return math.inf
    return 2.0 * math.asin(math.sqrt(min(real)) / 2.0) / (2.0 * math.pi) * fps


def frame_rates(video_ids: np.ndarray, timestamps_s: np.ndarray) -> np.ndarray:
    """(T,) float64 frames per second of each frame's video: 1 / the median positive timestamp step within the
    video (the rate the frames were sampled at, after any stride); REFERENCE_FPS where a video has no step.

    video_ids: (T,), frames of one video contiguous and in order; timestamps_s: (T,) seconds."""
    vids = np.asarray(video_ids)
    t = np.asarray(timestamps_s, np.float64)
    fps = np.full(len(t), REFERENCE_FPS)
    if len(t) < 2:
        return fps
    step = np.diff(t)
    same = vids[1:] == vids[:-1]
    for v in np.unique(vids):                       # a loop over videos, not frames
        rows = vids == v
        steps = step[same & rows[1:] & (step > 0) & np.isfinite(step)]
        if steps.size:
            fps[rows] = 1.0 / float(np.median(steps))
    return fps


def frame_rate_scale(fps: np.ndarray) -> np.ndarray:
    """(T, 3) the factor on each order's lambda (velocity, acceleration, jerk) at frame rates fps (T,): (fps /
    REFERENCE_FPS)^(2k) for order k. The configured lambdas are per frame at REFERENCE_FPS; a k-th difference
    over frames is the k-th derivative times (1 / fps)^k, so scaling each lambda by fps^(2k) makes the penalty the
    same integral of squared derivatives at every frame rate: one continuous-time smoother sampled at each video's
    rate, whose -3 dB frequency in Hz stays (`cutoff_hz`: the body's 2.61 Hz at 30 fps is 2.72 / 2.62 / 2.58 Hz
    at 15 / 25 / 60 fps, the hands' 2.27 Hz 2.34 / 2.28 / 2.25; with per-frame lambdas left as configured they
    would be 1.30 / 2.17 / 5.21 Hz: a 15 fps video smoothed at half the Hz, a 60 fps one at twice).
    At equal steps this is what `difference_stencils` gives (its rows are the plain stencils x (fps / 30)^k); the
    smoother uses those, which also hold where the steps are not equal."""
    ratio = np.asarray(fps, np.float64)[:, None] / REFERENCE_FPS
    return ratio ** (2.0 * np.arange(1, 4))


def flagged_runs(flags: np.ndarray, video_ids: np.ndarray) -> np.ndarray:
    """(N,) int64: each flagged frame's run, numbered 0, 1, ... in order; -1 on frames not flagged. A run is a maximal
    stretch of consecutive flagged frames of one video. flags (N,) bool; video_ids (N,) any labels; frames in video
    and frame order."""
    flags = np.asarray(flags, bool)
    video_ids = np.asarray(video_ids)
    if not len(flags):
        return np.zeros(0, np.int64)
    start = flags & ~np.r_[False, flags[:-1] & (video_ids[1:] == video_ids[:-1])]
    return np.where(flags, np.cumsum(start) - 1, -1).astype(np.int64)


def sampling_times(video_ids: np.ndarray, timestamps_s: np.ndarray) -> np.ndarray:
    """(T,) float64 seconds: the times the smoother's differences are taken at. Per video, a timestamp step within
    STEP_ROUNDING_S of the video's median step (`frame_rates`) counts as that step: it is the container clock's
    rounding, not a change of rate (a 29.97 fps video in a millisecond timescale has steps of 33 and 34 ms).
    Larger departures are real and kept: a dropped frame (a step of two frames), the variable frame rate of a phone
    recording in low light. Steps that are not positive and finite count as the median step. Each video starts at
    its first timestamp (0 where it is not finite).

    video_ids: (T,), frames of one video contiguous and in order; timestamps_s: (T,) seconds."""
    vids = np.asarray(video_ids)
    t = np.asarray(timestamps_s, np.float64)
    n = len(t)
    if n == 0:
        return t.copy()
    median = 1.0 / frame_rates(vids, t)                                     # (T,) each frame's video's step
    first = np.r_[True, vids[1:] != vids[:-1]]
    step = np.diff(t)
    usable = np.isfinite(step) & (step > 0)
    step = np.where(usable & (np.abs(step - median[1:]) > STEP_ROUNDING_S), step, median[1:])
    elapsed = np.r_[0.0, np.cumsum(np.where(first[1:], 0.0, step))]
    start = np.maximum.accumulate(np.where(first, np.arange(n), 0))        # each frame's video's first row
    origin = np.where(np.isfinite(t[start]), t[start], 0.0)
    return origin + elapsed - elapsed[start]


def divided_difference_stencil(times_s: np.ndarray, order: int) -> np.ndarray:
    """(T - k, k + 1) for k = order >= 1: the k-th difference of each window of k + 1 consecutive frames at
    times_s (T,) seconds (`sampling_times`), in the per-frame units of the configured lambdas: k! h^k times the
    k-th divided difference, h = 1 / REFERENCE_FPS, i.e. coefficient j = k! h^k / prod_{m != j} (t_j - t_m).

    At equal steps of 1 / 30 s every row is the plain k-th difference ((-1)^(k - j) binomial(k, j);
    DIFFERENCE_STENCILS for k <= 3); at equal steps of 1 / fps it is that times (fps / 30)^k (`frame_rate_scale`,
    squared in the penalty); at unequal steps it is the k-th derivative's estimate over the real times, so a
    dropped frame or a variable frame rate does not read as a jump in speed (a straight line at any times has zero
    second and third differences, a parabola zero third ones). Windows whose times do not increase (they cross a
    video boundary, which also ends every segment) get the plain stencil; `penalty_bands` leaves such windows out
    anyway.
    """
    t = np.asarray(times_s, np.float64)
    k = int(order)
    rows = len(t) - k
    if rows <= 0:
        return np.zeros((0, k + 1))
    window = np.stack([t[j:j + rows] for j in range(k + 1)], axis=1)                      # (rows, k + 1)
    gaps = window[:, :, None] - window[:, None, :]                                         # t_j - t_m
    prod = np.where(np.eye(k + 1, dtype=bool), 1.0, gaps).prod(-1)                         # prod over m != j
    ok = (np.diff(window, axis=1) > 0).all(1)
    coef = math.factorial(k) * (1.0 / REFERENCE_FPS) ** k / np.where(ok[:, None], prod, 1.0)
    plain = np.array([(-1.0) ** (k - j) * math.comb(k, j) for j in range(k + 1)])
    return np.where(ok[:, None], coef, plain)


def difference_stencils(times_s: np.ndarray) -> dict[int, np.ndarray]:
    """{k: (T - k, k + 1)} for k = 1, 2, 3: `divided_difference_stencil` of each order the smoother penalises."""
    return {k: divided_difference_stencil(times_s, k) for k in (1, 2, 3)}


def take_stencils(stencils: dict[int, np.ndarray], rows: np.ndarray) -> dict[int, np.ndarray]:
    """The `difference_stencils` of the frames `rows` (sorted indices of whole segments, e.g. those that hold a
    hand): a window of consecutive selected rows inside one segment is the window of the same frames in the full
    sequence; one that crosses from one selected segment to the next is left out by `penalty_bands` (any row
    serves)."""
    out = {}
    for k, coef in stencils.items():
        start = np.asarray(rows[:-k] if len(rows) > k else rows[:0])
        out[k] = coef[np.minimum(start, max(len(coef) - 1, 0))] if len(coef) else np.zeros((0, k + 1))
    return out


def penalty_bands(segment_ids: np.ndarray, lambdas: np.ndarray, scale: np.ndarray | None = None,
                  stencils: dict[int, np.ndarray] | None = None) -> np.ndarray:
    """sum_k l_k D_k^T D_k in LAPACK upper banded form (BANDWIDTH + 1, T), windows inside one segment only.

    segment_ids: (T,) int, contiguous runs (equal ids mark one segment); lambdas: (3,) for orders 1, 2, 3;
    scale: optional factor on every difference row starting at that frame, constant within a segment: (T,) > 0 for
    every order (e.g. one per video, `hand_noise_scale`) or (T, 3) > 0 per order (`frame_rate_scale`, or its
    product with a (T,) one). stencils: optional {k: (T - k, k + 1)} coefficients of each window's k-th
    difference (`difference_stencils`: the frames' real times); None: the plain DIFFERENCE_STENCILS.
    ab[BANDWIDTH + i - j, j] = A[i, j] for i <= j (scipy.linalg.solveh_banded's layout).
    """
    n = len(segment_ids)
    ab = np.zeros((BANDWIDTH + 1, n))
    for order, lam in zip((1, 2, 3), lambdas):
        if lam == 0 or n <= order:
            continue
        rows = n - order
        c = np.broadcast_to(np.asarray(DIFFERENCE_STENCILS[order] if stencils is None else stencils[order],
                                       np.float64), (rows, order + 1))
        # Row r of D_k spans frames r..r+k; keep it only if they all lie in one (contiguous) segment.
        valid = (segment_ids[:-order] == segment_ids[order:]).astype(np.float64) * lam
        if scale is not None:
            valid = valid * (scale[:-order] if scale.ndim == 1 else scale[:-order, order - 1])
        for a in range(order + 1):
            for b in range(a, order + 1):
                ab[BANDWIDTH + a - b, b:b + rows] += c[:, a] * c[:, b] * valid
    return ab


def banded_matvec(ab: np.ndarray, x: np.ndarray) -> np.ndarray:
    """A x for symmetric A (T, T) in upper banded form ab (4, T) (`penalty_bands`) and x (T, C)."""
    y = ab[3][:, None] * x
    for d in (1, 2, 3):
        if d >= len(x):
            break
        a = ab[3 - d, d:][:, None]                       # A[i, i + d], i = 0 .. T - d - 1
        y[:-d] += a * x[d:]
        y[d:] += a * x[:-d]
    return y


def whittaker_smooth(values: np.ndarray, weights: np.ndarray, segment_ids: np.ndarray,
                     lambdas: np.ndarray, scale: np.ndarray | None = None,
                     stencils: dict[int, np.ndarray] | None = None) -> np.ndarray:
    """Exact multi-order Whittaker-Henderson smoothing of many channels that share weights.

    values: (T, C) float64 observations; NaN allowed where the weight is 0 (a frame without evidence carries no
    value). weights: (T,) data weights >= 0 (0: no evidence; the solution there is filled from the neighbours).
    segment_ids: (T,) int, contiguous runs; lambdas: (3,) velocity, acceleration, jerk (per frame); scale: optional
    (T,) or (T, 3) > 0 factor on the lambdas (all orders, or per order), constant within a segment (`penalty_bands`);
    stencils: optional per-window difference coefficients at the frames' real times (`difference_stencils`).
    Returns (T, C) minimisers of sum_t w_t |x_t - y_t|^2 + sum_k l_k |D_k x|^2, segment by segment. A segment whose
    weighted frames cannot pin the penalty's null space (fewer than k weighted frames where l_k is the lowest
    non-zero order: constants, lines or parabolas pass the penalty free) is returned as it is.
    """
    values = np.asarray(values, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    segment_ids = np.asarray(segment_ids)
    if values.ndim != 2 or values.shape[0] != len(w) or len(w) != len(segment_ids):
        raise ValueError(f"values (T, C), weights (T,), segment_ids (T,) must agree; got {values.shape}, "
                         f"{np.shape(weights)}, {np.shape(segment_ids)}")
    if values.shape[0] == 0:
        return values.copy()
    if (w < 0).any() or not np.isfinite(w).all():
        raise ValueError("whittaker_smooth got negative or non-finite data weights; a frame without evidence has "
                         "weight 0")
    if not np.isfinite(values[w > 0]).all():
        raise ValueError("whittaker_smooth got non-finite values at frames with a data weight > 0; give a frame "
                         "without a value the weight 0")
    lambdas = np.asarray(lambdas, dtype=np.float64)
    nonzero = np.flatnonzero(lambdas > 0)
    if not nonzero.size:
        return values.copy()                              # no penalty: x = y
    need = int(nonzero[0]) + 1
    starts = np.r_[True, segment_ids[1:] != segment_ids[:-1]]
    run = np.cumsum(starts) - 1
    weighted_per_run = np.bincount(run, weights=(w > 0).astype(np.float64))
    frozen = weighted_per_run[run] < need                 # segments that cannot be smoothed: left as they are
    y = np.where((w > 0)[:, None], values, 0.0)
    if frozen.any():
        # A frozen frame is its own segment with weight 1: its row of the system is x_t = y_t.
        segment_ids = np.where(frozen, -1 - np.arange(len(w)), run)
        w = np.where(frozen, 1.0, w)
        y = np.where(frozen[:, None], values, y)
    ab = penalty_bands(segment_ids, lambdas, None if scale is None else np.asarray(scale, np.float64), stencils)
    ab[BANDWIDTH] += w
    out = solveh_banded(ab, w[:, None] * y, lower=False, check_finite=False)
    return np.where(frozen[:, None], values, out)


def smooth_rotations(rotmats: torch.Tensor, weights: np.ndarray, seg: np.ndarray, lambdas: np.ndarray,
                     scale: np.ndarray | None = None,
                     stencils: dict[int, np.ndarray] | None = None) -> torch.Tensor:
    """Smooth rotations (T, J, 3, 3) float64 in 6D and map back to SO(3) (Gram-Schmidt). Returns (T, J, 3, 3).
    scale: optional (T,) or (T, 3) factor on the lambdas, constant within a segment; stencils: the differences at
    the frames' real times (`whittaker_smooth`)."""
    t, j = rotmats.shape[:2]
    sixd = rotmat_to_6d(rotmats).reshape(t, j * 6).numpy()
    smoothed = whittaker_smooth(sixd, weights, seg, lambdas, scale, stencils)
    return sixd_to_rotmat(torch.from_numpy(smoothed).reshape(t, j, 6))


def point_differences(points: torch.Tensor, segment: torch.Tensor, order: int,
                 stencil: np.ndarray | None = None) -> torch.Tensor:
    """k-th finite differences over frames of points (N, ...) with windows inside one segment: (N - k, ...).
    stencil: optional (N - k, k + 1) coefficients per window (`temporal.difference_stencils`); None: the plain ones."""
    n = points.shape[0]
    c = torch.tensor(np.asarray(DIFFERENCE_STENCILS[order] if stencil is None else stencil, np.float64),
                     dtype=points.dtype).expand(n - order, order + 1)
    shape = (n - order,) + (1,) * (points.ndim - 1)
    d = sum(c[:, i].reshape(shape) * points[i:n - order + i] for i in range(order + 1))
    same = (segment[order:] == segment[:n - order]).to(points.dtype)
    return d * same.reshape((-1,) + (1,) * (points.ndim - 1))


# ---------------------------------------------------------------------------------------------------------------
# Cuts: where a video changes signer or shot
# ---------------------------------------------------------------------------------------------------------------

#: The defaults of [smooth] cut_threshold (a signer box jump or resize, in box heights) and betas_cut_threshold (a
#: jump of the 10 betas, L2) that declare a cut; align's signer segments and the smoother read the same section.
CUT_THRESHOLD, BETAS_CUT_THRESHOLD = 0.35, 1.5


def _last_valid_index(valid: np.ndarray) -> np.ndarray:
    """For each t, the index of the latest valid frame <= t (-1 if none): a vectorised forward fill."""
    idx = np.where(valid, np.arange(len(valid)), -1)
    return np.maximum.accumulate(idx)


def segment_ids(video_ids: np.ndarray, person_boxes: np.ndarray, track_ids: np.ndarray, betas: np.ndarray,
                body_valid: np.ndarray, cut_threshold: float, betas_cut_threshold: float) -> np.ndarray:
    """(T,) int32 segment id within each video (0 at a video's first frame, +1 at each detected cut).

    A cut is a new shot or a new signer: the signer box jumps or changes size by more than cut_threshold x its
    height, the tracker's id changes, or the body estimator's betas jump by more than betas_cut_threshold (L2).
    The smoother does not smooth across one, and align and depth take one shape per segment.
    video_ids (T,) str; person_boxes (T, 4) px (x1, y1, x2, y2), NaN where no signer; track_ids (T,) int (-1: none);
    betas (T, 10); body_valid (T,) bool. Frames without a signer are compared to the last frame that had one.
    """
    n = len(video_ids)
    if n == 0:
        return np.zeros(0, np.int32)
    new_video = np.r_[True, video_ids[1:] != video_ids[:-1]]
    cut = new_video.copy()
    box_ok = np.isfinite(person_boxes).all(-1) & (person_boxes[:, 3] > person_boxes[:, 1])
    prev = _last_valid_index(box_ok)
    prev_before = np.r_[-1, prev[:-1]]                      # the last box strictly before t
    has = box_ok & (prev_before >= 0)
    j = np.where(has, prev_before, 0)
    centre = 0.5 * (person_boxes[:, :2] + person_boxes[:, 2:])
    height = person_boxes[:, 3] - person_boxes[:, 1]
    with np.errstate(invalid="ignore"):
        jump = np.linalg.norm(centre - centre[j], axis=1) > cut_threshold * height[j]
        resize = np.abs(height - height[j]) > cut_threshold * height[j]
    track_change = (track_ids >= 0) & (track_ids[j] >= 0) & (track_ids != track_ids[j])
    cut |= has & (jump | resize | track_change)
    prev_body = np.r_[-1, _last_valid_index(body_valid)[:-1]]
    has_b = body_valid & (prev_body >= 0)
    jb = np.where(has_b, prev_body, 0)
    cut |= has_b & (np.linalg.norm(betas - betas[jb], axis=1) > betas_cut_threshold)
    # Cuts never reach back across a video boundary: a previous frame of another video is a new video anyway.
    global_ids = np.cumsum(cut) - 1
    first_of_video = np.maximum.accumulate(np.where(new_video, global_ids, 0))
    return (global_ids - first_of_video).astype(np.int32)


def segment_groups(video_ids: np.ndarray, segments: np.ndarray | None = None) -> np.ndarray:
    """(T,) int64: one id per (video, segment) of the frames (0, 1, ... in sorted order; the frames of a group
    need not be contiguous). video_ids (T,); segments (T,) int `segment_ids` or None (one group per video)."""
    _, video_index = np.unique(np.asarray(video_ids).astype(str), return_inverse=True)
    video_index = video_index.reshape(-1).astype(np.int64)
    if segments is None:
        return video_index
    segments = np.asarray(segments, np.int64).reshape(-1)
    keys = video_index * (int(segments.max(initial=0)) + 1) + segments
    return np.unique(keys, return_inverse=True)[1].reshape(-1).astype(np.int64)
