"""kinematics.mesh_patch against its slow, obvious twin: the full-mesh forward through the smplx package
(`BodyModel.mesh_forward`) and the whole mesh's vertex normals, on the same vertices, for random poses, shapes,
expressions and gazes, in float64. The smplx package reads the model's template and skinning weights through
float32 (its `to_np`), the patch in float64: the two agree to float32's rounding of them (< 1e-6 m)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from tamaththul3d.kinematics.mesh_patch import (PATCH_PARTS, mesh_patch, parts_patch, patch_forward,
                                                 pose_frames)
from tamaththul3d.kinematics.surface import part_vertex_ids, vertex_normals


def _random_params(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"global_orient": rng.normal(0, 0.5, (n, 3)), "body_pose": rng.normal(0, 0.3, (n, 63)),
            "left_hand_pose": rng.normal(0, 0.3, (n, 45)), "right_hand_pose": rng.normal(0, 0.3, (n, 45)),
            "jaw_pose": rng.normal(0, 0.1, (n, 3)), "leye_pose": rng.normal(0, 0.2, (n, 3)),
            "reye_pose": rng.normal(0, 0.2, (n, 3)), "betas": rng.normal(0, 1, (n, 10)),
            "expression": rng.normal(0, 1, (n, 10)), "transl": rng.normal(0, 1, (n, 3))}


def test_the_parts_patch_poses_as_the_full_mesh(body_model):
    """Every vertex of the hands, head and torso (all the contact and non-penetration samples read), the joints
    and the parts' vertex normals: the patch against the full mesh."""
    n = 5
    params = _random_params(n, 0)
    parts = parts_patch(body_model)
    ids = part_vertex_ids(body_model)
    assert len(parts.mesh.vertex_ids) < body_model.num_vertices
    vertices, joints = patch_forward(body_model, parts.mesh, params)
    full_vertices, full_joints = body_model.mesh_forward(params, dtype=torch.float64)
    normals = vertex_normals(vertices, parts.mesh.faces)
    full_normals = vertex_normals(full_vertices, np.asarray(body_model.faces))
    for part in PATCH_PARTS:
        np.testing.assert_array_equal(parts.mesh.vertex_ids[parts.local[part]], ids[part])
        np.testing.assert_allclose(vertices[:, parts.local[part]].numpy(), full_vertices[:, ids[part]].numpy(),
                                   atol=1e-6)
        np.testing.assert_allclose(normals[:, parts.local[part]].numpy(), full_normals[:, ids[part]].numpy(),
                                   atol=1e-4)
    np.testing.assert_allclose(joints.numpy(), full_joints.numpy(), atol=1e-6)


def test_a_patch_without_eyes_or_expression_poses_them_at_rest(body_model):
    """Poses left out are 0, as in the full-mesh forward."""
    params = {k: v for k, v in _random_params(3, 1).items() if k in ("global_orient", "body_pose", "betas", "transl")}
    patch = mesh_patch(body_model, part_vertex_ids(body_model)["head"])
    vertices, joints = patch_forward(body_model, patch, params)
    full_vertices, full_joints = body_model.mesh_forward(params, dtype=torch.float64)
    np.testing.assert_allclose(vertices.numpy(), full_vertices[:, patch.vertex_ids].numpy(), atol=1e-6)
    np.testing.assert_allclose(joints.numpy(), full_joints.numpy(), atol=1e-6)


def test_posed_frames_are_the_rows_posed_alone(body_model):
    """`pose_frames` on some rows is `patch_forward` on those rows; `at` picks them back, and refuses a frame
    that was not posed."""
    params = _random_params(7, 2)
    parts = parts_patch(body_model)
    posed = pose_frames(body_model, parts.mesh, params, np.array([5, 1, 3, 1]))
    np.testing.assert_array_equal(posed.frames, [1, 3, 5])
    alone, _ = patch_forward(body_model, parts.mesh, {k: v[[3]] for k, v in params.items()})
    np.testing.assert_allclose(posed.at(np.array([3])).vertices.numpy(), alone.numpy(), atol=1e-12)
    assert pose_frames(body_model, parts.mesh, params, np.zeros(0, np.int64)).vertices.shape[0] == 0
    with pytest.raises(ValueError, match="not posed on"):
        posed.at(np.array([1, 2]))
