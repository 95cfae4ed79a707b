"""Per-video noise estimates of the estimators' outputs: 2D hand landmarks (hand sizes) and finger rotations
(degrees), from the robust scale of their k-th differences over runs of detected frames.

Motion up to degree k - 1 in time cancels in a k-th difference, so what is left is the measurement's noise plus the
fastest real motion (an upper bound). The fits use these as the noise their residuals are divided by.
"""
from __future__ import annotations

import math

import numpy as np

from .indices import ELBOW_BODY_ROWS, HAND21_SIZE_POINTS, SHOULDER_BODY_ROWS
from .temporal import divided_difference_stencil

#: A hand estimator's 2D landmark error, in hand sizes (wrist -> middle knuckle): MediaPipe Hands' error is a few
#: percent of the hand's size on clean images; 0.1 also covers the blur of signing video.
SIGMA_2D = 0.1
#: The fewest difference windows (runs of k + 1 detected frames) that measure a video's noise; fewer: the noise is
#: not measured (the configured finger weights, SIGMA_2D for the landmarks).
MIN_NOISE_WINDOWS = 8
#: The least factor on a smoother's lambdas (`noise_lambda_scale`: a 10x lower noise than the reference).
MIN_NOISE_SCALE = 0.01
#: The least landmark noise the finger pass assumes, in hand sizes (~1 px on a 100 px hand): below it the measured
#: scale is the estimator's quantisation, not a noise to fit through.
SIGMA_2D_FLOOR = 0.01


def third_difference_noise(values: np.ndarray, detected: np.ndarray, video_ids: np.ndarray, order: int = 3,
                           times_s: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per video: the frame-to-frame noise of a signal (its units), and how many windows it rests on.

    values: (T, C) float; detected: (T,) bool, frames that carry a measurement; video_ids: (T,). The robust (MAD)
    scale of the third differences over runs of four detected frames of one video, divided by sqrt(20) (the third
    difference of white noise has 20 times its variance); motion up to a parabola in time cancels in a third
    difference, so what is left is the measurement's noise plus the fastest real motion (an upper bound). order:
    the k-th difference instead (runs of k + 1 frames, divided by sqrt(binomial(2k, k))): white noise gives the
    same sigma at every order, real motion a sigma that falls with it. times_s: optional (T,) seconds
    (`sampling_times`): each window's difference is then taken at its frames' times
    (`divided_difference_stencil`, any order) and divided by its own coefficients' norm instead, which is the same
    for white noise at any times and still cancels motion up to degree k - 1 across a dropped frame. Returns
    (sigma per frame's video (T,), windows (T,)); NaN where a video has no window.
    """
    p = np.asarray(values, np.float64).reshape(len(detected), -1)
    d = np.asarray(detected, bool)
    vids = np.asarray(video_ids)
    n = len(d)
    sigma = np.full(n, np.nan)
    windows = np.zeros(n, np.int64)
    if n <= order:
        return sigma, windows
    ok = vids[order:] == vids[:n - order]
    for i in range(order + 1):
        ok = ok & d[i:n - order + i]
    if times_s is None:
        dk = np.abs(np.diff(p, n=order, axis=0))                                      # (T - k, C)
        norm = math.sqrt(math.comb(2 * order, order))
    else:
        coef = divided_difference_stencil(times_s, order)                            # (T - k, k + 1)
        dk = np.abs(sum(coef[:, i, None] * p[i:n - order + i] for i in range(order + 1)))
        dk = dk / np.linalg.norm(coef, axis=1, keepdims=True)
        norm = 1.0
    _, video_index = np.unique(vids, return_inverse=True)
    start_video = video_index[:n - order]
    for v in np.unique(start_video[ok]):          # one robust scale per video (a loop over videos, not frames)
        rows = ok & (start_video == v)
        sigma[video_index == v] = 1.4826 * float(np.median(dk[rows])) / norm
        windows[video_index == v] = int(rows.sum())
    return sigma, windows


def hand_landmark_noise(landmarks_2d: np.ndarray, detected: np.ndarray, video_ids: np.ndarray,
                        size_points: tuple[int, int], order: int = 3,
                        times_s: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per video: a hand estimator's 2D landmark noise per coordinate, in hand sizes, and how many windows it rests
    on. landmarks_2d: (T, P, 2) px (anything where not detected); detected: (T,) bool; video_ids: (T,);
    size_points: the two landmarks whose distance is the hand size (wrist, middle knuckle). The landmarks' image
    positions, divided by each video's median hand size, through `third_difference_noise` (order: the difference
    order). Image positions, not wrist-relative ones: a residual against a landmark is against its position, and
    the wrist-relative offsets would count the wrist's noise into every landmark's (twice the variance where they
    are independent). times_s: the frames' times, as `third_difference_noise`'s. Returns (sigma (T,), windows
    (T,)); NaN where a video has no window."""
    lm = np.asarray(landmarks_2d, np.float64)
    det = np.asarray(detected, bool) & np.isfinite(lm).all((-1, -2))
    vids = np.asarray(video_ids)
    size = np.linalg.norm(lm[:, size_points[1]] - lm[:, size_points[0]], axis=-1)
    det = det & (size > 1e-6)
    median = np.ones(len(det))
    for v in np.unique(vids[det]):                # one hand size per video (a loop over videos, not frames)
        rows = vids == v
        median[rows] = np.median(size[rows & det])
    values = np.where(det[:, None, None], lm / median[:, None, None], 0.0).reshape(len(det), -1)
    return third_difference_noise(values, det, vids, order, times_s)


def finger_noise_deg(hand_pose: np.ndarray, detected: np.ndarray, video_ids: np.ndarray,
                     times_s: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per video: the hand estimator's finger-rotation noise (degrees per rotation-vector component), and how many
    windows it rests on.

    hand_pose: (T, 15, 3) or (T, 45) radians, finger rotations; detected: (T,) bool, frames whose hand came from
    the hand estimator; video_ids: (T,). `third_difference_noise` of the rotations (the robust scale
    of their third differences over runs of four detected frames / sqrt(20): the estimator's frame-to-frame noise
    plus the fastest real motion; times_s: the frames' times, as `third_difference_noise`'s). Returns (sigma per
    frame's video (T,), windows (T,)); NaN where a video has no window.
    """
    sigma, windows = third_difference_noise(np.asarray(hand_pose, np.float64).reshape(len(detected), -1), detected,
                                            video_ids, times_s=times_s)
    return np.degrees(sigma), windows


def arm_noise_deg(body_pose: np.ndarray, detected: np.ndarray, video_ids: np.ndarray,
                  times_s: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per video: the body's frame-to-frame rotation noise (degrees per rotation-vector component) on the joints
    the image fits, the shoulders and elbows, and how many windows it rests on.

    body_pose: (T, 21, 3) or (T, 63) radians (SMPL-X body_pose); detected: (T,) bool, frames whose body the
    estimator found; video_ids: (T,); times_s: the frames' times, as `third_difference_noise`'s. The robust scale
    of the rotations' third differences (`third_difference_noise`): the estimator's noise plus the fastest real
    motion, an upper bound. The legs and the spine are left out: in signing video the frame rarely shows them, and
    an estimator that holds them still would read as noise-free. Returns (sigma per frame's video (T,), windows
    (T,)); NaN where a video has no window."""
    rows = list(SHOULDER_BODY_ROWS) + list(ELBOW_BODY_ROWS)
    arms = np.asarray(body_pose, np.float64).reshape(len(detected), 21, 3)[:, rows].reshape(len(detected), -1)
    sigma, windows = third_difference_noise(arms, detected, video_ids, times_s=times_s)
    return np.degrees(sigma), windows


def noise_lambda_scale(sigma: np.ndarray, windows: np.ndarray, reference: float,
                       min_windows: int = MIN_NOISE_WINDOWS) -> np.ndarray:
    """(T,) the factor on a smoother's lambdas at a measured noise sigma (T,) (any unit; reference in the same):
    (sigma / reference)^2, clipped to [MIN_NOISE_SCALE, 1]; 1 where fewer than `min_windows` windows
    (T,) measured it. A smoother's lambda is a noise-to-signal variance ratio, so at a fixed prior on the motion it
    scales with the noise variance: an estimator that jitters a third as much is smoothed a ninth as hard (its -3 dB
    frequency about 1.4x higher, jerk-dominated), and one measured at the reference noise as configured. Never
    harder than configured."""
    ratio = np.where(np.isfinite(sigma) & (windows >= min_windows), (np.nan_to_num(sigma) / reference) ** 2, 1.0)
    return np.clip(ratio, MIN_NOISE_SCALE, 1.0)


def hand_noise_scale(sigma_deg: np.ndarray, windows: np.ndarray, reference_deg: float,
                     min_windows: int = MIN_NOISE_WINDOWS) -> np.ndarray:
    """(T,) the factor on the finger lambdas at the measured finger noise sigma_deg (T,) (`finger_noise_deg`):
    `noise_lambda_scale` against reference_deg."""
    return noise_lambda_scale(sigma_deg, windows, reference_deg, min_windows)


def landmark_noise_hand_sizes(landmarks_2d: np.ndarray, detected: np.ndarray, video_ids: np.ndarray,
                              times_s: np.ndarray | None = None) -> np.ndarray:
    """(T,) each frame's video's hand-landmark noise in hand sizes (`hand_landmark_noise`), clipped to
    [SIGMA_2D_FLOOR, SIGMA_2D] (SIGMA_2D where fewer than MIN_NOISE_WINDOWS windows measure it).

    landmarks_2d: (T, 21, 2) px in the 21-point tree order (NaN or anything where not detected); detected: (T,)
    bool; times_s: optional (T,) the frames' times (`temporal.sampling_times`; differences across a dropped frame
    are taken at the real times)."""
    sigma, windows = hand_landmark_noise(landmarks_2d, detected, video_ids, HAND21_SIZE_POINTS, times_s=times_s)
    sigma = np.where(np.isfinite(sigma) & (windows >= MIN_NOISE_WINDOWS), sigma, SIGMA_2D)
    return np.clip(sigma, SIGMA_2D_FLOOR, SIGMA_2D)


