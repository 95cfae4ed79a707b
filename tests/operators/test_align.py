"""operators.align: conversion, mirroring, forearm alignment invariants, fallback, bad input.

The tables are built here from a known ground truth: the body estimator sees the arm without the forearm's
pronation (its elbow has no twist), the hand estimator sees the true wrist rotation. So plain substitution puts
the pronation at the wrist (a broken wrist) and the alignment must move it to the elbow.
"""
from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pytest
import torch
from scipy.spatial.transform import Rotation

from tamaththul3d import schemas
from tamaththul3d.kinematics.fk import local_to_global
from tamaththul3d.kinematics.rotations import (
    geodesic_distance, projection_twist_angle, rotvec_to_rotmat, swing_twist, twist_angle,
)
from tamaththul3d.operators.fit import indices as ix
from tamaththul3d.operators.fit import arm_chain as ac
from tamaththul3d.operators import align as al

from geometry_cases import SIDES, aligned_wrist_glob, make_case, run_operator, set_column, table_arm_points


def run_align(body_model, body, hands, hand=None, **align):
    sections = {**({"align": align} if align else {}), **({"hand": hand} if hand else {})}
    return run_operator(al.AlignOperator, body_model, {"body": body, "hands": hands}, **sections)


def random_rotmats(shape, dtype, seed):
    r = Rotation.random(int(np.prod(shape)), random_state=seed).as_matrix()
    return torch.as_tensor(r.reshape(*shape, 3, 3), dtype=dtype)


# ---------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("method", al.FOREARM_METHODS)
@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-9), (torch.float32, 1e-5)])
def test_solve_forearm_makes_the_wrist_global_rotation_exact(method, dtype, tol):
    sh, el, wr, target = (random_rotmats((500,), dtype, s) for s in range(4))
    axes = torch.nn.functional.normalize(torch.randn(500, 3, dtype=dtype, generator=torch.Generator().manual_seed(4)), dim=-1)
    elbow, wrist = al.solve_forearm(sh, el, wr, target, axes, method)
    err = geodesic_distance(sh @ elbow @ wrist, target)
    assert err.dtype == dtype and float(err.max()) < tol


@pytest.mark.parametrize("method", al.FOREARM_METHODS)
def test_both_methods_turn_only_the_forearm_and_keep_positions(method):
    dtype = torch.float64
    sh, el, wr, target = (random_rotmats((300,), dtype, s) for s in range(10, 14))
    axes = torch.nn.functional.normalize(torch.randn(300, 3, dtype=dtype, generator=torch.Generator().manual_seed(1)), dim=-1)
    elbow, wrist = al.solve_forearm(sh, el, wr, target, axes, method)
    # The elbow changed by a rotation about the forearm axis only, so the wrist (elbow + G R f L) does not move.
    forearm_before = (sh @ el @ axes[..., None])[..., 0]
    forearm_after = (sh @ elbow @ axes[..., None])[..., 0]
    assert torch.allclose(forearm_before, forearm_after, atol=1e-12)
    naive = al.substitute_wrist(sh, el, target)      # R_rel, the wrist's relative rotation
    delta = el.transpose(-1, -2) @ elbow
    if method == "swing_twist":
        # The wrist keeps no twist: the forearm carries the quaternion twist of the naive wrist rotation.
        assert float(twist_angle(wrist, axes).abs().max()) < 1e-9
        torch.testing.assert_close(twist_angle(delta, axes), twist_angle(naive, axes), atol=1e-9, rtol=0)
    else:
        # Eq. 5: the forearm turns by the axis-angle projection of R_rel onto f.
        torch.testing.assert_close(projection_twist_angle(delta, axes), projection_twist_angle(naive, axes),
                                   atol=1e-9, rtol=0)


def test_methods_differ_as_documented_for_60_deg_swing_and_90_deg_twist():
    """R_rel = swing(60 deg) twist(90 deg): the paper's projection moves 80.9 deg to the forearm and leaves 9.1 deg
    of twist at the wrist; the quaternion swing-twist moves all 90 deg."""
    f = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    rel = torch.from_numpy(Rotation.from_rotvec([0, math.radians(60), 0]).as_matrix()
                           @ Rotation.from_rotvec([math.radians(90), 0, 0]).as_matrix())
    eye = torch.eye(3, dtype=torch.float64)
    for method, forearm_deg, wrist_deg in (("paper", 80.928, 9.072), ("swing_twist", 90.0, 0.0)):
        elbow, wrist = al.solve_forearm(eye, eye, eye, rel, f, method)
        assert math.degrees(float(twist_angle(elbow, f))) == pytest.approx(forearm_deg, abs=1e-2)
        assert math.degrees(float(twist_angle(wrist, f))) == pytest.approx(wrist_deg, abs=1e-2)
        assert float(geodesic_distance(elbow @ wrist, rel)) < 1e-12


@pytest.mark.parametrize("method", al.FOREARM_METHODS)
def test_twist_limit_keeps_a_flipped_palm_out_of_forearm_and_wrist(method):
    """A hand estimator that flips the palm by 180 deg about the forearm: the forearm turns at most to the limit and
    the excess is dropped (not put at the wrist)."""
    dtype = torch.float64
    n = 200
    sh, el, wr = (random_rotmats((n,), dtype, s) for s in range(40, 43))
    axes = torch.nn.functional.normalize(torch.randn(n, 3, dtype=dtype, generator=torch.Generator().manual_seed(5)),
                                         dim=-1)
    # The body's elbow without twist (so theta_body = 0); the target: the body's hand turned by 100-180 deg.
    (el, _), (wr, _) = swing_twist(el, axes), swing_twist(wr, axes)   # the body's wrist without twist too
    turn = torch.linspace(math.radians(100), math.radians(179), n, dtype=dtype)
    target = sh @ el @ rotvec_to_rotmat(turn[:, None] * axes) @ wr
    limit = math.radians(90)
    elbow, wrist = al.solve_forearm(sh, el, wr, target, axes, method, twist_limit_rad=limit)
    assert float(twist_angle(elbow, axes).abs().max()) <= limit + 1e-9
    unlimited_elbow, unlimited_wrist = al.solve_forearm(sh, el, wr, target, axes, method)
    assert float(twist_angle(unlimited_elbow, axes).abs().max()) > math.radians(150)
    # The wrist is what it would be without the limit: the excess went nowhere.
    torch.testing.assert_close(wrist, unlimited_wrist, atol=1e-12, rtol=0)
    # Positions still do not move, and below the limit nothing changes.
    torch.testing.assert_close((sh @ elbow @ axes[..., None]), (sh @ el @ axes[..., None]), atol=1e-12, rtol=0)
    small = sh @ el @ rotvec_to_rotmat(0.5 * axes) @ wr
    a = al.solve_forearm(sh, el, wr, small, axes, method, twist_limit_rad=limit)
    b = al.solve_forearm(sh, el, wr, small, axes, method)
    torch.testing.assert_close(a[0], b[0], atol=1e-12, rtol=0)


@pytest.mark.parametrize("method", al.FOREARM_METHODS)
def test_solve_forearm_matches_a_per_frame_scipy_twin(method):
    """Per frame with scipy: swing_twist: twist = normalize((v.f) f, w) of the quaternion (x, y, z, w); paper:
    twist = exp((log(R_rel) . f) f)."""
    sh, el, wr, target = (random_rotmats((50,), torch.float64, s) for s in range(20, 24))
    axes = torch.nn.functional.normalize(torch.randn(50, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2)), dim=-1)
    elbow, wrist = al.solve_forearm(sh, el, wr, target, axes, method)
    for i in range(50):
        rel = (sh[i] @ el[i]).T @ target[i]
        f = axes[i].numpy()
        if method == "swing_twist":
            q = Rotation.from_matrix(rel.numpy()).as_quat()
            tq = np.r_[np.dot(q[:3], f) * f, q[3]]
            tw = Rotation.from_quat(tq / np.linalg.norm(tq)).as_matrix()
        else:
            tw = Rotation.from_rotvec(np.dot(Rotation.from_matrix(rel.numpy()).as_rotvec(), f) * f).as_matrix()
        np.testing.assert_allclose(elbow[i].numpy(), el[i].numpy() @ tw, atol=1e-10)
        np.testing.assert_allclose(wrist[i].numpy(), tw.T @ rel.numpy(), atol=1e-10)


def test_solve_forearm_rejects_non_rotation_matrices():
    sh, el, wr, target = (random_rotmats((4,), torch.float64, s) for s in range(4))
    axes = torch.tensor([[1.0, 0, 0]] * 4, dtype=torch.float64)
    with pytest.raises(ValueError, match="not proper rotations"):
        al.solve_forearm(sh, el * 1.5, wr, target, axes)
    reflected = target.clone()
    reflected[:, 0] *= -1
    with pytest.raises(ValueError, match="target_wrist_glob_rotmats"):
        al.solve_forearm(sh, el, wr, reflected, axes)
    with pytest.raises(ValueError, match="unknown forearm method"):
        al.solve_forearm(sh, el, wr, target, axes, "other")


@pytest.mark.parametrize("method", al.FOREARM_METHODS)
@pytest.mark.parametrize("mirrored,convention", [(True, "flat"), (False, "mean_relative")])
def test_operator_invariants_from_tables(body_model, method, mirrored, convention):
    body, hands, truth = make_case(body_model, mirrored=mirrored, convention=convention)
    # The random test arms are not anatomical (elbow twists beyond 90 deg): the twist limit off, the exact case.
    out = run_align(body_model, body, hands, forearm=method, forearm_twist_limit_deg=180.0)
    assert out.num_rows == body.num_rows
    # Wrist global rotation == the hand estimator's, through float32 storage.
    err = geodesic_distance(torch.from_numpy(aligned_wrist_glob(out)), torch.from_numpy(truth["target"]))
    assert float(err.max()) < 1e-5
    # Conversion and mirroring recover the stored (mean-relative) finger poses.
    for s in SIDES:
        np.testing.assert_allclose(schemas.column_to_numpy(out, f"{s}_hand_pose"), truth["gt_hands"][s], atol=2e-6)
        assert set(out.column(f"{s}_hand_source").to_pylist()) == {"hand_estimator"}
    twist = np.stack([out.column(f"{s}_wrist_twist_rad").to_numpy() for s in SIDES], 1)
    if method == "swing_twist":
        assert np.abs(twist).max() < 1e-4
    # Elbow and wrist positions are those of the body estimator (both methods only turn the forearm).
    np.testing.assert_allclose(table_arm_points(out, truth), table_arm_points(body, truth), atol=1e-5)


def test_alignment_fixes_broken_wrists_that_plain_substitution_makes(body_model):
    body, hands, truth = make_case(body_model, n=200, seed=3, max_twist=1.5)
    out = run_align(body_model, body, hands)
    go = torch.from_numpy(schemas.column_to_numpy(body, "global_orient", np.float64))
    bp = torch.from_numpy(schemas.column_to_numpy(body, "body_pose", np.float64))
    glob = local_to_global(ac.local_arm_rotmats(go, bp), ix.ARM_TREE_PARENTS)
    local = ac.local_arm_rotmats(go, bp)
    naive = al.substitute_wrist(glob[:, [6, 7]], local[:, [8, 9]], torch.from_numpy(truth["target"]))
    naive_twist = twist_angle(naive, torch.from_numpy(truth["axes"])).numpy()
    limit = math.radians(45)
    assert (np.abs(naive_twist) > limit).mean() > 0.2
    # The naive wrist carries the unseen pronation (plus the body wrist's own small twist).
    assert np.corrcoef(naive_twist.ravel(), truth["twist"].ravel())[0, 1] > 0.95
    aligned_twist = np.stack([out.column(f"{s}_wrist_twist_rad").to_numpy() for s in SIDES], 1)
    assert (np.abs(aligned_twist) > limit).mean() == 0


def test_fallback_below_score_missing_or_not_finite(body_model):
    body, hands, truth = make_case(body_model, n=6)
    score = np.array([0.9, 0.1, 0.9, 0.9, 0.9, 0.9], np.float32)
    present = np.array([True, True, False, True, True, True])
    orient = schemas.column_to_numpy(hands, "right_global_orient").copy()
    orient[3] = np.nan
    hands = hands.set_column(hands.schema.get_field_index("right_score"), "right_score", pa.array(score))
    hands = hands.set_column(hands.schema.get_field_index("right_present"), "right_present", pa.array(present))
    i = hands.schema.get_field_index("right_global_orient")
    hands = hands.set_column(i, hands.schema.field(i), schemas.numpy_to_column(orient, hands.schema.field(i)))
    out = run_align(body_model, body, hands, hand={"max_gap_s": 0.0, "fallback_blend_s": 0.0}, min_hand_score=0.3)
    src = out.column("right_hand_source").to_pylist()
    assert src == ["hand_estimator", "body_fallback", "body_fallback", "body_fallback", "hand_estimator",
                   "hand_estimator"]
    fb = np.array([1, 2, 3])
    np.testing.assert_allclose(schemas.column_to_numpy(out, "right_hand_pose")[fb],
                               schemas.column_to_numpy(body, "right_hand_pose")[fb])
    # The body's own wrist is kept where it falls back.
    np.testing.assert_allclose(schemas.column_to_numpy(out, "body_pose")[fb, 20],
                               schemas.column_to_numpy(body, "body_pose")[fb, 20], atol=1e-6)
    assert out.column("right_hand_score").to_numpy()[3] == 0  # not finite counts as not present
    assert out.column("left_hand_source").to_pylist() == ["hand_estimator"] * 6


def test_non_finite_body_is_flagged_invalid_never_aligned(body_model):
    body, hands, _ = make_case(body_model, n=5)
    bp = schemas.column_to_numpy(body, "body_pose").copy()
    bp[2, 3, 1] = np.inf
    i = body.schema.get_field_index("body_pose")
    body = body.set_column(i, body.schema.field(i), schemas.numpy_to_column(bp, body.schema.field(i)))
    out = run_align(body_model, body, hands)
    assert out.column("body_valid").to_pylist() == [True, True, False, True, True]
    assert out.column("left_hand_source").to_pylist()[2] == "missing"
    assert np.isfinite(schemas.column_to_numpy(out, "body_pose")).all()
    assert np.all(schemas.column_to_numpy(out, "body_pose")[2] == 0)


def test_one_body_shape_per_signer_segment(body_model):
    """Per-frame betas that jitter about one signer's shape, then a cut to another signer: every frame of a segment
    takes the median over the segment's valid frames (the invalid ones, here most of the first segment, do not
    count), so a file that bakes one shape per video reproduces each segment's joints; `frame` keeps the estimator's
    betas; an unknown mode is refused."""
    body, hands, _ = make_case(body_model, n=40, seed=5)
    rng = np.random.default_rng(5)
    signer_a, signer_b = np.zeros(10), np.zeros(10)
    signer_b[0] = 3.0                                                     # a jump well beyond the cut threshold
    betas = np.where(np.arange(40)[:, None] < 20, signer_a, signer_b) + rng.normal(0.0, 0.05, (40, 10))
    betas[:12, 1] += 1.0                                                  # frames 0-11: invalid, another shape
    valid = np.arange(40) >= 12
    body = set_column(set_column(body, "betas", betas.astype(np.float32)), "body_valid", valid.tolist())
    out = run_align(body_model, body, hands)
    np.testing.assert_array_equal(out.column("signer_segment").to_numpy(), (np.arange(40) >= 20).astype(int))
    got = schemas.column_to_numpy(out, "betas", np.float64)
    stored = schemas.column_to_numpy(body, "betas", np.float64)
    for rows, use in ((slice(0, 20), slice(12, 20)), (slice(20, 40), slice(20, 40))):
        np.testing.assert_allclose(got[rows], np.broadcast_to(np.median(stored[use], axis=0), got[rows].shape),
                                   atol=1e-7)
    assert abs(got[0, 1]) < 0.1                                            # not pulled to the invalid frames' +1
    per_frame = run_align(body_model, body, hands, shape="frame")
    np.testing.assert_array_equal(schemas.column_to_numpy(per_frame, "betas"), schemas.column_to_numpy(body, "betas"))
    with pytest.raises(ValueError, match="align.shape"):
        al.align_tables(body, hands, body_model, shape="video")


def test_bad_input_keys_conventions_empty_and_one_frame(body_model):
    body, hands, _ = make_case(body_model, n=5)
    with pytest.raises(al.TableKeyError, match="disagree at row 0"):
        shifted = hands.set_column(hands.schema.get_field_index("frame_index"), "frame_index",
                                   pa.array(np.arange(1, 6, dtype=np.int32)))
        run_align(body_model, body, shifted)
    with pytest.raises(al.TableKeyError, match="same frames"):
        run_align(body_model, body, hands.slice(0, 4))
    undeclared = hands.replace_schema_metadata({k: v for k, v in hands.schema.metadata.items()
                                                if k != b"hand_pose_convention"})
    with pytest.raises(schemas.SchemaError, match="hand_pose_convention"):
        run_align(body_model, body, undeclared)
    empty = run_align(body_model, body.slice(0, 0), hands.slice(0, 0))
    assert empty.num_rows == 0 and empty.schema.names == schemas.get("aligned").names
    one = run_align(body_model, body.slice(0, 1), hands.slice(0, 1))
    assert one.num_rows == 1


# ---------------------------------------------------------------------------------------------------------------
# Hand gaps
# ---------------------------------------------------------------------------------------------------------------

def test_hand_gap_plan_fills_short_holes_between_detections_of_one_video():
    # 30 fps; holes of 1, 3, 9, 10 and 20 frames between detections, a hole at the start and one at the end.
    pattern = "..HH.HH...HH.........HH..........HH....................HH..."
    detected = np.array([c == "H" for c in pattern])
    n = len(detected)
    plan = al.hand_gap_plan(detected, np.array(["v"] * n), np.arange(n) / 30.0, np.ones(n, bool), 0.3, 0.1)
    fill = plan["fill"]
    holes = {1: slice(4, 5), 3: slice(7, 10), 9: slice(12, 21), 10: slice(23, 33), 20: slice(35, 55)}
    for length, rows in holes.items():
        assert fill[rows].all() == (length <= 9) and fill[rows].any() == (length <= 9), length
    assert not fill[:2].any() and not fill[-3:].any()      # not between two detections
    np.testing.assert_allclose(plan["fraction"][7:10], [0.25, 0.5, 0.75])
    # A long hole is entered and left by a blend: 0.75, 0.5, 0.25 next to each detection, 0 in between.
    np.testing.assert_allclose(plan["weight"][23:33], [0.75, 0.5, 0.25, 0, 0, 0, 0, 0.25, 0.5, 0.75], atol=1e-9)
    assert plan["blend"][[23, 24, 25, 30, 31, 32, 57, 58, 59, 0, 1]].all() and not plan["blend"][26:30].any()
    # Not across a video boundary, and not into frames without a body.
    vids = np.array(["a"] * 5 + ["b"] * (n - 5))        # frame 4 sits before the boundary, 5 after it
    plan = al.hand_gap_plan(detected, vids, np.arange(n) / 30.0, np.ones(n, bool), 0.3, 0.1)
    assert not plan["fill"][4] and plan["fill"][7:10].all()
    eligible = np.ones(n, bool)
    eligible[8] = False
    plan = al.hand_gap_plan(detected, np.array(["v"] * n), np.arange(n) / 30.0, eligible, 0.3, 0.1)
    assert plan["fill"][[7, 9]].all() and not plan["fill"][8]


def _holes(hands: pa.Table, side: str, rows) -> pa.Table:
    present = hands.column(f"{side}_present").to_numpy(zero_copy_only=False).copy()
    present[rows] = False
    return hands.set_column(hands.schema.get_field_index(f"{side}_present"), f"{side}_present", pa.array(present))


@pytest.mark.parametrize("mirrored,convention", [(True, "flat"), (False, "mean_relative")])
def test_short_holes_are_filled_on_the_rotation_geodesic(body_model, mirrored, convention):
    body, hands, truth = make_case(body_model, n=30, seed=7, mirrored=mirrored, convention=convention,
                                   max_twist=0.6)
    rows = [10, 11, 12]           # a 3-frame hole between frames 9 and 13 (0.1 s at 30 fps)
    hands = _holes(_holes(hands, "left", rows), "right", rows)
    out = run_align(body_model, body, hands, forearm_twist_limit_deg=180.0)
    wrist = aligned_wrist_glob(out)
    means = {"left": body_model.hands_mean_left.reshape(15, 3), "right": body_model.hands_mean_right.reshape(15, 3)}
    for k, side in enumerate(SIDES):
        src = out.column(f"{side}_hand_source").to_pylist()
        assert src[9:14] == ["hand_estimator"] + ["interpolated"] * 3 + ["hand_estimator"]
        assert (out.column(f"{side}_hand_score").to_numpy()[rows] == 0).all()
        # The wrist's global rotation: scipy's Slerp between the two detections' targets.
        ends = Rotation.from_matrix(truth["target"][[9, 13], k])
        from scipy.spatial.transform import Slerp
        expected = Slerp([0, 1], ends)([0.25, 0.5, 0.75]).as_matrix()
        np.testing.assert_allclose(wrist[rows, k], expected, atol=2e-6)
        # Each finger rotation (full pose) on its own geodesic; not the linear blend of axis-angle vectors.
        pose = schemas.column_to_numpy(out, f"{side}_hand_pose", np.float64) + means[side]
        gt = truth["gt_hands"][side] + means[side]
        for j in range(15):
            fj = Slerp([0, 1], Rotation.from_rotvec(gt[[9, 13], j]))([0.25, 0.5, 0.75])
            got = Rotation.from_rotvec(pose[rows, j])
            assert (got.inv() * fj).magnitude().max() < 1e-5
        linear = gt[9] + 0.5 * (gt[13] - gt[9])
        assert (Rotation.from_rotvec(linear).inv() * Rotation.from_rotvec(pose[11])).magnitude().max() > 1e-3


def test_long_holes_fall_back_without_a_pop(body_model):
    """A still signer: the hand estimator's hand A, the body's own hand B. A hard switch jumps from A to B in one
    frame; the 0.1 s blend takes four steps of a quarter each, fingers and wrist."""
    body, hands, truth = make_case(body_model, n=40, seed=8, max_twist=0.6)
    still = [0] * 40
    body, hands = body.take(still), hands.take(still)
    for name in ("frame_index", "timestamp_s"):
        values = np.arange(40, dtype=np.int32) if name == "frame_index" else np.arange(40) / 30.0
        body, hands = set_column(body, name, values), set_column(hands, name, values)
    rows = list(range(10, 30))    # 20 frames: longer than max_gap_s, so the body's own hand
    hands = _holes(hands, "right", rows)

    def steps(blend_s):
        out = run_align(body_model, body, hands, hand={"fallback_blend_s": blend_s}, forearm_twist_limit_deg=180.0)
        src = np.array(out.column("right_hand_source").to_pylist())
        assert (src[rows] == "body_fallback").all()
        pose = schemas.column_to_numpy(out, "right_hand_pose", np.float64) + body_model.hands_mean_right.reshape(15, 3)
        r = Rotation.from_rotvec(pose.reshape(-1, 3)).as_matrix().reshape(40, 15, 3, 3)
        finger = geodesic_distance(torch.from_numpy(r[1:]), torch.from_numpy(r[:-1])).max(dim=1).values.numpy()
        wrist = aligned_wrist_glob(out)[:, 1]
        return finger, geodesic_distance(torch.from_numpy(wrist[1:]), torch.from_numpy(wrist[:-1])).numpy()

    hard_f, hard_w = steps(0.0)
    soft_f, soft_w = steps(0.1)
    for i in (9, 29):                      # the steps 9->10 and 29->30
        assert hard_f[i] > 0.1 and hard_w[i] > 0.01
        assert soft_f[i - 3:i + 4].max() < 0.3 * hard_f[i], (i, hard_f[i], soft_f[i - 3:i + 4])
        assert soft_w[i - 3:i + 4].max() < 0.3 * hard_w[i], (i, hard_w[i], soft_w[i - 3:i + 4])
