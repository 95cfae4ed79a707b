"""Synthetic ground truth that can show depth errors: MediaPipe-like world-landmark depth errors, and scenes where
the right index fingertip touches the chin or the left palm."""
from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from tamaththul3d import schemas
from tamaththul3d.kinematics.surface import part_vertex_ids
from tamaththul3d.operators.contact_metrics import surface_gaps, table_vertices
from tamaththul3d.synthetic import generate_sequence
from tamaththul3d.synthetic.motion import (
    CONTACT_GAP_TOLERANCE_M, CONTACT_RAMP_FRAMES, contact_sequence, contact_vertices,
)
from tamaththul3d.synthetic.observations import (
    MEDIAPIPE_LIKE_DEPTH, TORSO_PLANE_LANDMARKS, KeypointNoise, depth_errors, ground_truth_table, observe,
)


def test_depth_errors_pull_towards_the_torso_plane_with_noise_growing_with_distance():
    rng = np.random.default_rng(0)
    world = rng.normal(0.0, 0.3, (4000, 33, 3))
    plane = world[:, list(TORSO_PLANE_LANDMARKS), 2].mean(-1, keepdims=True)
    flat = depth_errors(world, 1.0, 0.0, np.random.default_rng(1))
    np.testing.assert_allclose(flat[..., 2], np.broadcast_to(plane, flat[..., 2].shape), atol=1e-12)
    np.testing.assert_array_equal(flat[..., :2], world[..., :2])
    half = depth_errors(world, 0.5, 0.0, np.random.default_rng(1))
    np.testing.assert_allclose(half[..., 2] - plane, 0.5 * (world[..., 2] - plane), atol=1e-12)
    noisy = depth_errors(world, 0.0, 0.25, np.random.default_rng(2))
    offset = np.abs(world[..., 2] - plane)
    error = noisy[..., 2] - world[..., 2]
    for lo, hi in ((0.05, 0.1), (0.3, 0.4)):
        band = (offset >= lo) & (offset < hi)
        assert np.std(error[band] / offset[band]) == pytest.approx(0.25, rel=0.05)


def assert_same_table(a, b) -> None:
    """Column by column, NaN equal to NaN (missing hands are NaN)."""
    assert a.schema.names == b.schema.names
    for name in a.schema.names:
        if pa.types.is_fixed_size_list(a.schema.field(name).type):
            np.testing.assert_array_equal(schemas.column_to_numpy(a, name, np.float64),
                                          schemas.column_to_numpy(b, name, np.float64), err_msg=name)
        else:
            assert a.column(name).equals(b.column(name)), name


def test_default_observations_are_unchanged_and_depth_errors_touch_only_the_world_depth(body_model):
    seq = generate_sequence(3, 30)
    plain = observe(seq, body_model, 0)
    zero = observe(seq, body_model, 0, keypoint_noise=KeypointNoise(world_depth_pull=0.0))
    deep = observe(seq, body_model, 0, keypoint_noise=KeypointNoise(**MEDIAPIPE_LIKE_DEPTH))
    for name in plain:
        assert_same_table(plain[name], zero[name])
    for column in ("keypoints_2d", "keypoints_conf"):
        assert plain["keypoints"].column(column).equals(deep["keypoints"].column(column))
    a, b = (schemas.column_to_numpy(t["keypoints"], "world_landmarks", np.float64) for t in (plain, deep))
    np.testing.assert_array_equal(a[..., :2], b[..., :2])
    assert np.abs(a[..., 2] - b[..., 2]).mean() > 0.01
    for name in ("body", "hands", "detections"):
        assert_same_table(plain[name], deep[name])


@pytest.mark.parametrize("kind", ["face", "hand"])
def test_contact_scene_touches_on_its_span_and_keeps_the_rest_of_the_motion(body_model, kind):
    span = (12, 20)
    n = span[1] + CONTACT_RAMP_FRAMES + 2
    seq = contact_sequence(4, body_model, kind, num_frames=n, contact_span=span)
    again = contact_sequence(4, body_model, kind, num_frames=n, contact_span=span)
    np.testing.assert_array_equal(seq.body_pose, again.body_pose)
    base = generate_sequence(4, n, video_id=seq.video_id)
    before = span[0] - CONTACT_RAMP_FRAMES
    np.testing.assert_allclose(seq.body_pose[:before], base.body_pose[:before], atol=1e-12)
    np.testing.assert_array_equal(seq.right_hand_pose, base.right_hand_pose)
    gt = ground_truth_table(seq, body_model)
    rows = np.arange(n)
    gaps = surface_gaps(table_vertices(gt, body_model, rows), np.asarray(body_model.faces), part_vertex_ids(body_model))
    gap_mm = 1000.0 * gaps["head" if kind == "face" else "hand"][:, 1]
    on = gap_mm[span[0]:span[1] + 1]
    # The surfaces meet: the whole hand is aimed, so its nearest vertex is near the target's surface, neither
    # floating nor (as the fingertip aim alone left it) with the other fingers 11-16 mm in the jaw or palm. The
    # aim's rounds end within a few tolerances of 0 on a short scene (2.3 mm median on this one).
    assert np.abs(np.median(on)) <= 2.5 * 1000.0 * CONTACT_GAP_TOLERANCE_M, on
    assert np.percentile(-on, 90) < 10.0, on                 # the deepest frames: within a finger's radius
    if kind == "face":                                      # (the base motion's hands may meet at rest)
        base_gaps = surface_gaps(table_vertices(ground_truth_table(base, body_model), body_model, rows),
                                 np.asarray(body_model.faces), part_vertex_ids(body_model))
        assert np.median(1000.0 * base_gaps["head"][span[0]:span[1] + 1, 1]) > np.median(on) + 20.0
    with pytest.raises(ValueError, match="kind"):
        contact_sequence(4, body_model, "elbow")


def test_contact_vertices_lie_on_their_parts(body_model):
    marks = contact_vertices(body_model)
    parts = part_vertex_ids(body_model)
    assert marks["fingertip"] in parts["right_hand"] and marks["palm"] in parts["left_hand"]
    assert marks["chin"] in parts["head"]


def _operators(body_model):
    from tamaththul3d.operators import align, depth
    from tamaththul3d.workflow.config import Config

    config = Config()
    ops = {"align": align.AlignOperator.from_run_config(config), "depth": depth.DepthOperator.from_run_config(config)}
    for op in ops.values():
        op._heavy_body_model, op._heavy_vposer, op._identity, op._ready = body_model, None, op.identity(), True
    return ops


def test_faces_observation_is_a_face_mesh_layout_with_a_closed_oval(body_model):
    from tamaththul3d.operators.contact import FACE_OVAL

    seq = generate_sequence(2, 20)
    tables = observe(seq, body_model, 1, faces=True)
    assert set(observe(seq, body_model, 1)) == {"keypoints", "detections", "body", "hands"}
    faces = tables["faces"]
    assert faces.schema.metadata[schemas.TABLE_KEY] == b"faces" and faces.num_rows == 20
    lm = schemas.column_to_numpy(faces, "face_landmarks_2d", np.float64)
    assert np.isfinite(lm[:, list(FACE_OVAL)]).all() and faces.column("face_detected").to_numpy().all()
    # The face lies where the pose keypoints put it: the nose tip (Face Mesh 4) near MediaPipe Pose's nose (0),
    # both from the same camera (the pose keypoints' nose is a head-frame offset of the head joint, ~1 cm off).
    nose = schemas.column_to_numpy(tables["keypoints"], "keypoints_2d", np.float64)[:, 0]
    face_px = np.linalg.norm(lm[:, 234] - lm[:, 454], axis=-1)          # ear-to-ear contour width, px
    assert np.median(np.linalg.norm(lm[:, 4] - nose, axis=-1) / face_px) < 0.15


def _selfie_contact_scene(body_model, kind, span=(20, 34)):
    """A contact scene of `kind` at a selfie-like distance (at the corpus's 2-3 m, apparent size cannot tell 10 cm
    of depth apart and the operator decides no contact at all: DepthConfig.resolved_gap_m), observed with a faces
    table, through align and depth: (seq, tables, operators, the right hand's contact codes on the frames of the
    span, those on the frames away from it beyond the ramps)."""
    seq = contact_sequence(1, body_model, kind, num_frames=span[1] + CONTACT_RAMP_FRAMES + 12,
                           contact_span=span, signer_depth_m=0.5)
    tables = observe(seq, body_model, 1, faces=True, hand_miss_rate=0.0)
    ops = _operators(body_model)
    aligned = ops["align"]({k: tables[k] for k in ("body", "hands", "keypoints", "faces")})
    depth = ops["depth"]({"aligned": aligned, **{k: tables[k] for k in ("hands", "faces", "keypoints")}})
    code = np.asarray(depth.column("right_hand_contact").to_pylist())
    on = code[span[0]:span[1] + 1]
    away = np.concatenate([code[:span[0] - CONTACT_RAMP_FRAMES], code[span[1] + CONTACT_RAMP_FRAMES + 1:]])
    return seq, tables, ops, on, away


def test_depth_operator_classifies_face_contact_on_the_synthetic_chin_scene(body_model):
    _, tables, ops, on, away = _selfie_contact_scene(body_model, "face")
    assert (on == "face").mean() > 0.5, on
    assert not (away == "face").any(), away
    # Without the faces table the operator has no face to put the finger on.
    plain = ops["depth"]({"aligned": ops["align"]({k: tables[k] for k in ("body", "hands", "keypoints")}),
                          **{k: tables[k] for k in ("hands", "keypoints")}})
    assert "face" not in set(plain.column("right_hand_contact").to_pylist())


def test_depth_operator_classifies_hand_contact_on_the_synthetic_palm_scene(body_model):
    """At a selfie distance the hand scene frames the touching hands (the left palm on the optical axis): on most
    contact frames nearly all of both hands' landmarks are inside the image, and the operator classifies most
    contact frames as hand-hand and no frame far from the contact."""
    from tamaththul3d.operators.fit.evidence import landmarks_in_image

    span = (20, 34)
    seq, tables, _, on, away = _selfie_contact_scene(body_model, "hand", span)
    n = span[1] + 1 - span[0]
    for side in ("left", "right"):
        lm = schemas.column_to_numpy(tables["hands"], f"{side}_keypoints_2d", np.float64)[span[0]:span[1] + 1]
        inside = landmarks_in_image(lm, np.full(n, seq.image_width), np.full(n, seq.image_height))
        assert np.median(inside.mean(-1)) > 0.9, (side, inside.mean(-1))
    assert (on == "hand").mean() > 0.5, on
    assert not (away == "hand").any(), away


def test_a_video_that_changes_signer_gets_one_shape_per_signer(body_model):
    """A cut to another signer inside one video: align finds it (signer_segment), and the face fit and the depth
    operator's head take each signer's own shape, so the head's depth from the face is right on both sides of the
    cut. With one shape for the whole video (no cut declared) one signer's head is far off."""
    from tamaththul3d.kinematics.skeleton import HEAD
    from tamaththul3d.operators import align
    from tamaththul3d.synthetic.observations import pose_ground_truth
    from tamaththul3d.workflow.config import Config

    from dataclasses import replace

    from tamaththul3d.synthetic.motion import make_signer

    first = make_signer(1003, 0)
    shape = np.zeros_like(first.betas)
    shape[:2] = 1.5                                          # two signers 3 shape standard deviations apart
    seq = generate_sequence(1003, 150, signer=replace(first, betas=shape), cuts=1,
                            cut_signers=[replace(make_signer(1003, 1), betas=-shape)], video_id="cut",
                            body_model=body_model)
    truth_segment = np.asarray(seq.segment_ids)
    assert len(np.unique(truth_segment)) == 2
    tables = observe(seq, body_model, 1003, faces=True)
    ops = _operators(body_model)
    inputs = {k: tables[k] for k in ("body", "hands", "keypoints", "faces", "detections")}
    aligned = ops["align"](inputs)
    found = aligned.column("signer_segment").to_numpy()
    np.testing.assert_array_equal(found, truth_segment)
    true_head_z = pose_ground_truth(seq, body_model).joints[:, HEAD, 2]

    def head_errors(aligned_table):
        depth = ops["depth"]({"aligned": aligned_table, **{k: tables[k] for k in ("hands", "faces", "keypoints")}})
        z = schemas.column_to_numpy(depth, "head_position_m", np.float64)[:, 2]
        return [float(np.nanmedian(np.abs(z[truth_segment == k] / true_head_z[truth_segment == k] - 1)))
                for k in (0, 1)]

    no_cuts = align.AlignOperator.from_run_config(
        Config().replace(smooth={"cut_threshold": 1e9, "betas_cut_threshold": 1e9}))
    no_cuts._heavy_body_model, no_cuts._heavy_vposer, no_cuts._identity, no_cuts._ready = (
        body_model, None, no_cuts.identity(), True)
    one_shape_table = no_cuts({k: v for k, v in inputs.items() if k != "detections"})   # no track change either
    assert (one_shape_table.column("signer_segment").to_numpy() == 0).all()
    per_signer, one_shape = head_errors(aligned), head_errors(one_shape_table)
    assert max(per_signer) < 0.05, per_signer          # the body estimator's own shape error: ~3 %
    assert max(one_shape) > 2 * max(per_signer), (one_shape, per_signer)
