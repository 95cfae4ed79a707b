"""Ground truth whose hands stay out of the body: the arm correction behind every synthetic sequence.

The generator (synthetic/motion.py) chooses its arms in joint space (key poses, minimum-jerk moves, a sign's own
movement), so without a check a hand can end inside the torso (the rest pose in front of the belly, signs on the
chest), inside the other hand (two-handed signs) or inside the head. A truth like that penalises every fit that
keeps its hands out of the body. `keep_hands_out` moves the arms out, by construction:

1. Pose the mesh of the hands, head and torso (`ClearanceMesh`: those vertices and the triangles around them,
   skinned as smplx does) and measure, per frame and hand, the signed distance of every hand vertex to the head,
   torso and other hand surfaces with the rule of `kinematics.surface.signed_distances` (the nearest surface
   vertex; inside: minus the depth along its normal), the rule the contact metrics use.
2. On each frame where a hand vertex is deeper than `TRIGGER_DEPTH_M`, a damped Gauss-Newton solve turns that
   arm's four location parameters (shoulder elevation, forward swing, internal rotation, elbow flexion;
   `motion.ARM_PARAMETERS[:4]`) by the least that brings every hand vertex near a part (`CANDIDATE_GAP_M`) to
   `TARGET_GAP_M` outside the tangent plane of its nearest surface vertex (the part held still, the Jacobian
   by finite differences of the skinning).
3. The per-frame turns are spread in time: each frame takes the largest turn within `RAMP_S` (by its norm), and
   that is averaged with a Hann window of the same half-width, so a correction fades in and out over about
   2 x RAMP_S, as a minimum-jerk move would, and a frame farther than that from every frame a round corrected
   keeps its parameters bit for bit.
4. Repeat from 1 on the corrected arms, for the frames a round changed (`MAX_ROUNDS`): a frame the spread
   under-corrected, or a hand a turn moved into another part, is solved again.

The correction is deterministic (no random draw) and vectorised over frames; the loops are over rounds, solver
iterations and, for the nearest-vertex queries, over the frames whose hand boxes meet a part's box (one KD-tree
per frame and part, as `signed_distances` builds them).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import torch

from tamaththul3d.kinematics.skeleton import L_ELBOW, L_SHOULDER, R_ELBOW, R_SHOULDER

__all__ = [
    "PENETRATION_TOLERANCE_M", "TRIGGER_DEPTH_M", "TARGET_GAP_M", "CANDIDATE_GAP_M", "RAMP_S", "MAX_ROUNDS",
    "ClearanceMesh", "clearance_mesh", "pose_clearance_mesh", "hand_depths", "keep_hands_out", "spread_in_time",
]

#: How deep (m) a ground-truth hand vertex may lie inside the head, torso or other hand. Below what the metric
#: itself resolves: on the stand-in mesh the hands' edges are 7 mm long (median), the head's 9 mm and the torso's
#: 20 mm, and the nearest-vertex signed distance reads a point of the surface between vertices as a few mm in or
#: out; and under the 5 mm penetration p95 that the real-clip benchmarks hold the avatar to.
PENETRATION_TOLERANCE_M = 0.002
#: A frame is corrected where a hand vertex is deeper than this (m): half the tolerance, so that the solve's
#: linearisation error (the turn is solved against tangent planes) stays inside it.
TRIGGER_DEPTH_M = 0.5 * PENETRATION_TOLERANCE_M
#: Where the solve puts the vertices it moves (m outside their nearest surface vertex's tangent plane): a quarter
#: of the tolerance, so that a corrected hand touches rather than floats.
TARGET_GAP_M = 0.25 * PENETRATION_TOLERANCE_M
#: Hand vertices closer than this (m) to a part take part in the solve, so that the turn cannot push a vertex that
#: was outside into it: the depth of the deepest penetrations the generator's arms make (~30 mm), since a turn
#: that undoes one moves the rest of the hand by about as much.
CANDIDATE_GAP_M = 0.03
#: Half-width (s) of the spread of a correction in time. A correction fades in over about 2 x RAMP_S = 0.4 s; a
#: minimum-jerk move over D rad in T s peaks at 1.875 D / T, so the largest turns this solve makes (~0.5-1 rad)
#: stay near the generator's own peak speed (motion.ARM_PEAK_SPEED, 5 rad/s). At 0.1 s a corrected joint turned
#: 22 degrees in one frame on a 450-frame motion, against 12 for the arms as drawn.
RAMP_S = 0.2
#: Rounds of pose -> measure -> solve -> spread (each round solves what the spread of the last left in).
MAX_ROUNDS = 8
#: Gauss-Newton iterations per round, the finite-difference step (rad), the damping (m^2 per rad^2: tiny next to
#: a hand vertex's squared lever arm of ~0.1-0.3 m^2) and the largest turn per iteration (rad).
SOLVER_ITERATIONS = 10
FD_STEP_RAD = 1e-4
DAMPING = 1e-6
MAX_STEP_RAD = 0.1
#: Body parts a hand must stay out of, in the order of `hand_depths`' last axis ("other_hand": the other side's).
PARTS = ("head", "torso", "other_hand")
#: (shoulder, elbow) SMPL-X joints of the (left, right) arm: the joints the location parameters turn.
ARM_JOINTS = ((L_SHOULDER, L_ELBOW), (R_SHOULDER, R_ELBOW))
SIDES = ("left", "right")

#: Callable (arm parameters (M, 7), side 0 left / 1 right) -> (shoulder, elbow) local rotation matrices (M, 3, 3).
ArmRotmats = Callable[[np.ndarray, int], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class ClearanceMesh:
    """The body model's hands, head and torso, to be posed without the rest of the mesh.

    vertex_ids (U,) int64: mesh vertices kept (the parts' and those of the triangles touching them, so that each
    part vertex's normal is its normal on the whole mesh); parts: {"head", "torso", "left_hand", "right_hand"} ->
    (K,) int64 indices into vertex_ids; faces (F, 3) int64 into vertex_ids; v_template (U, 3) m; shapedirs
    (U, 3, B), exprdirs (U, 3, E); posedirs (3 U, 486) scipy CSR (row 3 u + c; pose feature R - I of joints
    1..54); weights (U, 55) scipy CSR: the skinning weights; vertex_faces (U, F) scipy CSR: 1 where the vertex is a
    corner of the face (the normals' sums)."""
    vertex_ids: np.ndarray
    parts: dict[str, np.ndarray]
    faces: np.ndarray
    v_template: np.ndarray
    shapedirs: np.ndarray
    exprdirs: np.ndarray
    posedirs: Any
    weights: Any
    vertex_faces: Any


_MESHES: dict[str, ClearanceMesh] = {}


def clearance_mesh(body_model: Any) -> ClearanceMesh:
    """The ClearanceMesh of `body_model` (a kinematics.body_model.BodyModel), built once per model identity."""
    import scipy.sparse

    from tamaththul3d.kinematics.surface import part_vertex_ids

    key = str(body_model.identity)
    if key in _MESHES:
        return _MESHES[key]
    parts = part_vertex_ids(body_model)
    part_ids = np.unique(np.concatenate([parts[p] for p in ("head", "torso", "left_hand", "right_hand")]))
    faces = np.asarray(body_model.faces, np.int64)
    touching = faces[np.isin(faces, part_ids).any(-1)]
    ids = np.union1d(part_ids, touching.ravel())
    posedirs = np.asarray(body_model.posedirs, np.float64)[ids]                              # (U, 3, 486)
    mesh = ClearanceMesh(
        vertex_ids=ids, parts={p: np.searchsorted(ids, parts[p]) for p in ("head", "torso", "left_hand",
                                                                             "right_hand")},
        faces=np.searchsorted(ids, touching), v_template=np.asarray(body_model.v_template, np.float64)[ids],
        shapedirs=np.asarray(body_model.shapedirs, np.float64)[ids],
        exprdirs=np.asarray(body_model.exprdirs, np.float64)[ids],
        posedirs=scipy.sparse.csr_matrix(posedirs.reshape(-1, posedirs.shape[-1])),
        weights=scipy.sparse.csr_matrix(np.asarray(body_model.lbs_weights, np.float64)[ids]),
        vertex_faces=scipy.sparse.csr_matrix((np.ones(touching.size), (np.searchsorted(ids, touching).ravel(),
                                               np.repeat(np.arange(len(touching)), 3))),
                                              shape=(len(ids), len(touching))))
    _MESHES[key] = mesh
    return mesh


def _posed_shape(mesh: ClearanceMesh, rel_rotmats: np.ndarray, betas: np.ndarray, expression: np.ndarray,
                 ) -> np.ndarray:
    """(N, U, 3) m, model frame, before skinning: template + shape and expression blend shapes + pose blend shapes
    (smplx's v_posed). rel_rotmats (N, 55, 3, 3) local rotations (full pose); betas (N, B); expression (N, E)."""
    nb, ne = betas.shape[-1], expression.shape[-1]
    # shaped[n, u, c] = v_template[u, c] + sum_l betas[n, l] shapedirs[u, c, l] + sum_l expr[n, l] exprdirs[u, c, l]
    shaped = (mesh.v_template + np.einsum("nl,ucl->nuc", betas, mesh.shapedirs[..., :nb])
              + np.einsum("nl,ucl->nuc", expression, mesh.exprdirs[..., :ne]))
    feature = (rel_rotmats[:, 1:] - np.eye(3)).reshape(len(rel_rotmats), -1)                 # (N, 486)
    return shaped + (mesh.posedirs @ feature.T).T.reshape(shaped.shape)


def _skin(mesh: ClearanceMesh, v_posed: np.ndarray, glob_rotmats: np.ndarray, joints: np.ndarray,
          rest_joints: np.ndarray, rows: np.ndarray | slice = slice(None)) -> np.ndarray:
    """Linear blend skinning of the mesh's vertices `rows`: (N, R, 3) m, model frame (no transl).

    smplx's skinning: T[n, u] = sum_j w[u, j] A[n, j] with A[n, j] = [glob_j, joints_j - glob_j rest_j] (3 x 4),
    p[n, u] = T[n, u] [v_posed[n, u]; 1]; the weights (R, 55) as a sparse matrix. v_posed (N, R, 3)
    (`_posed_shape` of those rows); glob_rotmats (N, 55, 3, 3), joints (N, 55, 3), rest_joints (N, 55, 3) m."""
    n = len(v_posed)
    offset = joints - np.einsum("njab,njb->nja", glob_rotmats, rest_joints)
    affine = np.concatenate([glob_rotmats, offset[..., None]], -1)                           # (N, 55, 3, 4)
    blended = mesh.weights[rows] @ affine.transpose(1, 0, 2, 3).reshape(affine.shape[1], -1)  # (R, N 12)
    blended = blended.reshape(-1, n, 3, 4).transpose(1, 0, 2, 3)                               # (N, R, 3, 4)
    return (blended[..., :3] * v_posed[..., None, :]).sum(-1) + blended[..., 3]


def pose_clearance_mesh(mesh: ClearanceMesh, body_model: Any, rel_rotmats: np.ndarray, betas: np.ndarray,
                        expression: np.ndarray, chunk: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (N, U, 3) m model frame, v_posed (N, U, 3)) of the clearance mesh for local rotations rel_rotmats
    (N, 55, 3, 3), betas (N, B), expression (N, E); equal to the full mesh's vertices at mesh.vertex_ids
    (smplx.SMPLX without transl). Frames go in chunks of `chunk` (the skinning's gathers take ~2 MB per frame)."""
    vertices, posed = [], []
    for a in range(0, len(rel_rotmats), chunk):
        rot, b, e = rel_rotmats[a:a + chunk], betas[a:a + chunk], expression[a:a + chunk]
        rest = body_model.rest_joints(torch.from_numpy(b), torch.from_numpy(e))
        glob, joints = body_model.joints_forward(torch.from_numpy(rot), rest)
        v_posed = _posed_shape(mesh, rot, b, e)
        vertices.append(_skin(mesh, v_posed, glob.numpy(), joints.numpy(), rest.numpy()))
        posed.append(v_posed)
    if not vertices:
        empty = np.zeros((0, len(mesh.vertex_ids), 3))
        return empty, empty
    return np.concatenate(vertices), np.concatenate(posed)


@dataclass
class HandGaps:
    """Signed distances of every hand vertex to each part (`PARTS`), per frame and side.

    distance (N, 2, H, 3) m (inf where the part's box is too far from the hand's for a vertex to come within
    CANDIDATE_GAP_M); nearest_points, nearest_normals (N, 2, H, 3, 3): the part's nearest surface vertex and its
    unit normal (NaN where not measured)."""
    distance: np.ndarray
    nearest_points: np.ndarray
    nearest_normals: np.ndarray

    def depth(self) -> np.ndarray:
        """(N, 2) m: the deepest hand vertex inside any part, 0 where none is inside."""
        return np.maximum(-self.distance.min(axis=(-2, -1)), 0.0)


def _vertex_normals(mesh: ClearanceMesh, vertices: np.ndarray) -> np.ndarray:
    """(N, U, 3) unit area-weighted vertex normals of posed clearance-mesh vertices (N, U, 3), as
    `kinematics.surface.vertex_normals` sums them (the adjacent faces' cross products), the sum as one sparse
    product with the vertex-face incidence."""
    f = mesh.faces
    a, b = vertices[:, f[:, 1]] - vertices[:, f[:, 0]], vertices[:, f[:, 2]] - vertices[:, f[:, 0]]
    cross = np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                      a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], -1)                        # (N, F, 3)
    summed = mesh.vertex_faces @ cross.transpose(1, 0, 2).reshape(len(f), -1)                  # (U, N 3)
    summed = summed.reshape(-1, len(vertices), 3).transpose(1, 0, 2)
    length = np.linalg.norm(summed, axis=-1, keepdims=True)
    return np.where(length > 0, summed / np.maximum(length, 1e-30), 0.0)


def hand_depths(mesh: ClearanceMesh, vertices: np.ndarray) -> HandGaps:
    """The HandGaps of posed clearance-mesh vertices (N, U, 3) m (any frame, one per row).

    The signed distance is `kinematics.surface.signed_distances`' rule (outside: distance to the nearest surface
    vertex; inside: minus the depth along its normal). A part is measured on the frames where its bounding box,
    grown by CANDIDATE_GAP_M, meets the hand's; the normals are computed at the nearest vertices alone."""
    from scipy.spatial import cKDTree

    n, hands = len(vertices), [mesh.parts[f"{s}_hand"] for s in SIDES]
    size = len(hands[0])
    dist = np.full((n, 2, size, len(PARTS)), np.inf)
    nearest = np.zeros((n, 2, size, len(PARTS)), np.int64)
    surfaces = {p: mesh.parts[p] for p in ("head", "torso", "left_hand", "right_hand")}
    boxes = {p: (vertices[:, ids].min(1) - CANDIDATE_GAP_M, vertices[:, ids].max(1) + CANDIDATE_GAP_M)
             for p, ids in surfaces.items()}
    part_of = lambda side, k: PARTS[k] if PARTS[k] != "other_hand" else f"{SIDES[1 - side]}_hand"  # noqa: E731
    near = np.zeros((n, 2, len(PARTS)), bool)
    for side in range(2):
        lo, hi = boxes[f"{SIDES[side]}_hand"]
        for k in range(len(PARTS)):
            plo, phi = boxes[part_of(side, k)]
            near[:, side, k] = ((lo <= phi) & (hi >= plo)).all(-1)
    for frame in np.flatnonzero(near.any((1, 2))):  # one KD-tree per frame and part, as signed_distances builds
        for side, k in zip(*np.nonzero(near[frame])):
            # The part's vertices inside the hand's grown box: every one a hand vertex can be within
            # CANDIDATE_GAP_M of, or inside the part by less than that, is among them.
            ids = surfaces[part_of(side, k)]
            lo, hi = boxes[f"{SIDES[side]}_hand"][0][frame], boxes[f"{SIDES[side]}_hand"][1][frame]
            ids = ids[((vertices[frame, ids] >= lo) & (vertices[frame, ids] <= hi)).all(-1)]
            if not len(ids):
                continue
            dist[frame, side, :, k], found = cKDTree(vertices[frame, ids]).query(vertices[frame, hands[side]])
            nearest[frame, side, :, k] = ids[found]
    dist[dist > CANDIDATE_GAP_M] = np.inf        # beyond the box's reach the nearest vertex may not be the part's
    measured = np.isfinite(dist)
    normals = np.take_along_axis(_vertex_normals(mesh, vertices), nearest.reshape(n, -1, 1), 1)
    normals = normals.reshape(nearest.shape + (3,))
    points = np.take_along_axis(vertices, nearest.reshape(n, -1, 1), 1).reshape(nearest.shape + (3,))
    query = np.stack([vertices[:, ids] for ids in hands], 1)[:, :, :, None]                  # (N, 2, H, 1, 3)
    along = ((query - points) * normals).sum(-1)
    distance = np.where(measured, np.where(along < 0, along, dist), np.inf)
    points[~measured], normals[~measured] = np.nan, np.nan
    return HandGaps(distance, points, normals)


def spread_in_time(turns: np.ndarray, half_width: int) -> np.ndarray:
    """(N, D) per-frame corrections spread over +-half_width frames (module docstring, step 3): each frame takes
    the largest-norm correction within half_width, then a Hann window of half-width `half_width` (normalised)
    averages them. Zero far from every nonzero row; half_width 0 returns the input."""
    if half_width <= 0 or not turns.any():
        return turns.copy()
    n, w = len(turns), int(half_width)
    padded = np.concatenate([np.zeros((w, turns.shape[1])), turns, np.zeros((w, turns.shape[1]))])
    windows = np.stack([padded[s:s + n] for s in range(2 * w + 1)])                         # (2w+1, N, D)
    largest = np.take_along_axis(windows, np.linalg.norm(windows, axis=-1).argmax(0)[None, :, None], 0)[0]
    kernel = np.hanning(2 * w + 3)[1:-1]
    kernel /= kernel.sum()
    padded = np.concatenate([np.zeros((w, turns.shape[1])), largest, np.zeros((w, turns.shape[1]))])
    return sum(kernel[s] * padded[s:s + n] for s in range(2 * w + 1))


def _solve_side(mesh: ClearanceMesh, body_model: Any, side: int, frames: np.ndarray, rel_rotmats: np.ndarray,
                arms: np.ndarray, arm_rotmats: ArmRotmats, rest_joints: np.ndarray, v_posed: np.ndarray,
                gaps: HandGaps) -> np.ndarray:
    """(F, 4) rad: the turn of side's location parameters on `frames` (F,) (module docstring, step 2).

    rel_rotmats (N, 55, 3, 3), arms (N, 2, 7) rad, rest_joints (N, 55, 3) m, v_posed (N, U, 3) m and gaps (N
    frames) describe the current motion; the parts and the hand's pose blend shapes are held still."""
    hand = mesh.parts[f"{SIDES[side]}_hand"]
    planes = np.nan_to_num(gaps.nearest_points[frames, side]), np.nan_to_num(gaps.nearest_normals[frames, side])
    candidate = gaps.distance[frames, side] < CANDIDATE_GAP_M                                   # (F, H, 3)
    count, steps = len(frames), np.concatenate([np.zeros((1, 4)), FD_STEP_RAD * np.eye(4)])  # (5, 4)
    rest = np.tile(rest_joints[frames], (len(steps), 1, 1))
    posed = np.tile(v_posed[frames][:, hand], (len(steps), 1, 1))
    base = np.tile(rel_rotmats[frames], (len(steps), 1, 1, 1))
    turn = np.zeros((count, 4))
    for _ in range(SOLVER_ITERATIONS):
        trial = np.repeat(arms[frames, side][None], len(steps), 0)                             # (5, F, 7)
        trial[..., :4] += turn[None] + steps[:, None]
        shoulder, elbow = arm_rotmats(trial.reshape(-1, 7), side)
        rot = base.copy()
        rot[:, ARM_JOINTS[side][0]], rot[:, ARM_JOINTS[side][1]] = shoulder, elbow
        glob, joints = body_model.joints_forward(torch.from_numpy(rot), torch.from_numpy(rest))
        p = _skin(mesh, posed, glob.numpy(), joints.numpy(), rest, hand).reshape(len(steps), count, -1, 3)
        # d[s, f, h, k] = (p[s, f, h] - q[f, h, k]) . n[f, h, k]: the plane distance of each trial
        d = np.einsum("sfhkc,fhkc->sfhk", p[:, :, :, None] - planes[0][None], planes[1])
        jac = np.moveaxis((d[1:] - d[0]) / FD_STEP_RAD, 0, -1)                                  # (F, H, 3, 4)
        active = candidate & (d[0] < TARGET_GAP_M)
        if not active.any():
            break
        jac = jac * active[..., None]
        residual = np.where(active, TARGET_GAP_M - d[0], 0.0)
        normal = np.einsum("fhki,fhkj->fij", jac, jac) + DAMPING * np.eye(4)
        rhs = np.einsum("fhki,fhk->fi", jac, residual) - DAMPING * turn
        step = np.linalg.solve(normal, rhs[..., None])[..., 0]
        size = np.linalg.norm(step, axis=-1, keepdims=True)
        turn += step * np.minimum(1.0, MAX_STEP_RAD / np.maximum(size, 1e-12))
    return turn


def keep_hands_out(rel_rotmats: np.ndarray, arms: np.ndarray, arm_rotmats: ArmRotmats, betas: np.ndarray,
                   expression: np.ndarray, body_model: Any, fps: float) -> np.ndarray:
    """(N, 2, 7) rad: the arm parameters `arms` (N, 2, 7) (left, right; motion.ARM_PARAMETERS) of one segment,
    turned so that no hand vertex lies deeper than TRIGGER_DEPTH_M inside the head, torso or other hand (module
    docstring); rows far from every correction are returned unchanged.

    rel_rotmats (N, 55, 3, 3): the segment's local rotations (full pose, hands_mean included) for `arms`;
    arm_rotmats: the generator's map from arm parameters to the shoulder and elbow local rotations (`ArmRotmats`);
    betas (N, B), expression (N, E); body_model: a kinematics.body_model.BodyModel (the mesh kept apart);
    fps: the frame rate (the spread's half-width is RAMP_S x fps frames)."""
    mesh = clearance_mesh(body_model)
    arms, rot = np.array(arms, np.float64), np.array(rel_rotmats, np.float64)
    betas, expression = np.asarray(betas, np.float64), np.asarray(expression, np.float64)
    rest = body_model.rest_joints(torch.from_numpy(betas), torch.from_numpy(expression)).numpy()
    n, half_width = len(arms), int(round(RAMP_S * fps))
    deep = np.zeros((n, 2), bool)
    todo = np.arange(n)
    for round_ in range(MAX_ROUNDS):
        vertices, v_posed = pose_clearance_mesh(mesh, body_model, rot[todo], betas[todo], expression[todo])
        gaps = hand_depths(mesh, vertices)
        depth = gaps.depth()
        deep[todo] = depth > TRIGGER_DEPTH_M
        if not deep[todo].any():
            break
        changed = np.zeros(n, bool)
        # Where both hands are in something, the deeper one moves this round: two hands that each move out of the
        # other by the whole depth overshoot, and each solve holds the other hand still.
        moving = deep[todo] & ~(deep[todo].all(-1, keepdims=True) & (depth < depth[:, ::-1]))
        for side in range(2):
            rows = np.flatnonzero(moving[:, side])
            if not len(rows):
                continue
            turns = np.zeros((n, 4))
            turns[todo[rows]] = _solve_side(mesh, body_model, side, rows, rot[todo], arms[todo], arm_rotmats,
                                            rest[todo], v_posed, gaps)
            turns = spread_in_time(turns, half_width)
            moved = np.flatnonzero(np.abs(turns).sum(-1) > 0)
            arms[moved, side, :4] += turns[moved]
            rot[moved, ARM_JOINTS[side][0]], rot[moved, ARM_JOINTS[side][1]] = arm_rotmats(arms[moved, side], side)
            changed[moved] = True
        todo = np.flatnonzero(changed)
    return arms
