"""operators.contact_metrics on synthetic ground truth: spheres for the head, torso and hands at known gaps and
depths, fingertips placed in and out of a face region and onto the other hand, and the stand-in's own mesh."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from geometry_cases import fill_table, make_case, set_column

from tamaththul3d.kinematics.surface import part_vertex_ids
from tamaththul3d.operators import contact_metrics as cm

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "kinematics"))
from test_surface import sphere_mesh  # noqa: E402  (the same synthetic sphere as the surface kernels' tests)

HEAD_R, HAND_R, TORSO_R = 0.09, 0.04, 0.15


def scene(head_gap: np.ndarray, left_x: float = 0.5, push_mm: float = 0.0) -> tuple[np.ndarray, np.ndarray, dict]:
    """(vertices (M, V, 3), faces, parts): a head sphere at the origin, the right hand's sphere `head_gap` (M,) m
    in front of it (z), the left hand's at x = left_x, a torso sphere 0.5 m below; push_mm: one left-hand vertex
    moved that deep into the torso."""
    pieces = [sphere_mesh(900, HEAD_R), sphere_mesh(1200, TORSO_R, (0.0, -0.5, 0.0)),
              sphere_mesh(300, HAND_R, (left_x, 0.0, 0.0)), sphere_mesh(300, HAND_R)]
    names = ("head", "torso", "left_hand", "right_hand")
    vertices, faces, parts, start = [], [], {}, 0
    for name, (v, f) in zip(names, pieces):
        vertices.append(v)
        faces.append(f + start)
        parts[name] = np.arange(start, start + len(v))
        start += len(v)
    base = np.concatenate(vertices)
    m = len(head_gap)
    out = np.repeat(base[None], m, 0)
    out[:, parts["right_hand"], 2] += (HEAD_R + HAND_R + np.asarray(head_gap))[:, None]
    if push_mm:
        torso_top = np.array([0.0, -0.5 + TORSO_R, 0.0])
        out[:, parts["left_hand"][0]] = torso_top - [0.0, push_mm / 1000.0, 0.0]
    return out, np.concatenate(faces), parts


def test_surface_gaps_recover_known_gaps_and_depths():
    gaps = np.array([0.002, 0.02, 0.15])
    vertices, faces, parts = scene(gaps)
    out = cm.surface_gaps(vertices, faces, parts)
    spacing = 0.006                                     # about the spheres' vertex spacing
    assert ((out["head"][:, 1] >= gaps - 1e-9) & (out["head"][:, 1] < gaps + spacing)).all(), out["head"]
    assert (out["penetration"] == 0).all()
    # The left hand is 0.5 m to the side: its distance to the right hand is known too.
    expected = np.hypot(0.5, HEAD_R + HAND_R + gaps) - 2 * HAND_R
    np.testing.assert_allclose(out["hand"][:, 0], expected, atol=spacing)
    for depth_mm in (1.5, 8.0):
        vertices, faces, parts = scene(np.array([0.05]), push_mm=depth_mm)
        out = cm.surface_gaps(vertices, faces, parts)
        assert out["penetration"][0, 0] * 1000.0 == pytest.approx(depth_mm, abs=0.3)
        assert out["penetration"][0, 1] == 0.0


def test_surface_gaps_of_a_hand_inside_the_head():
    vertices, faces, parts = scene(np.array([-(HAND_R + 0.02)]))      # the right hand's centre 2 cm inside the head
    out = cm.surface_gaps(vertices, faces, parts)
    assert out["head"][0, 1] < -0.01 and out["penetration"][0, 1] > 0.01


def _evidence_tables(n: int, tips_at: np.ndarray, other_hand_at: np.ndarray, with_face: bool):
    """hands / keypoints / faces tables: a face region (a 100 px disc of Face Mesh points around (300, 300)), the
    left hand's fingertips at tips_at (n, 2) px (its wrist 60 px below, hand size 30 px) and the right hand's 21
    landmarks on a 20 px disc around other_hand_at (n, 2)."""
    angle = np.linspace(0, 2 * np.pi, 478, endpoint=False)
    face = np.stack([300 + 100 * np.cos(angle), 300 + 100 * np.sin(angle)], -1)
    faces = fill_table("faces", n, {"face_landmarks_2d": np.repeat(face[None], n, 0).reshape(n, -1),
                                    "face_detected": np.full(n, with_face)})
    left = np.repeat(tips_at[:, None], 21, 1) + [0.0, 60.0]
    left[:, 9] = left[:, 0] - [0.0, 30.0]                                     # hand size 30 px
    for tip in cm.TIP_LANDMARKS:
        left[:, tip] = tips_at
    a21 = np.linspace(0, 2 * np.pi, 21, endpoint=False)
    right = other_hand_at[:, None] + 20.0 * np.stack([np.cos(a21), np.sin(a21)], -1)
    hands = fill_table("hands", n, {"left_keypoints_2d": left.reshape(n, -1),
                                    "right_keypoints_2d": right.reshape(n, -1)}, {"hand_pose_convention": "flat", "left_hand_mirrored": "false"})
    pose = np.full((n, 33, 2), 1000.0)
    pose[:, :11] = face[None, ::45][:, :11]
    keypoints = fill_table("keypoints", n, {"keypoints_2d": pose.reshape(n, -1),
                                            "keypoints_conf": np.full((n, 33), 0.9)})
    return hands, keypoints, faces


def test_contact_evidence_from_fingertips_in_the_face_region_and_on_the_other_hand():
    radius = cm.FINGER_RADIUS_HAND_SIZES * 30.0
    # Frames: inside the face; just outside it within a finger radius; beyond it; on the other hand (just outside
    # its landmarks' hull, within two radii); far from both.
    tips = np.array([[300.0, 350.0], [300.0, 400.0 + 0.5 * radius], [300.0, 400.0 + 2.0 * radius],
                     [600.0, 600.0], [800.0, 800.0]])
    other = np.array([[900.0, 100.0]] * 3 + [[600.0 + 20.0 + 1.5 * radius, 600.0]] + [[900.0, 100.0]])
    hands, keypoints, faces = _evidence_tables(5, tips, other, with_face=True)
    face, hand = cm.contact_evidence(hands, keypoints, faces)
    np.testing.assert_array_equal(face[:, 0], [True, True, False, False, False])
    np.testing.assert_array_equal(hand[:, 0], [False, False, False, True, False])
    hands = set_column(hands, "left_present", [False] * 5)
    face, hand = cm.contact_evidence(hands, keypoints, faces)
    assert not face.any() and not hand[:, 0].any()
    # Without a face, the pose face keypoints (here 11 of the same circle's points) make the region.
    hands, keypoints, faces = _evidence_tables(5, tips, other, with_face=False)
    face_pose, _ = cm.contact_evidence(hands, keypoints, faces)
    face_none, _ = cm.contact_evidence(hands, keypoints, None)
    np.testing.assert_array_equal(face_pose, face_none)
    assert face_pose[0, 0] and not face_pose[4, 0]


def test_surface_contact_on_the_standin_mesh_with_a_frame_stride(body_model):
    table, hands, _truth = make_case(body_model, n=6)
    keypoints = fill_table("keypoints", 6, {})
    full = cm.surface_contact(table, hands, keypoints, None, body_model)
    strided = cm.surface_contact(table, hands, keypoints, None, body_model, frame_stride=4)
    np.testing.assert_array_equal(strided.judged, [True, False, False, False, True, False])
    np.testing.assert_allclose(strided.head_gap_mm[[0, 4]], full.head_gap_mm[[0, 4]], atol=1e-3)   # float32 mesh
    assert np.isnan(strided.head_gap_mm[1]).all()
    # The same figures as the kernel on the table's own mesh.
    vertices = cm.table_vertices(table, body_model, np.arange(6))
    gaps = cm.surface_gaps(vertices, np.asarray(body_model.faces), part_vertex_ids(body_model))
    np.testing.assert_allclose(full.head_gap_mm, 1000.0 * gaps["head"], atol=1e-3)
    assert (full.head_gap_mm > 0).all()
    columns = cm.contact_quality_columns(full)
    assert columns["left_face_contact_frames"] == 0 and columns["left_hand_head_distance_mm"] is None
    assert columns["right_hand_head_distance_off_face_mm"] == pytest.approx(np.median(full.head_gap_mm[:, 1]),
                                                                            abs=0.01)
    with pytest.raises(ValueError, match="frame_stride"):
        cm.surface_contact(table, hands, keypoints, None, body_model, frame_stride=0)


def test_quality_fields_come_with_and_without_a_faces_table(body_model):
    from geometry_cases import make_detections

    from tamaththul3d.workflow.release import quality

    table, hands, _truth = make_case(body_model, n=6)
    parts = {"keypoints": fill_table("keypoints", 6, {}), "hands": hands, "detections": make_detections(6)}
    runs = {"v0": (0, 6)}
    evidence = {name: (t, runs) for name, t in parts.items()}
    joints = np.zeros((6, 55, 3))
    without = quality.video_image_agreement(evidence, "v0", table, joints, body_model)
    faces = fill_table("faces", 6, {"face_detected": np.zeros(6, bool)})
    with_faces = quality.video_image_agreement({**evidence, "faces": (faces, runs)}, "v0", table, joints, body_model)
    assert set(quality.CONTACT_FIELDS) <= set(without)
    for name in quality.CONTACT_FIELDS:
        assert without[name] == with_faces[name], name     # no face found: the pose face keypoints either way
    assert without["left_hand_head_distance_off_face_mm"] > 0
    # A faces table that does not hold the video's frames is left out, not fatal.
    short = {**evidence, "faces": (faces.slice(0, 3), {"v0": (0, 3)})}
    assert quality.video_image_agreement(short, "v0", table, joints, body_model) == without
