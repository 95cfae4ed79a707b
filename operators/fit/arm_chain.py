"""Arm kinematics shared by align, refine and smooth: the arm sub-tree's local rotations and rest bones, the hand
points' offsets from the wrist (and their derivative by the shape), the shoulders' swing and twist, and the arm's
depth flips (the configurations one view cannot tell apart)."""
from __future__ import annotations

import math

import numpy as np
import torch

from tamaththul3d.kinematics.body_model import HAND_PARENTS
from tamaththul3d.kinematics.fk import forward_kinematics, local_to_global
from tamaththul3d.kinematics.rotations import rotvec_to_rotmat
from tamaththul3d.kinematics.skeleton import (
    L_ELBOW,
    L_SHOULDER,
    L_WRIST,
    R_ELBOW,
    R_SHOULDER,
    R_WRIST,
    descendant_mask,
)

from .indices import (
    ARM_SLOTS,
    ARM_TREE_JOINTS,
    ARM_TREE_PARENTS,
    HAND_JOINTS,
    HAND_TARGET_JOINTS,
    SIDES,
    SUPERVISED_SMPLX,
)


def local_arm_rotmats(global_orient: torch.Tensor, body_pose: torch.Tensor) -> torch.Tensor:
    """Local rotations of the ARM_TREE_JOINTS.

    global_orient: (..., 3) radians, axis-angle, camera frame; body_pose: (..., 21, 3) radians, parent frames.
    Returns (..., 12, 3, 3) in ARM_TREE_JOINTS order.
    """
    body_idx = torch.as_tensor([j - 1 for j in ARM_TREE_JOINTS[1:]], device=body_pose.device)
    rotvecs = torch.cat((global_orient[..., None, :], body_pose.index_select(-2, body_idx)), dim=-2)
    return rotvec_to_rotmat(rotvecs)


def arm_rest_bones(rest_joints: torch.Tensor) -> dict[str, torch.Tensor]:
    """Rest-pose arm geometry from rest_joints (..., 55, 3) metres.

    Returns `upper_arm` (..., 2, 3) shoulder->elbow and `forearm` (..., 2, 3) elbow->wrist vectors (left, right),
    and `forearm_axes` (..., 2, 3), the unit elbow->wrist direction: the twist axis f in the elbow's (and, at
    rest, the wrist's) local frame, since SMPL-X rest-pose joint frames are all aligned with the model frame.
    """
    sh = rest_joints[..., [L_SHOULDER, R_SHOULDER], :]
    el = rest_joints[..., [L_ELBOW, R_ELBOW], :]
    wr = rest_joints[..., [L_WRIST, R_WRIST], :]
    forearm = wr - el
    return {"upper_arm": el - sh, "forearm": forearm,
            "forearm_axes": forearm / torch.linalg.vector_norm(forearm, dim=-1, keepdim=True)}


def wrist_glob_rotmats(global_orient: torch.Tensor, body_pose: torch.Tensor) -> torch.Tensor:
    """Global wrist rotations (..., 2, 3, 3), (left, right), camera frame, from the SMPL-X parameters."""
    glob = local_to_global(local_arm_rotmats(global_orient, body_pose), ARM_TREE_PARENTS)
    return glob[..., list(ARM_SLOTS["wrist"]), :, :]


def arm_points(global_orient: torch.Tensor, body_pose: torch.Tensor, rest_joints: torch.Tensor,
               transl: torch.Tensor) -> torch.Tensor:
    """Camera-frame positions (N, 6, 3) metres of the SUPERVISED_SMPLX joints, by joints-only FK on the arm tree.

    global_orient (N, 3), body_pose (N, 21, 3) radians; rest_joints (N, 55, 3) metres; transl (N, 3) metres.
    """
    _, joints = forward_kinematics(local_arm_rotmats(global_orient, body_pose),
                                   rest_joints[:, list(ARM_TREE_JOINTS)], ARM_TREE_PARENTS)
    slots = [ARM_TREE_JOINTS.index(j) for j in SUPERVISED_SMPLX]
    return joints[:, slots] + transl[:, None, :]


def shoulder_swing_twist_angles(rotvecs: torch.Tensor, axes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Swing angle [0, pi] and signed twist angle of rotations given as rotation vectors, about unit `axes`.

    rotvecs, axes: (..., 3). Straight from the quaternion q = (v, w) = (sin(a/2) u, cos(a/2)) with w >= 0:
    twist = 2 atan2(v.f, w) and, since the swing's scalar part is sqrt(w^2 + (v.f)^2),
    swing = 2 atan2(|v - (v.f) f|, sqrt(w^2 + (v.f)^2)). Cheaper than a matrix swing-twist inside the Adam loop,
    and equal to `kinematics.rotations.swing_twist`'s split (tested). Gradients are finite at the identity.
    """
    angle = torch.linalg.vector_norm(rotvecs, dim=-1, keepdim=True)
    # sin(a/2)/a = sinc(a / (2 pi)) / 2 with torch.sinc(x) = sin(pi x)/(pi x), smooth at 0.
    v = rotvecs * (0.5 * torch.sinc(angle / (2 * math.pi)))
    w = torch.cos(0.5 * angle)[..., 0]
    sign = torch.where(w < 0, -1.0, 1.0).to(w.dtype)      # |a| > pi: use -q (same rotation) so that w >= 0
    v, w = v * sign[..., None], w * sign
    along = (v * axes).sum(-1)
    perp = torch.linalg.vector_norm(v - along[..., None] * axes, dim=-1)
    twist = 2.0 * torch.atan2(along, w)
    swing = 2.0 * torch.atan2(perp, torch.sqrt(w * w + along * along))
    return swing, twist


def hand_offsets(joints: np.ndarray) -> np.ndarray:
    """(N, 2, 16, 3, ...) metres, camera frame: the 16 hand joints (HAND_JOINTS) minus the wrist, from posed joints
    (N, 55, 3, ...) (trailing axes kept). They depend only on the wrist's global rotation, the finger pose and the
    shape; the fit keeps the first two (their derivative by the betas: `hand_offsets_shape_jacobian`)."""
    return np.stack([joints[:, list(HAND_JOINTS[s])] - joints[:, HAND_JOINTS[s][0], None] for s in SIDES], axis=1)


def hand_offsets_shape_jacobian(glob_rotmats: torch.Tensor, shape_dirs: np.ndarray) -> np.ndarray:
    """(N, 2, 16, 3, K) float64 m per unit beta: how the camera-frame hand offsets (`hand_offsets`) move with each
    of K betas at fixed rotations. glob_rotmats: (N, 55, 3, 3) the posed global rotations (`joints_forward`);
    shape_dirs: (55, 3, K) the rest joints' shape directions (`BodyModel.J_shapedirs[..., :K]`).

    Exact, not linearised: the rest joints are linear in the betas and a hand joint's offset from its wrist is the
    sum, down its finger, of each rest bone (joint - parent) turned by its parent's global rotation, so each
    offset's derivative is the same sum over the bones' shape directions."""
    dirs = torch.as_tensor(np.array(shape_dirs, np.float64), dtype=glob_rotmats.dtype)
    # Offset m is the sum of the bones of the finger joints from the wrist down to m (MANO order, the wrist's
    # column dropped: it has no bone of its own here).
    ancestry = torch.as_tensor(descendant_mask(HAND_PARENTS)[:, 1:], dtype=glob_rotmats.dtype)      # (16, 15)
    out = []
    for side in SIDES:
        joints = np.asarray(HAND_JOINTS[side])                     # wrist + 15 finger joints, SMPL-X indices
        fingers, parents = list(joints[1:]), list(joints[HAND_PARENTS[1:]])
        bones = dirs[fingers] - dirs[parents]                      # (15, 3, K) rest bone directions
        turned = glob_rotmats[:, parents] @ bones                  # (N, 15, 3, K)
        out.append(torch.einsum("ab,nbck->nack", ancestry, turned))
    return torch.stack(out, dim=1).numpy()


def knuckle_offsets(rest_joints: torch.Tensor, wrist_glob: torch.Tensor) -> torch.Tensor:
    """(N, 2, 5, 3) m, camera frame: the wrist and four knuckles (HAND_TARGET_JOINTS) minus the wrist, turned by
    the wrists' global rotations wrist_glob (N, 2, 3, 3); rest_joints (N, 55, 3) m. The knuckles hang from the
    wrist alone, and SMPL-X rest frames are the model frame, so the rest offsets turned by the wrist are exact."""
    offsets = torch.stack([rest_joints[:, list(HAND_TARGET_JOINTS[s])] - rest_joints[:, HAND_TARGET_JOINTS[s][0], None]
                           for s in SIDES], dim=1)                                   # (N, 2, 5, 3) wrist frame
    return torch.einsum("nsij,nsmj->nsmi", wrist_glob, offsets)


def depth_flipped_arm(shoulder: torch.Tensor, elbow: torch.Tensor, wrist: torch.Tensor, flip_upper: torch.Tensor,
                      flip_forearm: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(elbow, wrist) (..., 3) m, camera frame (pinhole at the origin): the arm's other depth configurations.

    Seen through a pinhole, a bone of known length whose near joint is placed can put its far joint at two points of
    that joint's viewing ray: its depth is two-fold. With flip_upper (...,) bool the elbow moves to the other point
    of its ray at the upper arm's length from the shoulder; the wrist then goes to the point of its own ray at the
    forearm's length from the (moved) elbow on the same side of the elbow in depth as before, or (flip_forearm) on
    the other side. The pixels of all three joints and both bone lengths are kept; where a moved elbow leaves the
    wrist's ray out of the forearm's reach, the wrist goes to the ray's point nearest the elbow (the forearm then
    shorter, the pixel still kept). shoulder, elbow, wrist: (..., 3) m, camera frame, in front of the camera."""
    def dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return (a * b).sum(-1)

    u_elbow = elbow / torch.linalg.vector_norm(elbow, dim=-1, keepdim=True)
    # The two points of a ray t u at distance L from c have t1 + t2 = 2 u.c: the other one without a square root.
    far_elbow = (2 * dot(u_elbow, shoulder) - torch.linalg.vector_norm(elbow, dim=-1))[..., None] * u_elbow
    elbow_new = torch.where(flip_upper[..., None], far_elbow, elbow)
    u_wrist = wrist / torch.linalg.vector_norm(wrist, dim=-1, keepdim=True)
    away = torch.sign(torch.linalg.vector_norm(wrist, dim=-1) - dot(u_wrist, elbow))   # +1: beyond the elbow's depth
    along = dot(u_wrist, elbow_new)
    reach2 = dot(wrist - elbow, wrist - elbow) - (dot(elbow_new, elbow_new) - along ** 2)
    side = torch.where(flip_forearm, -away, away)
    wrist_new = (along + side * torch.sqrt(reach2.clamp_min(0)))[..., None] * u_wrist
    return elbow_new, wrist_new
