"""Mesh patches: a subset of the body model's vertices posed without the rest of the mesh.

Linear blend skinning moves each vertex by its own skinning weights, pose correctives and shape directions, and
the joints are regressed from a few dozen vertices each, so a vertex subset can be posed exactly by restricting
the model's arrays to it (`mesh_patch`, `patch_forward`: smplx's `lbs` on the restricted arrays), at the cost of
the subset rather than of all 10475 vertices. The patch also holds the triangles touching its part, so that
each part vertex's normal is its normal on the whole mesh.

`parts_patch` is the patch of the hands, the head and the torso (`kinematics.surface.part_vertex_ids`): every
vertex the fits' contact and non-penetration samples read. `PosedPatch` holds a patch posed on some frames of a
sequence, so that the two samples share one posing.

Pure and vectorised over frames; tests/kinematics/test_mesh_patch.py compares them with the full-mesh forward
(`BodyModel.mesh_forward`, through the smplx package) on the same vertices.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from .surface import PART_JOINTS, incident_faces, part_vertex_ids

#: The parts of `parts_patch`, each a key of `kinematics.surface.PART_JOINTS`.
PATCH_PARTS = ("head", "torso", "left_hand", "right_hand")
#: Frames posed at once by `patch_forward` (its skinning transforms take ~4 KB per vertex and 256 frames).
PATCH_CHUNK_FRAMES = 256


@dataclass(frozen=True)
class MeshPatch:
    """A part of the body model's mesh that can be posed without the rest of it (`patch_forward`).

    vertex_ids (P,) int64: the mesh vertices posed: the part's, those of the triangles touching it (its normals need
    them) and those the joint regressor reads (the joints need them); surface (S,) int64: the part's vertices as
    indices into vertex_ids; faces (F, 3) int64: the triangles touching the part, as indices into vertex_ids. Each
    part vertex's normal from these triangles is its normal on the whole mesh. The rest are the body model's
    arrays restricted to vertex_ids, as `smplx.lbs.lbs` takes them (float64): v_template (P, 3) m model frame,
    shapedirs (P, 3, B) and exprdirs (P, 3, E) m per unit coefficient, posedirs (486, 3 P) m per unit of the pose
    feature, J_regressor (55, P), lbs_weights (P, 55)."""
    vertex_ids: np.ndarray
    surface: np.ndarray
    faces: np.ndarray
    v_template: torch.Tensor
    shapedirs: torch.Tensor
    exprdirs: torch.Tensor
    posedirs: torch.Tensor
    J_regressor: torch.Tensor
    lbs_weights: torch.Tensor


def mesh_patch(body_model: Any, part_ids: np.ndarray) -> MeshPatch:
    """The MeshPatch of the body model's vertices part_ids (S,) int (class docstring). body_model: a
    `kinematics.body_model.BodyModel`."""
    faces = np.asarray(body_model.faces, np.int64)
    touching = faces[np.isin(faces, part_ids).any(-1)]
    regressed = np.flatnonzero(np.abs(np.asarray(body_model.J_regressor)).sum(0) > 0)
    ids = np.union1d(np.union1d(part_ids, touching.ravel()), regressed)
    f64 = lambda a: torch.from_numpy(np.array(a, np.float64))  # noqa: E731
    posedirs = np.asarray(body_model.posedirs)[ids]
    return MeshPatch(vertex_ids=ids, surface=np.searchsorted(ids, part_ids), faces=np.searchsorted(ids, touching),
                     v_template=f64(np.asarray(body_model.v_template)[ids]),
                     shapedirs=f64(np.asarray(body_model.shapedirs)[ids]),
                     exprdirs=f64(np.asarray(body_model.exprdirs)[ids]),
                     posedirs=f64(posedirs.reshape(-1, posedirs.shape[-1]).T),
                     J_regressor=f64(np.asarray(body_model.J_regressor)[:, ids]),
                     lbs_weights=f64(np.asarray(body_model.lbs_weights)[ids]))


def patch_forward(body_model: Any, patch: MeshPatch, params: dict[str, np.ndarray],
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """(vertices (N, P, 3) of patch.vertex_ids, joints (N, 55, 3)) m, float64, in the frame of params' transl
    (camera frame for the tables): the body model's mesh forward (smplx's linear blend skinning, as
    `BodyModel.mesh_forward` runs it through `smplx.lbs.lbs`) on the patch alone (`skin`).

    params: SMPL-X parameters in the table layout with N rows (axis-angle radians, m): global_orient (N, 3),
    body_pose (N, 21, 3) or (N, 63), betas (N, B), transl (N, 3), and optionally expression (N, E), jaw_pose,
    leye_pose, reye_pose (N, 3) and the hand poses (N, 15, 3) or (N, 45) in the stored convention (relative to
    the mean hand); a pose left out is 0, as in `BodyModel.mesh_forward`."""
    t = {k: torch.from_numpy(np.asarray(v, np.float64).reshape(len(v), int(np.prod(np.shape(v)[1:]))))
         for k, v in params.items()}
    pose = body_model.full_pose_rotvecs(t["global_orient"], t["body_pose"], t.get("jaw_pose"),
                                        t.get("left_hand_pose"), t.get("right_hand_pose"), t.get("leye_pose"),
                                        t.get("reye_pose"))
    expression = t.get("expression", torch.zeros((len(pose), 0), dtype=torch.float64))
    nb, ne = t["betas"].shape[1], expression.shape[1]
    # (P 3, L): the shape and expression directions of the coefficients given, one row per vertex coordinate.
    directions = torch.cat([patch.shapedirs[..., :nb], patch.exprdirs[..., :ne]], -1).flatten(0, 1)
    components = torch.cat([t["betas"], expression], -1)
    parents = torch.from_numpy(np.array(body_model.parents, np.int64))
    vertices, joints = [], []
    for a in range(0, len(pose), PATCH_CHUNK_FRAMES):  # chunks of frames bound the memory, not a loop per frame
        b = slice(a, a + PATCH_CHUNK_FRAMES)
        v, j = skin(patch, components[b], directions, pose[b], parents)
        vertices.append(v + t["transl"][b, None])
        joints.append(j + t["transl"][b, None])
    if not vertices:
        return (torch.zeros((0, len(patch.vertex_ids), 3), dtype=torch.float64),
                torch.zeros((0, len(body_model.parents), 3), dtype=torch.float64))
    return torch.cat(vertices), torch.cat(joints)


def skin(patch: MeshPatch, components: torch.Tensor, directions: torch.Tensor, pose_rotvecs: torch.Tensor,
         parents: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(vertices (N, P, 3), joints (N, 55, 3)) m model frame (no transl): `smplx.lbs.lbs` on the patch's arrays,
    with smplx's own rotations, pose feature and kinematic chain, and each product over all N frames as one
    matrix product (smplx multiplies the skinning weights frame by frame).

    components (N, L) the shape and expression coefficients, directions (P 3, L) m per unit coefficient (the
    patch's shapedirs and exprdirs of those coefficients, flattened over the vertex coordinates), pose_rotvecs
    (N, 55, 3) radians the local joint rotations, parents (55,) int64."""
    from smplx.lbs import batch_rigid_transform, batch_rodrigues

    n, p = len(components), len(patch.v_template)
    # v_shaped[n, p, c] = v_template[p, c] + sum_l components[n, l] * directions[p c, l]
    v_shaped = patch.v_template + (components @ directions.T).view(n, p, 3)
    # rest_joints[n, j, c] = sum_p J_regressor[j, p] * v_shaped[n, p, c]
    rest_joints = torch.einsum("jp,npc->njc", patch.J_regressor, v_shaped)
    rotmats = batch_rodrigues(pose_rotvecs.reshape(-1, 3)).view(n, -1, 3, 3)
    pose_feature = (rotmats[:, 1:] - torch.eye(3, dtype=rotmats.dtype)).view(n, -1)
    v_posed = v_shaped + (pose_feature @ patch.posedirs).view(n, p, 3)
    posed_joints, transforms = batch_rigid_transform(rotmats, rest_joints, parents, dtype=rotmats.dtype)
    # skinning[p, n, r, c] = sum_j lbs_weights[p, j] * transforms[n, j, r, c] (rows r < 3 of the 4 x 4)
    joint_count = transforms.shape[1]
    rows = transforms[:, :, :3].permute(1, 0, 2, 3).reshape(joint_count, n * 12)
    skinning = (patch.lbs_weights @ rows).view(p, n, 3, 4)                                  # (P, N, 3, 4)
    # vertices[p, n, r] = sum_c skinning[p, n, r, c] * v_posed[n, p, c] + skinning[p, n, r, 3]
    vertices = torch.einsum("pnrc,pnc->pnr", skinning[..., :3], v_posed.transpose(0, 1)) + skinning[..., 3]
    return vertices.transpose(0, 1).contiguous(), posed_joints


@dataclass(frozen=True)
class PartsPatch:
    """The mesh patch of the hands, head and torso (`parts_patch`).

    mesh: the MeshPatch of the parts' vertices; local: {part of PATCH_PARTS: (K,) int64 its vertices
    (`kinematics.surface.part_vertex_ids`) as indices into mesh.vertex_ids}; radius_m: {part: the farthest of its
    vertices from the nearest of its `PART_JOINTS` in the rest pose, m}; incident (P, D) int64: the patch's faces
    around each of its vertices (`kinematics.surface.incident_faces` of mesh.faces)."""
    mesh: MeshPatch
    local: dict[str, np.ndarray]
    radius_m: dict[str, float]
    incident: np.ndarray


@functools.lru_cache(maxsize=4)
def parts_patch(body_model: Any) -> PartsPatch:
    """The PartsPatch of a body model (a `kinematics.body_model.BodyModel`), built once per model."""
    ids = part_vertex_ids(body_model)
    patch = mesh_patch(body_model, np.unique(np.concatenate([ids[p] for p in PATCH_PARTS])))
    local = {p: np.searchsorted(patch.vertex_ids, ids[p]) for p in PATCH_PARTS}
    template, joints = np.asarray(body_model.v_template), np.asarray(body_model.J_template)
    radius = {p: float(np.linalg.norm(template[ids[p]][:, None] - joints[list(PART_JOINTS[p])][None], axis=-1)
                       .min(1).max()) for p in PATCH_PARTS}
    return PartsPatch(patch, local, radius, incident_faces(patch.faces, len(patch.vertex_ids)))


@dataclass(frozen=True)
class PosedPatch:
    """A mesh patch posed on some frames of a sequence (`pose_frames`): frames (R,) int64 sorted indices into the
    sequence; vertices (R, P, 3) m of the patch's vertex_ids and joints (R, 55, 3) m, float64, in the frame of the
    parameters' transl (camera frame for the tables)."""
    frames: np.ndarray
    vertices: torch.Tensor
    joints: torch.Tensor

    def at(self, frames: np.ndarray) -> PosedPatch:
        """The poses of `frames` (M,) int, sorted, each one of self.frames."""
        frames = np.asarray(frames, np.int64)
        rows = np.searchsorted(self.frames, frames)
        if len(frames) and (rows.max() >= len(self.frames) or (self.frames[rows] != frames).any()):
            raise ValueError("PosedPatch.at was asked for frames the patch was not posed on; pose them first "
                             "(pose_frames with every frame its users need)")
        return PosedPatch(frames, self.vertices[rows], self.joints[rows])


def pose_frames(body_model: Any, patch: MeshPatch, params: dict[str, np.ndarray], frames: np.ndarray
                ) -> PosedPatch:
    """`patch_forward` on the rows `frames` (R,) int of params (SMPL-X parameters in the table layout with N rows,
    as `patch_forward` takes them); frames are sorted and deduplicated."""
    frames = np.unique(np.asarray(frames, np.int64))
    rows = {k: np.asarray(v)[frames] for k, v in params.items()}
    vertices, joints = patch_forward(body_model, patch, rows)
    return PosedPatch(frames, vertices, joints)
