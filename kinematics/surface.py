"""Mesh surfaces: vertex normals, the body parts' vertex sets, nearest-surface signed distances, and 2D regions.

Pure and vectorised over any leading batch shape; the tests compare each kernel with a slow, obvious twin.

- `vertex_normals`: unit area-weighted vertex normals of a triangle mesh (outward for the counter-clockwise faces
  of the SMPL-X file format).
- `part_vertex_ids`: the head, torso and hand vertex sets of a body model. The hands are the official
  MANO_SMPLX_vertex_ids where the model folder has them, else (as for the head and torso) the vertices whose
  largest skinning weight belongs to one of the part's joints (`PART_JOINTS`).
- `signed_distances`: each point's signed distance to a part's surface, from its nearest surface vertex: outside
  (on the side its normal points to) the distance to that vertex, inside minus the depth along its normal. With
  vertex spacing s, the outside figure is at most about s / 2 above the true surface distance; the inside depth is
  exact on a locally flat surface.
- `in_convex_region`: whether 2D points lie inside the convex hull of a 2D point set, tested against the hull's
  support polygon in `REGION_DIRECTIONS` (K) evenly spaced directions: a circumscribed polygon, which reaches at
  most L sin(pi / K) beyond a hull edge of length L (0.012 L for K = 256).
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import torch

from .skeleton import (
    HEAD, JAW, L_COLLAR, L_EYE, L_WRIST, LEFT_HAND_JOINTS, NECK, PELVIS, R_COLLAR, R_EYE, R_WRIST, RIGHT_HAND_JOINTS,
    SPINE1, SPINE2, SPINE3,
)

#: The joints whose skinned vertices make up each body part (by largest skinning weight).
PART_JOINTS: Mapping[str, tuple[int, ...]] = {
    "head": (HEAD, JAW, L_EYE, R_EYE),
    "torso": (PELVIS, SPINE1, SPINE2, SPINE3, NECK, L_COLLAR, R_COLLAR),
    "left_hand": (L_WRIST,) + LEFT_HAND_JOINTS,
    "right_hand": (R_WRIST,) + RIGHT_HAND_JOINTS,
}
#: Directions of the support polygon that stands for a convex hull in `in_convex_region`.
REGION_DIRECTIONS = 256


def vertex_normals(vertices: torch.Tensor, faces: np.ndarray | torch.Tensor) -> torch.Tensor:
    """(..., V, 3) unit vertex normals: the sum of the adjacent faces' cross products (area-weighted normals).

    vertices: (..., V, 3) float, any frame and unit; faces: (F, 3) int vertex indices, counter-clockwise seen from
    outside. A vertex on no face (or only degenerate ones) gets a zero normal.
    """
    f = torch.from_numpy(np.array(faces, np.int64)).to(vertices.device)
    v0, v1, v2 = vertices[..., f[:, 0], :], vertices[..., f[:, 1], :], vertices[..., f[:, 2], :]
    face_normals = torch.linalg.cross(v1 - v0, v2 - v0, dim=-1)                         # (..., F, 3), 2 x area
    normals = torch.zeros_like(vertices)
    for corner in range(3):  # three scatter-adds, one per triangle corner
        normals = normals.index_add(-2, f[:, corner], face_normals)
    length = torch.linalg.norm(normals, dim=-1, keepdim=True)
    return torch.where(length > 0, normals / length.clamp_min(1e-30), torch.zeros_like(normals))


def incident_faces(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """(V, D) int64: the faces (rows of faces (F, 3)) each vertex is a corner of, padded with -1 (D: the largest
    number of faces at one vertex). The adjacency `vertex_normals_at` reads."""
    f = np.asarray(faces, np.int64)
    corner_vertex = f.ravel()
    corner_face = np.repeat(np.arange(len(f)), 3)
    order = np.argsort(corner_vertex, kind="stable")
    vertex, face = corner_vertex[order], corner_face[order]
    count = np.bincount(vertex, minlength=num_vertices)
    slot = np.arange(len(vertex)) - np.repeat(np.cumsum(count) - count, count)
    out = np.full((num_vertices, max(int(count.max(initial=0)), 1)), -1, np.int64)
    out[vertex, slot] = face
    return out


def vertex_normals_at(vertices: torch.Tensor, faces: np.ndarray | torch.Tensor, incident: np.ndarray,
                      ids: torch.Tensor | np.ndarray) -> torch.Tensor:
    """`vertex_normals` (..., K, 3) of the vertices ids (..., K) alone, from their incident faces (`incident_faces`
    of faces): the same sums, without the normals of the rest of the mesh. vertices (..., V, 3), faces (F, 3)."""
    f = torch.from_numpy(np.array(faces, np.int64)).to(vertices.device)
    ids = torch.as_tensor(np.asarray(ids), dtype=torch.int64, device=vertices.device)
    around = torch.from_numpy(np.asarray(incident, np.int64)).to(vertices.device)[ids]        # (..., K, D)
    corners = f[around.clamp_min(0)]                                                          # (..., K, D, 3)
    batch = vertices.shape[:-2]
    flat = corners.reshape(*batch, -1)
    points = torch.take_along_dim(vertices, flat[..., None], -2).reshape(*corners.shape, 3)  # (..., K, D, 3, 3)
    cross = torch.linalg.cross(points[..., 1, :] - points[..., 0, :], points[..., 2, :] - points[..., 0, :], dim=-1)
    normals = torch.where((around >= 0)[..., None], cross, torch.zeros_like(cross)).sum(-2)
    length = torch.linalg.norm(normals, dim=-1, keepdim=True)
    return torch.where(length > 0, normals / length.clamp_min(1e-30), torch.zeros_like(normals))


def part_vertex_ids(body_model: Any) -> dict[str, np.ndarray]:
    """{part: (K,) int64 sorted vertex indices} for the parts of `PART_JOINTS` (module docstring).

    body_model: a `kinematics.body_model.BodyModel` (its lbs_weights (V, 55) and hand_vertex_ids)."""
    owner = np.asarray(body_model.lbs_weights).argmax(-1)
    out = {part: np.flatnonzero(np.isin(owner, joints)).astype(np.int64) for part, joints in PART_JOINTS.items()}
    official = getattr(body_model, "hand_vertex_ids", None)
    if official is not None:
        for side in ("left", "right"):
            out[f"{side}_hand"] = np.sort(np.asarray(official[side], np.int64))
    return out


def signed_distances(points: np.ndarray, surface_points: np.ndarray, surface_normals: np.ndarray) -> np.ndarray:
    """(..., P) signed distance of each point to a surface sampled by its vertices (module docstring): > 0 outside,
    < 0 inside (minus the depth along the nearest vertex's normal).

    points: (..., P, 3); surface_points, surface_normals: (..., S, 3) unit normals, same frame and unit (the
    result is in that unit); leading shapes must broadcast. The nearest vertex comes from one scipy KD-tree per
    leading index (O(P log S) each, where the dense (P, S) distance matrix would be O(P S)).
    """
    from scipy.spatial import cKDTree

    points, surface_points, surface_normals = (np.asarray(a, np.float64) for a in
                                               (points, surface_points, surface_normals))
    lead = np.broadcast_shapes(points.shape[:-2], surface_points.shape[:-2], surface_normals.shape[:-2])
    p = np.broadcast_to(points, lead + points.shape[-2:]).reshape(-1, *points.shape[-2:])
    q = np.broadcast_to(surface_points, lead + surface_points.shape[-2:]).reshape(-1, *surface_points.shape[-2:])
    n = np.broadcast_to(surface_normals, lead + surface_normals.shape[-2:]).reshape(-1, *surface_normals.shape[-2:])
    dist = np.empty(p.shape[:2])
    nearest = np.empty(p.shape[:2], np.int64)
    for b in range(p.shape[0]):  # one tree per surface: the query itself is vectorised over the points
        dist[b], nearest[b] = cKDTree(q[b]).query(p[b])
    rows = np.arange(p.shape[0])[:, None]
    along_normal = ((p - q[rows, nearest]) * n[rows, nearest]).sum(-1)
    return np.where(along_normal < 0, along_normal, dist).reshape(*lead, points.shape[-2])


def in_convex_region(points: np.ndarray, region_points: np.ndarray, margin: np.ndarray | float = 0.0,
                     directions: int = REGION_DIRECTIONS) -> np.ndarray:
    """(..., P) bool: each 2D point lies inside the convex hull of its frame's region points, grown by `margin`
    (module docstring).

    points: (..., P, 2); region_points: (..., R, 2), same unit (px); margin: scalar or (...) per frame, that unit
    (the hull dilated by a disc: its support function plus the margin). NaN region points are left out; NaN
    points and frames with fewer than 3 finite region points are outside.
    """
    angle = 2.0 * np.pi * np.arange(directions) / directions
    u = np.stack([np.cos(angle), np.sin(angle)], -1)                                       # (K, 2)
    region = np.asarray(region_points, np.float64)
    finite = np.isfinite(region).all(-1)
    # support[..., k] = max over finite region points r of u_k . r
    proj = np.where(finite[..., None], np.einsum("...rc,kc->...rk", np.nan_to_num(region), u), -np.inf)
    support = proj.max(-2) + np.asarray(margin, np.float64)[..., None]                      # (..., K)
    pts = np.asarray(points, np.float64)
    inside = (np.einsum("...pc,kc->...pk", np.nan_to_num(pts), u) <= support[..., None, :]).all(-1)
    return inside & np.isfinite(pts).all(-1) & (finite.sum(-1) >= 3)[..., None]
