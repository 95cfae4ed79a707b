"""operators.smooth: the exact banded Whittaker-Henderson solver, segments, weights, rotations, the operator."""
from __future__ import annotations

import dataclasses

import math

import numpy as np
import pyarrow
import pytest
import torch
from scipy.spatial.transform import Rotation

from tamaththul3d import schemas
from tamaththul3d.kinematics.rotations import geodesic_distance, is_rotation_matrix, rotvec_to_rotmat
from tamaththul3d.operators.fit import temporal as tp
from tamaththul3d.operators.fit import noise as fn
from tamaththul3d.operators.fit.indices import ELBOW_BODY_ROWS, SHOULDER_BODY_ROWS
from tamaththul3d.operators import align as al
from tamaththul3d.operators import smooth as sm

from geometry_cases import SIDES, fill_table, make_case, make_detections, run_operator, set_column


def smoother_alone(**changes) -> sm.SmoothSettings:
    """The Whittaker smoother of the config's defaults alone: no image or finger pass, the configured finger and
    body weights (not scaled by the measured noise), no hand targets, the weak-perspective camera; with `changes`."""
    return dataclasses.replace(sm.SmoothSettings.from_config(camera="weak_perspective"), hand_noise_adaptive=False,
                               body_noise_adaptive=False, image_pass_iterations=0, finger_pass_iterations=0,
                               hand_targets=False, full_hand_targets=False, **changes)


def dense_solution(y, w, seg, lambdas):
    """The same minimiser from the dense normal equations (difference rows inside one segment only)."""
    n = len(y)
    a = np.diag(w).astype(float)
    for order, lam in zip((1, 2, 3), lambdas):
        d = np.diff(np.eye(n), n=order, axis=0)
        keep = seg[:-order] == seg[order:] if n > order else np.zeros(0, bool)
        d = d[keep]
        a += lam * d.T @ d
    return np.linalg.solve(a, w[:, None] * y)


def test_banded_solver_equals_the_dense_normal_equations():
    rng = np.random.default_rng(0)
    n = 57
    y = rng.normal(size=(n, 5))
    w = rng.uniform(0.05, 1.0, n)
    seg = np.repeat([0, 1, 2, 3], [20, 1, 30, 6])
    lambdas = np.array([0.5, 2.0, 10.0])
    np.testing.assert_allclose(tp.whittaker_smooth(y, w, seg, lambdas), dense_solution(y, w, seg, lambdas),
                               atol=1e-10)


def test_per_order_scale_equals_the_dense_normal_equations():
    """penalty_bands' (T, 3) scale weighs each order's difference rows by its own column (rows starting at a frame
    take that frame's factor); a (T,) scale is the same factor on every order."""
    rng = np.random.default_rng(2)
    n = 40
    seg = np.repeat([0, 1], [25, 15])
    lambdas = np.array([0.5, 2.0, 10.0])
    scale = np.repeat(rng.uniform(0.2, 3.0, (2, 3)), [25, 15], axis=0)           # constant within a segment
    ab = tp.penalty_bands(seg, lambdas, scale)
    dense = np.zeros((n, n))
    for k, lam in enumerate(lambdas, start=1):
        d = np.diff(np.eye(n), k, axis=0)
        keep = seg[:-k] == seg[k:]
        d = d[keep] * np.sqrt(lam * scale[:-k, k - 1][keep])[:, None]
        dense += d.T @ d
    got = np.zeros((n, n))
    for off in range(tp.BANDWIDTH + 1):
        idx = np.arange(n - off)
        got[idx, idx + off] = ab[tp.BANDWIDTH - off, off:]
    np.testing.assert_allclose(np.triu(got), np.triu(dense), atol=1e-12)
    one = rng.uniform(0.2, 3.0, n)
    np.testing.assert_array_equal(tp.penalty_bands(seg, lambdas, one),
                                  tp.penalty_bands(seg, lambdas, np.repeat(one[:, None], 3, axis=1)))


def test_frame_rates_are_per_video_from_the_timestamps():
    vids = np.array(["a"] * 5 + ["b"] * 4 + ["c"])
    t = np.r_[np.arange(5) / 25.0, 0.5 + np.arange(4) / 60.0, 0.0]
    t[2] = t[1]                                        # a repeated timestamp does not count as a step
    fps = tp.frame_rates(vids, t)
    np.testing.assert_allclose(fps, [25.0] * 5 + [60.0] * 4 + [tp.REFERENCE_FPS])
    np.testing.assert_allclose(tp.frame_rate_scale(np.array([60.0, 15.0])), [[4, 16, 64], [0.25, 0.0625, 0.015625]])


@pytest.mark.parametrize("group", ("body", "left_hand", "betas"))
def test_the_smoother_is_the_same_in_hz_at_every_frame_rate(group):
    """A sine at the group's 30 fps cut-off, sampled at 15 / 25 / 60 fps and smoothed with the lambdas scaled to
    each rate, keeps the 30 fps gain (1 / sqrt(2)) within 3 % at 25 and 60 fps and 6 % at 15 (Nyquist 7.5 Hz, where
    the sampled differences depart most from derivatives), and the cut-off itself stays within 3 % / 5 %; with the
    per-frame lambdas as configured the gain would swing from below 0.5 to above 0.85."""
    lambdas = smoother_alone().group_lambdas()[group]
    f = tp.cutoff_hz(lambdas, 30.0)
    gains, unscaled = {}, {}
    for fps in (15.0, 25.0, 60.0):
        n = int(100 * fps)
        y = np.sin(2 * np.pi * f * np.arange(n) / fps)[:, None]
        inner = slice(n // 5, n - n // 5)
        rate = tp.frame_rate_scale(np.full(n, fps))
        for out, scale in ((gains, rate), (unscaled, None)):
            x = tp.whittaker_smooth(y, np.ones(n), np.zeros(n, int), lambdas, scale)
            out[fps] = float(np.sqrt((x[inner, 0] ** 2).mean() / (y[inner, 0] ** 2).mean()))
    for fps, gain in gains.items():
        tolerance = 0.06 if fps < 20 else 0.03
        assert gain == pytest.approx(1 / np.sqrt(2), rel=tolerance), (fps, gains)
        rate = tp.frame_rate_scale(np.array([fps]))[0]
        assert tp.cutoff_hz(lambdas * rate, fps) == pytest.approx(f, rel=tolerance - 0.01), fps
    assert unscaled[15.0] < 0.5 and unscaled[60.0] > 0.85, unscaled


def _divided_difference_slow(times: np.ndarray, values: np.ndarray) -> float:
    """The textbook recursion f[t0..tk] = (f[t1..tk] - f[t0..tk-1]) / (tk - t0): the obvious twin."""
    if len(times) == 1:
        return float(values[0])
    return (_divided_difference_slow(times[1:], values[1:]) - _divided_difference_slow(times[:-1], values[:-1])) \
        / (times[-1] - times[0])


def test_difference_stencils_are_divided_differences_at_the_real_times():
    rng = np.random.default_rng(4)
    h = 1.0 / tp.REFERENCE_FPS
    n = 30
    times = np.cumsum(rng.uniform(0.3, 2.5, n)) * h                    # steps from a third to 2.5 frames
    stencils = tp.difference_stencils(times)
    values = rng.normal(size=n)
    for k in (1, 2, 3):
        assert stencils[k].shape == (n - k, k + 1)
        for r in (0, 7, n - k - 1):
            slow = math.factorial(k) * h ** k * _divided_difference_slow(times[r:r + k + 1], values[r:r + k + 1])
            assert stencils[k][r] @ values[r:r + k + 1] == pytest.approx(slow, rel=1e-9, abs=1e-12)
        # Polynomials below degree k pass free; t^k (in frames of 1/30 s) gives k! on every window.
        frames = times / h
        for degree in range(k + 1):
            got = (stencils[k] * np.stack([frames[j:j + n - k] ** degree for j in range(k + 1)], 1)).sum(1)
            np.testing.assert_allclose(got, math.factorial(k) if degree == k else 0.0, atol=1e-6)
    # Equal steps: the plain stencils at 30 fps, times (fps / 30)^k at other rates, i.e. frame_rate_scale.
    for fps in (30.0, 25.0, 60.0):
        st = tp.difference_stencils(np.arange(40) / fps)
        for k in (1, 2, 3):
            np.testing.assert_allclose(st[k], np.tile(tp.DIFFERENCE_STENCILS[k], (40 - k, 1)) * (fps / 30.0) ** k,
                                       rtol=1e-9)
        seg, lambdas = np.repeat([0, 1], [25, 15]), np.array([0.5, 2.0, 10.0])
        np.testing.assert_allclose(tp.penalty_bands(seg, lambdas, stencils=st),
                                   tp.penalty_bands(seg, lambdas, tp.frame_rate_scale(np.full(40, fps))), rtol=1e-9)
    # Windows across a video boundary (times going back) get the plain stencil, and no NaN.
    back = tp.difference_stencils(np.r_[np.arange(5) / 30.0, np.arange(5) / 30.0])
    assert all(np.isfinite(v).all() for v in back.values())


def test_sampling_times_remove_clock_rounding_and_keep_dropped_frames():
    true = np.delete(np.arange(41), 20) * 1001.0 / 30000.0               # 29.97 fps, frame 20 dropped
    rounded = np.round(true * 1000.0) / 1000.0                             # a millisecond timescale
    vids = np.array(["a"] * 40 + ["b"] * 6)
    stamps = np.r_[rounded, 7.0 + np.arange(6) / 25.0]
    out = tp.sampling_times(vids, stamps)
    step = np.diff(out[:40])
    median = 1.0 / tp.frame_rates(vids, stamps)[0]
    assert abs(median - 1001.0 / 30000.0) < 1e-3
    assert np.abs(np.delete(step, 19) - median).max() < 1e-12              # the rounding is gone
    assert step[19] == pytest.approx(rounded[20] - rounded[19])            # the dropped frame is a real 2-step gap
    assert out[0] == rounded[0] and out[40] == 7.0                         # each video from its own first time
    np.testing.assert_allclose(np.diff(out[40:]), 1 / 25.0)
    # Non-positive steps count as the median step; nothing is NaN.
    odd = tp.sampling_times(np.array(["a"] * 5), np.array([0.0, 0.04, 0.04, 0.12, 0.16]))
    np.testing.assert_allclose(odd, [0.0, 0.04, 0.08, 0.16, 0.20])


def test_smoothing_at_the_real_times_across_dropped_frames():
    """A phone recording that drops frames (every 6th, and runs of 2-3): a straight line at the real times passes
    the penalty free, and a 1 Hz motion comes out much nearer to the truth than when the steps are taken equal."""
    rng = np.random.default_rng(5)
    keep = np.ones(300, bool)
    keep[::6] = False
    keep[100:103] = keep[200:202] = False
    times = np.flatnonzero(keep) / 30.0
    n = len(times)
    seg, w = np.zeros(n, int), np.ones(n)
    lambdas = smoother_alone().group_lambdas()["body"]
    stencils = tp.difference_stencils(tp.sampling_times(np.zeros(n, int), times))
    line = (0.3 + 0.8 * times)[:, None]
    np.testing.assert_allclose(tp.whittaker_smooth(line, w, seg, lambdas, stencils=stencils), line, atol=1e-9)
    truth = np.sin(2 * np.pi * 1.0 * times)[:, None]
    noisy = truth + rng.normal(0, 0.05, truth.shape)
    real = tp.whittaker_smooth(noisy, w, seg, lambdas, stencils=stencils)
    equal = tp.whittaker_smooth(noisy, w, seg, lambdas)
    err_real, err_equal = np.abs(real - truth).mean(), np.abs(equal - truth).mean()
    assert err_real < 0.6 * err_equal, (err_real, err_equal)
    assert err_real < 0.6 * np.abs(noisy - truth).mean(), err_real


def test_smooth_tables_take_the_differences_at_the_frames_times(body_model):
    """End to end: a signer moving sideways at constant speed in a video that dropped frames keeps a straight path
    (the steps taken as equal would bend it at every drop)."""
    n = 60
    refined = gap_case(body_model, n, [])
    stamps = np.delete(np.arange(n + 8), [9, 10, 25, 33, 34, 35, 47, 52]) / 30.0
    refined = set_column(refined, "timestamp_s", stamps)
    transl = schemas.column_to_numpy(refined, "transl", np.float64).copy()
    transl[:, 0] = 0.3 * stamps                                              # 0.3 m/s at the real times
    refined = set_column(refined, "transl", transl.astype(np.float32))
    cols = sm.smooth_tables(refined, make_detections(n), body_model, smoother_alone())
    np.testing.assert_allclose(cols["transl"][:, 0], 0.3 * stamps, atol=2e-5)


def test_take_stencils_of_whole_segments_are_their_own_windows():
    """The finger pass runs on the segments that hold a hand: the stencils it takes for those rows are, on every
    window inside one segment, the stencils of the same frames computed on their own."""
    rng = np.random.default_rng(7)
    times = np.cumsum(rng.uniform(0.5, 2.0, 50)) / 30.0
    seg = np.repeat([0, 1, 2, 3], [12, 9, 15, 14])
    rows = np.flatnonzero(np.isin(seg, [1, 3]))
    full = tp.difference_stencils(times)
    taken = tp.take_stencils(full, rows)
    own = tp.difference_stencils(times[rows])
    sub_seg = seg[rows]
    for k in (1, 2, 3):
        assert taken[k].shape == (len(rows) - k, k + 1)
        inside = sub_seg[k:] == sub_seg[:-k]
        np.testing.assert_allclose(taken[k][inside], own[k][inside], rtol=1e-12)
        np.testing.assert_array_equal(tp.penalty_bands(sub_seg, np.ones(3), stencils=taken),
                                      tp.penalty_bands(sub_seg, np.ones(3), stencils=own))


def test_noise_estimates_take_dropped_frames_at_their_times():
    """White noise on a fast parabola (the kind of motion a third difference cancels), sampled with dropped frames:
    taken at the real times the robust scale finds the noise's sigma, and the same at equal steps as the plain
    estimate; the plain differences count the motion across every drop into the noise."""
    rng = np.random.default_rng(6)
    keep = np.ones(400, bool)
    keep[::4] = False                                                  # a quarter of the frames dropped
    times = np.flatnonzero(keep) / 30.0
    n = len(times)
    sigma = 0.01
    values = (3.0 * times ** 2 - 2.0 * times)[:, None] * [1.0, -0.5] + rng.normal(0, sigma, (n, 2))
    detected, vids = np.ones(n, bool), np.zeros(n, int)
    timed, windows = fn.third_difference_noise(values, detected, vids, times_s=times)
    plain, _ = fn.third_difference_noise(values, detected, vids)
    assert windows[0] == n - 3
    assert timed[0] == pytest.approx(sigma, rel=0.1)
    assert plain[0] > 1.5 * sigma
    # At equal steps both are the same estimate.
    equal = np.arange(n) / 30.0
    np.testing.assert_allclose(fn.third_difference_noise(values, detected, vids, times_s=equal)[0],
                               fn.third_difference_noise(values, detected, vids)[0], rtol=1e-9)


def test_smoother_preserves_cubics_and_reduces_noise():
    t = np.linspace(0, 1, 200)
    cubic = (1 - 2 * t + 3 * t ** 2 - t ** 3)[:, None]
    seg = np.zeros(200, int)
    # Third differences of a cubic are constant, so only D1/D2 move it: with l1 = l2 = 0 it is reproduced.
    out = tp.whittaker_smooth(cubic, np.ones(200), seg, np.array([0.0, 0.0, 50.0]))
    d3 = np.diff(cubic[:, 0], 3)
    assert np.abs(np.diff(out[:, 0], 3) - d3).max() < 1e-6
    noisy = np.sin(6 * t)[:, None] + np.random.default_rng(1).normal(0, 0.05, (200, 1))
    smooth = tp.whittaker_smooth(noisy, np.ones(200), seg, np.array([0.0, 2.0, 10.0]))
    assert np.abs(np.diff(smooth[:, 0], 3)).mean() < 0.05 * np.abs(np.diff(noisy[:, 0], 3)).mean()
    assert np.abs(smooth[:, 0] - np.sin(6 * t)).mean() < np.abs(noisy[:, 0] - np.sin(6 * t)).mean()


def test_segments_do_not_leak_and_one_frame_segments_are_kept():
    y = np.r_[np.zeros(30), np.ones(30), [5.0]][:, None]
    seg = np.repeat([0, 1, 2], [30, 30, 1])
    out = tp.whittaker_smooth(y, np.ones(61), seg, np.array([1.0, 10.0, 100.0]))
    np.testing.assert_allclose(out[:, 0], y[:, 0], atol=1e-9)
    assert tp.whittaker_smooth(np.zeros((0, 3)), np.zeros(0), np.zeros(0, int), np.ones(3)).shape == (0, 3)
    with pytest.raises(ValueError, match="non-finite"):
        tp.whittaker_smooth(np.full((4, 1), np.nan), np.ones(4), np.zeros(4, int), np.ones(3))


def test_low_weight_frames_follow_their_neighbours():
    y = np.zeros((41, 1))
    y[20] = 10.0          # an outlier with a tiny weight
    w = np.ones(41)
    w[20] = 0.01
    out = tp.whittaker_smooth(y, w, np.zeros(41, int), np.array([0.0, 2.0, 10.0]))
    assert abs(out[20, 0]) < 0.2


def test_cut_detection_box_jump_track_change_betas_jump_and_video_boundary():
    n = 12
    vids = np.array(["a"] * 8 + ["b"] * 4)
    boxes = np.tile([100.0, 0.0, 200.0, 300.0], (n, 1))
    boxes[4:] += [150.0, 0, 150.0, 0]          # jump by half the box height at frame 4
    boxes[5] = np.nan                          # no signer at frame 5: compared to frame 4 afterwards
    tracks = np.zeros(n, int)
    tracks[10:] = 1                            # a new track in video b
    betas = np.zeros((n, 10))
    betas[7] = 3.0                             # a shape jump at frame 7
    valid = np.ones(n, bool)
    seg = sm.segment_ids(vids, boxes, tracks, betas, valid, cut_threshold=0.35, betas_cut_threshold=1.5)
    assert seg.tolist() == [0, 0, 0, 0, 1, 1, 1, 2, 0, 0, 1, 1]


def smooth_case(body_model, n=90, seed=0):
    """A signer whose parameters are a smooth motion plus white noise; hands table aligned."""
    body, hands, truth = make_case(body_model, n=n, seed=seed, max_twist=0.3)
    t = np.arange(n)[:, None]
    rng = np.random.default_rng(seed)
    # Replace the random per-frame poses by a smooth motion + noise, so that smoothing has something to find.
    clean = {}
    for name, width, amp in (("global_orient", 3, 0.1), ("body_pose", 63, 0.3), ("transl", 3, 0.05)):
        base = schemas.column_to_numpy(body, name, np.float64).reshape(n, width)[:1]
        phase = rng.uniform(0, 6, width)
        clean[name] = base + amp * np.sin(2 * np.pi * t / 45 + phase)
        body = set_column(body, name, (clean[name] + rng.normal(0, 0.03 * amp / 0.1, clean[name].shape)).astype(np.float32))
    body = set_column(body, "betas", np.repeat(schemas.column_to_numpy(body, "betas")[:1], n, axis=0))
    aligned = run_operator(al.AlignOperator, body_model, {"body": body, "hands": hands})
    refined = fill_table("refined", n, {c: aligned.column(c) for c in aligned.schema.names})
    return refined, clean


def test_operator_smooths_rotations_in_so3_and_keeps_the_schema(body_model):
    refined, clean = smooth_case(body_model)
    out = run_operator(sm.SmoothOperator, body_model, {"refined": refined, "detections": make_detections(90)})
    assert out.num_rows == 90 and set(out.column("segment_id").to_pylist()) == {0}
    bp_in = schemas.column_to_numpy(refined, "body_pose", np.float64)
    bp_out = schemas.column_to_numpy(out, "body_pose", np.float64)
    # Less jitter (third differences) and closer to the clean motion, measured on rotation matrices.
    def jitter(bp):
        r = rotvec_to_rotmat(torch.from_numpy(bp[:, :15]))  # body joints up to the neck
        return float(torch.diff(r, n=3, dim=0).abs().mean())
    assert jitter(bp_out) < 0.2 * jitter(bp_in)
    err = lambda bp: float(geodesic_distance(rotvec_to_rotmat(torch.from_numpy(bp[:, :15])),
                                             rotvec_to_rotmat(torch.from_numpy(clean["body_pose"].reshape(90, 21, 3)[:, :15]))).mean())
    assert err(bp_out) < err(bp_in)
    # The forearms carry the smoothed wrist orientation with no wrist twist.
    twist = np.stack([out.column(f"{s}_wrist_twist_rad").to_numpy() for s in SIDES], 1)
    assert np.abs(twist).max() < 1e-4
    for c in ("betas", "expression", "left_hand_pose", "transl"):
        assert np.isfinite(schemas.column_to_numpy(out, c)).all()


def test_rotations_near_pi_and_sign_flips_are_smoothed_continuously(body_model):
    """Axis-angle jumps from +pi to -pi are the same rotation; the 6D smoother must not average them to zero."""
    refined, _ = smooth_case(body_model, n=30)
    angles = np.pi - 0.02 + 0.04 * (np.arange(30) % 2)          # crosses pi every frame
    rotvec = np.stack([Rotation.from_rotvec([a, 0, 0]).as_rotvec() for a in angles])
    refined = set_column(refined, "global_orient", rotvec.astype(np.float32))
    out = run_operator(sm.SmoothOperator, body_model, {"refined": refined, "detections": make_detections(30)})
    go = rotvec_to_rotmat(torch.from_numpy(schemas.column_to_numpy(out, "global_orient", np.float64)))
    ref = rotvec_to_rotmat(torch.tensor([np.pi, 0, 0], dtype=torch.float64))
    assert float(geodesic_distance(go, ref).max()) < 0.03
    assert bool(is_rotation_matrix(go).all())


def test_fallback_weighs_less_missing_weighs_nothing_and_cuts_split(body_model):
    refined, _ = smooth_case(body_model, n=40)
    src = np.array(["hand_estimator"] * 40, dtype=object)
    src[10] = "body_fallback"
    src[12] = "interpolated"
    valid = np.ones(40, bool)
    valid[20] = False
    refined = set_column(refined, "left_hand_source", src.tolist())
    refined = set_column(refined, "body_valid", valid)
    w = sm.frame_weights(refined, smoother_alone())
    assert set(w) == set(sm.GROUPS)
    assert 0 < w["left_hand"][10] < w["left_hand"][9] and w["left_hand"][12] == 0 and w["body"][20] == 0
    assert w["jaw"][20] == 0 and w["expression"][5] == w["body"][5]
    boxes = np.tile([200.0, 40.0, 440.0, 470.0], (40, 1))
    boxes[25:] += 300.0
    out = run_operator(sm.SmoothOperator, body_model, {"refined": refined, "detections": make_detections(40, boxes)})
    assert out.column("segment_id").to_pylist() == [0] * 25 + [1] * 15
    assert out.column("smoothing_weight").to_numpy()[20] == 0


def gap_case(body_model, n, gaps, fps=30.0):
    """A still signer (frame 0 of smooth_case) at a constant depth of 2.5 m moving sideways at 1 cm/frame; the
    frames in `gaps` have no body (body_valid False and, as align writes them, rest-pose placeholder values)."""
    refined, _ = smooth_case(body_model, n=n)
    refined = refined.take([0] * n)
    refined = set_column(refined, "frame_index", np.arange(n, dtype=np.int32))
    refined = set_column(refined, "timestamp_s", np.arange(n) / fps)
    transl = np.column_stack([0.01 * np.arange(n), np.full(n, 0.2), np.full(n, 2.5)])
    valid = np.ones(n, bool)
    for rows in gaps:
        valid[rows] = False
        transl[rows] = 0.0
    refined = set_column(refined, "transl", transl.astype(np.float32))
    refined = set_column(refined, "body_valid", valid)
    for name in ("global_orient", "body_pose"):
        values = schemas.column_to_numpy(refined, name, np.float64).reshape(n, -1).copy()
        values[~valid] = 0.0
        refined = set_column(refined, name, values.astype(np.float32))
    return refined


@pytest.mark.parametrize("lambdas", [np.array([0.0, 2.0, 10.0]), np.array([0.0, 4.0, 20.0]),
                                     np.array([0.0, 200.0, 1000.0]), np.array([0.0, 0.0, 5.0])])
def test_gaps_of_15_and_30_frames_follow_the_line_through_their_neighbours(lambdas):
    """Zero weight and no value (NaN) inside the gaps; a constant and a linear signal."""
    n = 150
    t = np.arange(n, dtype=float)
    y = np.column_stack([np.full(n, 2.5), 0.3 + 0.01 * t])
    w = np.ones(n)
    gaps = [slice(30, 45), slice(80, 110)]
    for g in gaps:
        w[g], y[g] = 0.0, np.nan
    out = tp.whittaker_smooth(y, w, np.zeros(n, int), lambdas)
    line = np.column_stack([np.full(n, 2.5), 0.3 + 0.01 * t])
    for g in gaps:
        assert np.all(np.abs(out[g] - line[g]) <= 0.02 * np.abs(line[g])), (g, out[g] - line[g])


def test_body_gaps_are_filled_not_pulled_to_the_placeholder_and_long_ones_cut(body_model):
    n = 200
    # A 15- and a 30-frame gap inside, a 45-frame one (longer than smooth.max_gap_s = 1 s) and one at the end.
    gaps = [slice(20, 35), slice(60, 90), slice(120, 165), slice(190, 200)]
    refined = gap_case(body_model, n, gaps)
    out = run_operator(sm.SmoothOperator, body_model, {"refined": refined, "detections": make_detections(n)})
    transl = schemas.column_to_numpy(out, "transl", np.float64)
    for g in gaps[:2]:
        np.testing.assert_allclose(transl[g, 2], 2.5, rtol=0.02)
        x = 0.01 * np.arange(n)[g]
        assert np.all(np.abs(transl[g, 0] - x) <= 0.02 * np.abs(x))
    seg = np.asarray(out.column("segment_id").to_pylist())
    assert len(set(seg[:120])) == 1                    # the short gaps do not cut
    assert seg[119] != seg[120] != seg[165] and seg[165] != seg[119] and seg[189] != seg[190]
    # The long gap and the trailing one are left as they are (no evidence, nothing to interpolate between).
    np.testing.assert_array_equal(transl[120:165], 0.0)
    np.testing.assert_array_equal(transl[190:], 0.0)


def test_rotations_inside_gaps_do_not_flip(body_model):
    """The pelvis turns steadily by 2 deg/frame about the vertical; inside a 30-frame gap (60 deg of turn) the
    smoothed rotation stays on its way: no flip, steps close to the true 2 deg."""
    n = 120
    refined = gap_case(body_model, n, [slice(40, 70)])
    base = Rotation.from_rotvec(schemas.column_to_numpy(refined, "global_orient", np.float64)[0])
    true = Rotation.from_rotvec(np.outer(np.radians(2.0) * np.arange(n), [0.0, 1.0, 0.0])) * base
    go = true.as_rotvec()
    go[40:70] = 0.0                                   # the placeholder align writes
    refined = set_column(refined, "global_orient", go.astype(np.float32))
    out = run_operator(sm.SmoothOperator, body_model, {"refined": refined, "detections": make_detections(n)})
    got = Rotation.from_rotvec(schemas.column_to_numpy(out, "global_orient", np.float64))
    steps = np.degrees((got[1:] * got[:-1].inv()).magnitude())
    assert steps[38:71].max() < 3.0 and steps[38:71].min() > 1.0, steps[38:71]
    assert np.degrees((got[40:70] * true[40:70].inv()).magnitude()).max() < 5.0


@pytest.mark.parametrize("group", sm.GROUPS)
def test_cutoff_hz_is_the_measured_minus_3_db_point(group):
    lambdas = smoother_alone().group_lambdas()[group]
    fps, n = 30.0, 3000
    f = tp.cutoff_hz(lambdas, fps)
    assert 0.5 < f < 6.0
    t = np.arange(n) / fps
    y = np.sin(2 * np.pi * f * t)[:, None]
    out = tp.whittaker_smooth(y, np.ones(n), np.zeros(n, int), lambdas)
    inner = slice(500, n - 500)                        # far from the segment ends
    gain = np.sqrt((out[inner, 0] ** 2).mean() / (y[inner, 0] ** 2).mean())
    assert gain == pytest.approx(1 / np.sqrt(2), rel=0.01)
    # Per-frame lambdas scale it with the frame rate (smooth_tables scales them back: frame_rate_scale); the
    # velocity term alone has its own.
    assert tp.cutoff_hz(lambdas, 60.0) == pytest.approx(2 * f)
    assert tp.cutoff_hz(np.array([1.0, 0.0, 0.0]), 30.0) == pytest.approx(3.13, abs=0.01)


def test_caller_weights_replace_the_frame_weights(body_model):
    """The per-frame data-weight input other stages can feed: a zero weight makes a frame a gap."""
    n = 60
    refined = gap_case(body_model, n, [])
    transl = schemas.column_to_numpy(refined, "transl", np.float64).copy()
    transl[30, 2] = 9.0                                # an outlier the caller knows about
    refined = set_column(refined, "transl", transl.astype(np.float32))
    w = np.ones(n)
    w[30] = 0.0
    cols = sm.smooth_tables(refined, make_detections(n), body_model, smoother_alone(), weights={"translation": w})
    assert abs(cols["transl"][30, 2] - 2.5) < 0.02
    with pytest.raises(ValueError, match="weights\\['nose'\\]"):
        sm.smooth_tables(refined, make_detections(n), body_model, smoother_alone(), weights={"nose": w})


def test_bad_input_keys_empty_one_frame(body_model):
    refined, _ = smooth_case(body_model, n=10)
    with pytest.raises(al.TableKeyError):
        run_operator(sm.SmoothOperator, body_model, {"refined": refined, "detections": make_detections(9)})
    with pytest.raises(ValueError, match="non-finite"):
        run_operator(sm.SmoothOperator, body_model, {"refined": set_column(refined, "betas", np.full((10, 10), np.inf)),
                                                     "detections": make_detections(10)})
    empty = run_operator(sm.SmoothOperator, body_model, {"refined": refined.slice(0, 0),
                                                         "detections": make_detections(10).slice(0, 0)})
    assert empty.num_rows == 0
    one = run_operator(sm.SmoothOperator, body_model, {"refined": refined.slice(3, 1),
                                                       "detections": make_detections(10).slice(3, 1)})
    np.testing.assert_allclose(schemas.column_to_numpy(one, "transl"), schemas.column_to_numpy(refined.slice(3, 1), "transl"),
                               atol=1e-6)


def test_per_segment_lambda_scale_equals_the_dense_solution_with_scaled_rows():
    rng = np.random.default_rng(1)
    seg = np.repeat([0, 1, 2], [25, 15, 20])
    y = rng.normal(size=(60, 3))
    w = rng.uniform(0.1, 1.0, 60)
    lambdas = np.array([0.0, 2.0, 10.0])
    scale = np.repeat([1.0, 0.1, 0.02], [25, 15, 20])
    out = tp.whittaker_smooth(y, w, seg, lambdas, scale)
    for k, (a, b) in enumerate(((0, 25), (25, 40), (40, 60))):
        part = dense_solution(y[a:b], w[a:b], seg[a:b], lambdas * scale[a])
        np.testing.assert_allclose(out[a:b], part, atol=1e-10)


def test_finger_noise_is_measured_through_the_motion_and_scales_the_lambdas():
    """White noise of 2 and of 7 degrees on smooth finger motion (parabolas cancel in a third difference; a slow
    sine nearly does): the MAD scale recovers each video's level, undetected frames and video boundaries are not
    counted, and the lambda factor is (sigma / reference)^2, capped at 1, configured where too few windows."""
    rng = np.random.default_rng(2)
    t = np.arange(120) / 30.0
    motion = 0.4 * np.sin(2 * np.pi * 0.7 * t)[:, None] + 0.1 * t[:, None] ** 2
    pose = np.concatenate([motion + np.deg2rad(2.0) * rng.normal(size=(120, 45)),
                           motion + np.deg2rad(7.0) * rng.normal(size=(120, 45)),
                           motion[:10] + np.deg2rad(7.0) * rng.normal(size=(10, 45))])
    vids = np.repeat(["a", "b", "c"], [120, 120, 10])
    detected = np.ones(250, bool)
    detected[30:40] = False
    sigma, windows = fn.finger_noise_deg(pose, detected, vids)
    assert abs(sigma[0] - 2.0) < 0.25 and abs(sigma[150] - 7.0) < 0.7, (sigma[0], sigma[150])
    assert windows[0] == 117 - 13 and windows[150] == 117 and windows[-1] == 7
    scale = fn.hand_noise_scale(sigma, windows, 7.0)
    np.testing.assert_allclose(scale[0], (sigma[0] / 7.0) ** 2)
    assert scale[150] == pytest.approx(min(1.0, (sigma[150] / 7.0) ** 2))
    assert scale[-1] == 1.0                                    # 7 windows < MIN_NOISE_WINDOWS: as configured
    assert fn.hand_noise_scale(np.array([0.01]), np.array([50]), 7.0)[0] == fn.MIN_NOISE_SCALE


def test_hand_noise_adaptive_smooths_a_quiet_hand_less(body_model):
    """Fingers moving at 2.5 Hz with 1-degree jitter: adaptive weights keep the motion, the configured ones (made
    for 7 degrees of noise) flatten it."""
    refined, _ = smooth_case(body_model, n=60, seed=5)
    aligned = refined
    rng = np.random.default_rng(5)
    t = np.arange(60) / 30.0
    clean = 0.3 * np.sin(2 * np.pi * 2.5 * t)[:, None] * np.ones((1, 45))      # a handshape change at 2.5 Hz
    quiet = clean + np.deg2rad(1.0) * rng.normal(size=(60, 45))
    for side in SIDES:
        aligned = set_column(aligned, f"{side}_hand_pose", quiet.reshape(60, 15, 3).astype(np.float32))
    assert (aligned.column("right_hand_source").to_numpy(zero_copy_only=False) == "hand_estimator").mean() > 0.8
    det = make_detections(60)
    out = {flag: run_operator(sm.SmoothOperator, body_model, {"refined": aligned, "detections": det},
                              smooth={"hand_noise_adaptive": flag}) for flag in (True, False)}
    err = {flag: np.abs(schemas.column_to_numpy(t, "right_hand_pose", np.float64).reshape(60, 45) - clean).mean()
           for flag, t in out.items()}
    raw = np.abs(quiet - clean).mean()
    # Adaptive: the motion kept, about the noise left; configured (for 7 degrees): the 2.5 Hz motion flattened.
    assert err[True] < 0.5 * err[False] and err[True] < 1.5 * raw, (err, raw)


def test_arm_noise_is_measured_on_the_shoulders_and_elbows_only():
    """White noise of 0.5 degrees on the shoulders and elbows over a motion that a third difference (nearly)
    cancels, 5 degrees on every other body joint: the MAD scale recovers the arms' 0.5 per video (the legs and the
    spine are not counted), and the lambda factor is (sigma / reference)^2, never above 1."""
    rng = np.random.default_rng(4)
    t = np.arange(150) / 30.0
    motion = 0.4 * np.sin(2 * np.pi * 0.7 * t)[:, None, None] + 0.1 * t[:, None, None] ** 2
    arms = list(SHOULDER_BODY_ROWS) + list(ELBOW_BODY_ROWS)
    pose = np.broadcast_to(motion, (150, 21, 3)) + np.deg2rad(5.0) * rng.normal(size=(150, 21, 3))
    pose[:, arms] = motion + np.deg2rad(0.5) * rng.normal(size=(150, 4, 3))
    pose = np.concatenate([pose, pose[:, :, ::-1] * 0.5])          # a second video, same arm noise / 2
    vids = np.repeat(["a", "b"], 150)
    sigma, windows = fn.arm_noise_deg(pose, np.ones(300, bool), vids)
    assert abs(sigma[0] - 0.5) < 0.06 and abs(sigma[-1] - 0.25) < 0.04, (sigma[0], sigma[-1])
    assert windows[0] == windows[-1] == 147
    scale = fn.noise_lambda_scale(sigma, windows, 3.0)
    np.testing.assert_allclose(scale, np.maximum((sigma / 3.0) ** 2, fn.MIN_NOISE_SCALE))
    assert fn.noise_lambda_scale(np.array([4.0]), np.array([50]), 3.0)[0] == 1.0


def quiet_body_case(body_model, noise_deg: float, n: int = 90, seed: int = 6):
    """The refined table of a signer whose arms swing at 2.5 Hz (fast signing), every body joint with white noise of
    noise_deg."""
    body, hands, _ = make_case(body_model, n=n, seed=seed, max_twist=0.3)
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 30.0
    clean = np.repeat(schemas.column_to_numpy(body, "body_pose", np.float64).reshape(n, 21, 3)[:1], n, axis=0)
    arms = list(SHOULDER_BODY_ROWS) + list(ELBOW_BODY_ROWS)
    clean[:, arms] += 0.3 * np.sin(2 * np.pi * 2.5 * t[:, None, None] + rng.uniform(0, 6, (1, 4, 3)))
    body = set_column(body, "body_pose", (clean + np.deg2rad(noise_deg) * rng.normal(size=clean.shape))
                      .reshape(n, 63).astype(np.float32))
    body = set_column(body, "betas", np.repeat(schemas.column_to_numpy(body, "betas")[:1], n, axis=0))
    aligned = run_operator(al.AlignOperator, body_model, {"body": body, "hands": hands})
    return fill_table("refined", n, {c: aligned.column(c) for c in aligned.schema.names})


def test_body_noise_adaptive_keeps_the_fast_arm_motion_of_a_quiet_body_estimator(body_model):
    """Arms swinging at 2.5 Hz with 0.3 degrees of jitter: the adaptive weights keep the shoulders' swing, the
    configured ones (made for the synthetic estimator's 3 degrees) flatten it; at 5 degrees of jitter (above the
    reference) both are the configured smoother, to the bit. (The elbows are re-solved for the smoothed wrist
    orientations afterwards, which the hand's weights smooth: the shoulders show the body weights alone.)"""
    arms = list(SHOULDER_BODY_ROWS)
    det = make_detections(90)
    for noise_deg in (0.3, 5.0):
        refined = quiet_body_case(body_model, noise_deg)
        out = {flag: run_operator(sm.SmoothOperator, body_model, {"refined": refined, "detections": det},
                                  smooth={"body_noise_adaptive": flag}) for flag in (True, False)}
        pose = {flag: schemas.column_to_numpy(t, "body_pose", np.float64).reshape(90, 21, 3)[:, arms]
                for flag, t in out.items()}
        if noise_deg > sm.SmoothConfig().body_reference_noise_deg:
            for column in ("body_pose", "global_orient", "transl", "camera_weak_perspective"):
                np.testing.assert_array_equal(schemas.column_to_numpy(out[True], column),
                                              schemas.column_to_numpy(out[False], column))
            continue
        # Against the smoother's input (a 0.3-degree jitter leaves it within a hair of its motion): the swing
        # kept, not flattened.
        given = schemas.column_to_numpy(refined, "body_pose", np.float64).reshape(90, 21, 3)[:, arms]
        moved = {flag: float(np.abs(p - given).mean()) for flag, p in pose.items()}
        assert moved[True] < moved[False] / 3 and moved[True] < np.deg2rad(1.0), moved


def test_wrists_take_the_image_pass_scale_when_the_pass_turns_them():
    """refine.joints = arms with the image pass: the pass turns the wrists onto the hand landmarks with its own
    temporal terms, so the smoother's wrist weights are the hand's x image_pass_temporal_scale; otherwise the
    hand's."""
    from tamaththul3d.operators.refine import RefineConfig

    cfg = sm.SmoothConfig()
    arms = sm.SmoothSettings.from_config(cfg, refine=RefineConfig(joints="arms")).group_lambdas()
    np.testing.assert_allclose(arms["left_wrist"], arms["left_hand"] * cfg.image_pass_temporal_scale)
    for settings in (sm.SmoothSettings.from_config(cfg, refine=RefineConfig(joints="shoulders")),
                     sm.SmoothSettings.from_config(sm.SmoothConfig(image_pass=False),
                                                   refine=RefineConfig(joints="arms"))):
        lam = settings.group_lambdas()
        np.testing.assert_array_equal(lam["right_wrist"], lam["right_hand"])


def test_the_passes_are_the_ones_the_settings_and_the_evidence_ask_for():
    table = pyarrow.table({"x": [1]})
    on = sm.SmoothSettings.from_config()
    assert sm.smoothing_passes(on, table, table) == [sm.whittaker_pass, sm.arm_image_pass, sm.finger_pass]
    assert sm.smoothing_passes(on, None, table) == [sm.whittaker_pass, sm.finger_pass]
    assert sm.smoothing_passes(on, table, None) == [sm.whittaker_pass, sm.arm_image_pass]
    off = sm.SmoothSettings.from_config(sm.SmoothConfig(image_pass=False, finger_pass=False))
    assert sm.smoothing_passes(off, table, table) == [sm.whittaker_pass]
