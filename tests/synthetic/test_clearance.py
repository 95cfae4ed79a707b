"""synthetic.clearance: the generator's hands stay out of the head, torso and other hand; the correction's mesh,
depths and spread against their plain twins; frames far from every correction keep their values."""
from __future__ import annotations

import numpy as np
import torch

from tamaththul3d.kinematics.surface import part_vertex_ids, signed_distances, vertex_normals
from tamaththul3d.operators.contact_metrics import surface_gaps, table_vertices
from tamaththul3d.synthetic import clearance as cl
from tamaththul3d.synthetic.motion import CorpusSettings, corpus_video, corpus_video_ids, generate_sequence
from tamaththul3d.synthetic.observations import ground_truth_table

SEED = 3
FRAMES = 90
#: A 150-frame motion of generate_sequence whose drawn hands go into the body on frames 14-23 (stand-in mesh), and
#: one whose hands never do.
PENETRATING_SEED, CLEAN_SEED = 8, 3


def truth_penetration(seq, body_model) -> np.ndarray:
    """(T, 2) m: the deepest hand vertex inside the head, torso or other hand, full mesh, contact metrics' rule."""
    rows = np.arange(seq.num_frames)
    vertices = table_vertices(ground_truth_table(seq, body_model), body_model, rows)
    return surface_gaps(vertices, np.asarray(body_model.faces), part_vertex_ids(body_model))["penetration"]


def full_pose(seq, body_model) -> np.ndarray:
    t = {k: torch.from_numpy(getattr(seq, k)) for k in
         ("global_orient", "body_pose", "jaw_pose", "left_hand_pose", "right_hand_pose")}
    return body_model.full_pose_rotmats(t["global_orient"], t["body_pose"], t["jaw_pose"], t["left_hand_pose"],
                                        t["right_hand_pose"]).numpy()


def test_corpus_truth_keeps_its_hands_out_of_the_body(body_model):
    settings = CorpusSettings(frames_per_video=(FRAMES, FRAMES))
    for vid in corpus_video_ids(SEED, 3):
        seq = corpus_video(SEED, vid, settings, body_model=body_model)
        pen = truth_penetration(seq, body_model)
        assert np.percentile(pen, 95) <= cl.PENETRATION_TOLERANCE_M, vid


def test_the_arms_as_drawn_do_go_into_the_body(body_model):
    # What the correction is for: without it the same motion puts a hand into the body (else the test above
    # could pass on a motion that never comes near).
    raw = generate_sequence(PENETRATING_SEED, 150, clearance=False)
    fixed = generate_sequence(PENETRATING_SEED, 150, body_model=body_model)
    before, after = truth_penetration(raw, body_model), truth_penetration(fixed, body_model)
    assert before.max() > 3 * cl.PENETRATION_TOLERANCE_M
    assert np.percentile(after, 95) <= cl.PENETRATION_TOLERANCE_M and after.max() < before.max()


def test_correction_changes_only_the_arms_and_only_near_penetrating_frames(body_model):
    raw = generate_sequence(PENETRATING_SEED, 150, clearance=False)
    fixed = generate_sequence(PENETRATING_SEED, 150, body_model=body_model)
    for name, value in raw.arrays().items():
        if name != "body_pose":
            np.testing.assert_array_equal(getattr(fixed, name), value, err_msg=name)
    changed = (fixed.body_pose != raw.body_pose).reshape(-1, 21, 3).any(-1)                  # (T, 21)
    arm_rows = [j - 1 for pair in cl.ARM_JOINTS for j in pair]
    assert not changed[:, [j for j in range(21) if j not in arm_rows]].any(), "only shoulders and elbows turn"
    # A frame farther than every round's spread from the frames where the drawn hands go in is bit-identical.
    mesh = cl.clearance_mesh(body_model)
    vertices, _ = cl.pose_clearance_mesh(mesh, body_model, full_pose(raw, body_model), raw.betas, raw.expression)
    deep = np.flatnonzero((cl.hand_depths(mesh, vertices).depth() > cl.TRIGGER_DEPTH_M).any(-1))
    reach = cl.MAX_ROUNDS * 2 * int(round(cl.RAMP_S * raw.fps))
    far = np.abs(np.arange(raw.num_frames)[:, None] - deep[None]).min(-1) > reach
    assert len(deep) and changed.any()
    assert not changed[far].any()
    assert far.sum() >= 20
    # ... and a motion that never goes in comes back as drawn.
    calm = generate_sequence(CLEAN_SEED, 150, clearance=False)
    for name, value in generate_sequence(CLEAN_SEED, 150, body_model=body_model).arrays().items():
        np.testing.assert_array_equal(value, getattr(calm, name), err_msg=name)


def test_clearance_mesh_poses_as_the_full_mesh_and_measures_as_signed_distances(body_model):
    seq = generate_sequence(SEED, 12, clearance=False)
    mesh = cl.clearance_mesh(body_model)
    vertices, _ = cl.pose_clearance_mesh(mesh, body_model, full_pose(seq, body_model), seq.betas, seq.expression)
    full = table_vertices(ground_truth_table(seq, body_model), body_model, np.arange(seq.num_frames))
    np.testing.assert_allclose(vertices + seq.transl[:, None], full[:, mesh.vertex_ids], atol=1e-5)
    gaps = cl.hand_depths(mesh, vertices)
    # The twin: kinematics.surface.signed_distances against each part on the whole mesh, every frame.
    normals = vertex_normals(torch.from_numpy(full), np.asarray(body_model.faces)).numpy()
    parts = part_vertex_ids(body_model)
    for side, name in enumerate(cl.SIDES):
        hand = full[:, parts[f"{name}_hand"]]
        for k, part in enumerate(cl.PARTS):
            ids = parts[part if part != "other_hand" else f"{cl.SIDES[1 - side]}_hand"]
            twin = signed_distances(hand, full[:, ids], normals[:, ids])
            measured = np.isfinite(gaps.distance[:, side, :, k])
            assert (twin[~measured] > cl.CANDIDATE_GAP_M - 1e-6).all()
            np.testing.assert_allclose(gaps.distance[:, side, :, k][measured], twin[measured], atol=1e-5)


def test_spread_in_time_covers_each_correction_and_vanishes_far_from_it():
    rng = np.random.default_rng(0)
    turns = np.zeros((60, 4))
    turns[20:26] = rng.normal(0.0, 0.1, (6, 4))
    spread = cl.spread_in_time(turns, 4)
    assert not spread[:12].any() and not spread[34:].any()
    np.testing.assert_array_equal(cl.spread_in_time(turns, 0), turns)
    # A scalar correction is covered on every frame it was asked for (the window's largest, then an average of
    # values at least as large).
    scalar = np.zeros((40, 1))
    scalar[15:22, 0] = rng.uniform(0.05, 0.3, 7)
    assert (cl.spread_in_time(scalar, 3)[15:22] >= scalar[15:22] - 1e-12).all()
    # Smooth: the largest step of the spread one is smaller than the input's jump into the correction.
    step = np.abs(np.diff(cl.spread_in_time(scalar, 3)[:, 0])).max()
    assert step < np.abs(np.diff(scalar[:, 0])).max()
