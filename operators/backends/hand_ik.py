"""Closed-form inverse kinematics: 21 hand landmarks -> MANO-format rotations on the body model's hand skeleton.

MediaPipe Hands gives 21 landmarks (wrist, 4 per finger) in metres, camera axes, but no rotations. The hand table
wants MANO's format: a wrist rotation in the camera frame plus 15 finger-joint rotations, each in its parent's
frame. Both are recovered here without optimisation, for every frame at once:

1. wrist: the rotation that best maps the template's wrist->knuckle directions (index, middle, pinky, ring MCP)
   onto the observed ones (Kabsch / SVD, `roma.rigid_vectors_registration`);
2. fingers, one tree level at a time (all five fingers together): the bone from a joint to its child, seen in the
   parent's frame, fixes the joint's rotation up to a twist about the bone (swing = the shortest rotation taking
   the template bone direction onto the observed one). The twist of a finger's first joint is observable from the
   finger's flexion plane (the plane of its bent bones): it turns the template's flexion axis into the observed
   plane's normal, faded out as the finger straightens (the plane is then undefined). The two distal joints are
   hinges, and their swings (taken in the twisted frame) are exactly their flexion.

The template is the body model's own hand (`BodyModel.hand_rest_joints`), extended by five fingertips on the
distal bone lines, so the rotations drive the SMPL-X hand directly. Rotations are relative to the template's rest
pose, i.e. the FLAT hand (hand_pose_convention "flat"); the left hand is solved on the left template, so nothing
is mirrored (left_hand_mirrored "false"). MediaPipe's world landmarks have MediaPipe's own hand size, not the
body's: `lift_hands` fits a per-frame scale so that FK of the result lands on the landmarks.

Index conventions: "MANO order" = the 16 hand joints of SMPL-X/MANO (0 wrist, 1-3 index, 4-6 middle, 7-9 pinky,
10-12 ring, 13-15 thumb); "hand21" = MANO order + fingertips 16-20 (index, middle, pinky, ring, thumb tips);
"MediaPipe order" = 0 wrist, thumb 1-4, index 5-8, middle 9-12, ring 13-16, pinky 17-20.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import roma
import torch

from tamaththul3d.kinematics.fk import forward_kinematics
from tamaththul3d.kinematics.rotations import rotmat_to_rotvec, rotvec_to_rotmat

from ..fit.indices import (
    HAND21_FROM_MEDIAPIPE,
    HAND21_PARENTS,
    MANO_FROM_MEDIAPIPE,
    MEDIAPIPE_FROM_HAND21,
    TIPS_FROM_MEDIAPIPE,
)

if TYPE_CHECKING:
    from tamaththul3d.kinematics.body_model import BodyModel

__all__ = [
    "MANO_FROM_MEDIAPIPE", "TIPS_FROM_MEDIAPIPE", "HAND21_FROM_MEDIAPIPE", "MEDIAPIPE_FROM_HAND21", "HAND21_PARENTS",
    "HandSkeleton", "HandLift", "hand_skeleton", "lift_hands", "hand_keypoints_fk",
]


_FINGER_BASES = torch.tensor([1, 4, 7, 10, 13])       # first joint of index, middle, pinky, ring, thumb
_PALM_KNUCKLES = torch.tensor([1, 4, 7, 10])          # the rigid palm: wrist -> index/middle/pinky/ring MCP
_TIPS = torch.tensor([16, 17, 18, 19, 20])
#: Joints solved at tree level 1, 2, 3 (all five fingers at once) and the child whose bone direction fixes each.
_LEVELS = (_FINGER_BASES, _FINGER_BASES + 1, _FINGER_BASES + 2)
_LEVEL_CHILDREN = (_FINGER_BASES + 1, _FINGER_BASES + 2, _TIPS)

#: The finger's bend (|d1 x d2| + |d2 x d3| of its unit bone directions) below which the flexion plane is too
#: ill-defined to set the first joint's twist (no twist), and above which it is fully trusted; linear in between,
#: so the twist fades in continuously as a finger bends (0.15 ~ 9 degrees of total bend, 0.35 ~ 20).
TWIST_BEND_LOW, TWIST_BEND_HIGH = 0.15, 0.35


@dataclass(frozen=True)
class HandSkeleton:
    """The template hand of one side, wrist at the origin, SMPL-X model frame, rest pose = the flat hand.

    rest_joints: (21, 3) float64 metres, hand21 order (16 MANO joints + 5 tips), wrist-relative.
    flexion_axes: (5, 3) float64 unit vectors, rest frame, per finger (MANO finger order): the axis about which
        the finger's two distal joints flex (positive angle = towards the palm), orthogonal to the first bone.
    parents: HAND21_PARENTS.
    """
    side: str
    rest_joints: torch.Tensor
    flexion_axes: torch.Tensor
    parents: tuple[int, ...] = HAND21_PARENTS


@dataclass(frozen=True)
class HandLift:
    """Result of `lift_hands` for N hands of one side (float64 tensors).

    global_orient: (N, 3) axis-angle radians, the wrist's rotation from the template (model) frame to the camera
        frame; hand_pose: (N, 15, 3) axis-angle radians, MANO joints 1..15 in their parent's frame, relative to the
        flat hand; scale: (N,) observed hand size / template hand size (MediaPipe's size is its own, not the
        subject's); keypoints_3d: (N, 21, 3) metres, MediaPipe order, wrist-relative, camera axes: FK of the lifted
        pose on the template times `scale`, i.e. what the rotations reproduce of the input.
    """
    global_orient: torch.Tensor
    hand_pose: torch.Tensor
    scale: torch.Tensor
    keypoints_3d: torch.Tensor


def _unit(vectors: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    return vectors / torch.linalg.vector_norm(vectors, dim=-1, keepdim=True).clamp_min(eps)


def hand_skeleton(body_model: "BodyModel", side: str, betas: np.ndarray | None = None) -> HandSkeleton:
    """The template of one hand from the body model: its 16 rest joints plus fingertips, and flexion axes.

    body_model: a kinematics.body_model.BodyModel (official SMPL-X or the stand-in). side: 'left' | 'right'.
    betas: (B,) SMPL-X shape coefficients or None (the mean shape).

    Fingertips: the body model has no tip joints, so each tip is put on the distal bone's line (joint2 -> joint3),
    at the farthest extent, along that line, of the mesh vertices skinned mostly to the distal joint.
    Flexion axes: MANO's mean hand is a relaxed, curled hand, so the mean rotations of each finger's two distal
    joints point along its flexion axis; where the model's mean hand is (nearly) flat, the axis falls back to
    bone x palm normal (palm normal from the knuckles and the side's chirality).
    """
    joints16 = np.asarray(body_model.hand_rest_joints(side, betas), dtype=np.float64)
    joints16 = joints16 - joints16[0]
    distal = joints16[[3, 6, 9, 12, 15]]
    distal_dirs = distal - joints16[[2, 5, 8, 11, 14]]
    distal_len = np.linalg.norm(distal_dirs, axis=-1)
    distal_dirs = distal_dirs / distal_len[:, None]
    tip_len = _tip_lengths(body_model, side, distal_len)
    tips = distal + tip_len[:, None] * distal_dirs
    rest = np.concatenate([joints16, tips], axis=0)

    bases = rest[[1, 4, 7, 10, 13]]
    first_bones = rest[[2, 5, 8, 11, 14]] - bases
    first_bones /= np.linalg.norm(first_bones, axis=-1, keepdims=True)
    mean = np.asarray(body_model.hands_mean_left if side == "left" else body_model.hands_mean_right,
                      dtype=np.float64).reshape(5, 3, 3)  # finger, joint 1..3, rotvec
    axes = mean[:, 1] + mean[:, 2]
    # Geometric fallback: the palm's x (wrist -> middle MCP) and y (pinky MCP -> index MCP); the palm faces
    # -(x cross y) for a right hand and +(x cross y) for a left one (the mirror image).
    palm_x = rest[4] / np.linalg.norm(rest[4])
    palm_y = rest[1] - rest[7]
    palmward = np.cross(palm_x, palm_y) * (-1.0 if side == "right" else 1.0)
    geometric = np.cross(first_bones, palmward / np.linalg.norm(palmward))
    flat_mean = np.linalg.norm(axes, axis=-1) < 0.05
    axes = np.where(flat_mean[:, None], geometric, axes)
    axes = axes - (axes * first_bones).sum(-1, keepdims=True) * first_bones  # orthogonal to the first bone
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    return HandSkeleton(side, torch.from_numpy(rest), torch.from_numpy(axes))


def _tip_lengths(body_model: "BodyModel", side: str, distal_len: np.ndarray) -> np.ndarray:
    """(5,) metres from each distal joint to its fingertip, from the mesh (mean shape), scaled with the bone."""
    from tamaththul3d.kinematics.body_model import HAND_JOINTS

    smplx_joints = np.asarray(HAND_JOINTS[side])
    distal_ids = smplx_joints[[3, 6, 9, 12, 15]]
    parent_ids = smplx_joints[[2, 5, 8, 11, 14]]
    rest = body_model.J_template
    owner = np.argmax(body_model.lbs_weights, axis=1)
    lengths = np.empty(5)
    for finger, (j, p) in enumerate(zip(distal_ids, parent_ids)):  # five fingers, once per skeleton
        direction = rest[j] - rest[p]
        bone_len = np.linalg.norm(direction)
        verts = body_model.v_template[owner == j]
        if len(verts) == 0:
            raise ValueError(f"the body model skins no vertex mainly to joint {j} ({side} distal finger joint); "
                             "it cannot place the fingertip. Is the file a complete SMPL-X model?")
        extent = ((verts - rest[j]) @ direction).max() / bone_len
        lengths[finger] = extent / bone_len * distal_len[finger]  # same ratio to the bone for any shape
    return lengths


def _shortest_rotation(src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) taking unit vectors `src` (..., 3) onto `dst` (..., 3) about src x dst.

    For opposite vectors (a bone folded back on itself) the axis is any direction orthogonal to `src`.
    """
    cross = torch.linalg.cross(src, dst)
    sin = torch.linalg.vector_norm(cross, dim=-1, keepdim=True)
    cos = (src * dst).sum(-1, keepdim=True)
    angle = torch.atan2(sin, cos)
    # Orthogonal fallback axis: src x e, with e the basis vector least aligned with src.
    basis = torch.eye(3, dtype=src.dtype, device=src.device)[src.abs().argmin(-1)]
    fallback = _unit(torch.linalg.cross(src, basis))
    axis = torch.where(sin > 1e-9, cross / sin.clamp_min(1e-30), fallback)
    return rotvec_to_rotmat(axis * angle)


def lift_hands(landmarks_3d: torch.Tensor, skeleton: HandSkeleton) -> HandLift:
    """Closed-form IK: MANO-format rotations of N hands of one side from their 21 3D landmarks.

    landmarks_3d: (N, 21, 3) float, metres, camera axes (OpenCV: x right, y down, z forward), MediaPipe order,
        any origin (made wrist-relative here), e.g. MediaPipe Hands' world landmarks. Finite values only: select
        the detected hands before calling.
    skeleton: `hand_skeleton(body_model, side)` of the same side as the hands.
    Returns a HandLift (float64). Bone directions are reproduced exactly; bone lengths are the template's times the
    fitted per-frame scale; the first joint's twist comes from the flexion plane where a finger is bent.
    """
    if landmarks_3d.ndim != 3 or tuple(landmarks_3d.shape[1:]) != (21, 3):
        raise ValueError(f"landmarks_3d must have shape (N, 21, 3) (MediaPipe hand order), got "
                         f"{tuple(landmarks_3d.shape)}")
    if not bool(torch.isfinite(landmarks_3d).all()):
        raise ValueError("landmarks_3d contains NaN/inf; pass only the rows of detected hands")
    points = landmarks_3d.to(torch.float64)
    obs = points[:, list(HAND21_FROM_MEDIAPIPE)]
    obs = obs - obs[:, :1]
    rest = skeleton.rest_joints.to(obs)
    n = obs.shape[0]

    # 1. wrist: Kabsch of unit wrist->knuckle directions (unit, so that MediaPipe's palm proportions do not
    #    weigh one knuckle over another).
    rest_dirs = _unit(rest[_PALM_KNUCKLES])
    obs_dirs = _unit(obs[:, _PALM_KNUCKLES])
    wrist_rotmats = roma.rigid_vectors_registration(rest_dirs.expand(n, -1, -1), obs_dirs)

    rel = torch.eye(3, dtype=obs.dtype).repeat(n, 21, 1, 1)  # tips keep the identity: they have no child
    glob = rel.clone()
    rel[:, 0] = glob[:, 0] = wrist_rotmats

    # Observed flexion-plane normal per finger, camera frame: sum of the bends' cross products (both point along
    # the flexion axis for a planar finger; their norm says how well the plane is defined).
    chain = obs[:, torch.stack([_FINGER_BASES, _FINGER_BASES + 1, _FINGER_BASES + 2, _TIPS], dim=-1)]  # (N,5,4,3)
    bones = _unit(chain[:, :, 1:] - chain[:, :, :-1])                                                   # (N,5,3,3)
    plane_normals = (torch.linalg.cross(bones[:, :, 0], bones[:, :, 1])
                     + torch.linalg.cross(bones[:, :, 1], bones[:, :, 2]))                              # (N,5,3)
    bend = torch.linalg.vector_norm(plane_normals, dim=-1)
    trust = ((bend - TWIST_BEND_LOW) / (TWIST_BEND_HIGH - TWIST_BEND_LOW)).clamp(0.0, 1.0)

    for level, (joints, children) in enumerate(zip(_LEVELS, _LEVEL_CHILDREN)):  # 3 levels, 5 fingers each
        parent_glob = glob[:, [HAND21_PARENTS[j] for j in joints.tolist()]]               # (N,5,3,3)
        to_parent = parent_glob.transpose(-1, -2)
        obs_bone = _unit(torch.einsum("nfij,nfj->nfi", to_parent, obs[:, children] - obs[:, joints]))
        rest_bone = _unit(rest[children] - rest[joints]).expand_as(obs_bone)
        local = _shortest_rotation(rest_bone, obs_bone)
        if level == 0:
            local = _twist_to_flexion_plane(local, obs_bone, skeleton.flexion_axes.to(obs),
                                            torch.einsum("nfij,nfj->nfi", to_parent, plane_normals), trust)
        rel[:, joints] = local
        glob[:, joints] = parent_glob @ local

    _, fk_joints = forward_kinematics(rel, rest, HAND21_PARENTS)
    fk_joints = fk_joints[:, list(MEDIAPIPE_FROM_HAND21)]
    target = points - points[:, :1]
    scale = (fk_joints * target).sum((-1, -2)) / (fk_joints * fk_joints).sum((-1, -2)).clamp_min(1e-12)
    return HandLift(global_orient=rotmat_to_rotvec(rel[:, 0]), hand_pose=rotmat_to_rotvec(rel[:, 1:16]),
                    scale=scale, keypoints_3d=fk_joints * scale[:, None, None])


def _twist_to_flexion_plane(swing: torch.Tensor, obs_bone: torch.Tensor, rest_axes: torch.Tensor,
                            obs_normals: torch.Tensor, trust: torch.Tensor) -> torch.Tensor:
    """Add to each first finger joint the twist (about its bone) that turns the template flexion axis into the
    observed flexion-plane normal.

    swing: (N, 5, 3, 3) shortest rotations, parent frame; obs_bone: (N, 5, 3) unit observed bone, parent frame;
    rest_axes: (5, 3) template flexion axes; obs_normals: (N, 5, 3) plane normals in the parent frame (any norm);
    trust: (N, 5) in [0, 1], the fraction of the twist to apply. Returns (N, 5, 3, 3).
    The normal's sign is ambiguous between flexion and hyper-extension; the smaller twist (|angle| <= 90 deg) is
    taken, as fingers twist little about their own axis.
    """
    predicted = torch.einsum("nfij,fj->nfi", swing, rest_axes)     # orthogonal to obs_bone already
    observed = obs_normals - (obs_normals * obs_bone).sum(-1, keepdim=True) * obs_bone
    observed = _unit(observed)
    sin = (torch.linalg.cross(predicted, observed) * obs_bone).sum(-1)
    cos = (predicted * observed).sum(-1)
    angle = torch.atan2(sin, cos)
    angle = torch.where(angle > torch.pi / 2, angle - torch.pi, angle)
    angle = torch.where(angle < -torch.pi / 2, angle + torch.pi, angle)
    twist = rotvec_to_rotmat(obs_bone * (angle * trust)[..., None])
    return twist @ swing


def hand_keypoints_fk(global_orient: torch.Tensor, hand_pose: torch.Tensor, skeleton: HandSkeleton,
                      scale: torch.Tensor | float = 1.0) -> torch.Tensor:
    """The 21 keypoints (..., 21, 3), metres, MediaPipe order, wrist at the origin, of posed template hands.

    global_orient: (..., 3) axis-angle radians (template -> camera); hand_pose: (..., 15, 3) axis-angle radians,
    flat-hand relative, parent frames (MANO joints 1..15); scale: scalar or (...,) hand size factor.
    """
    rotvecs = torch.cat([global_orient[..., None, :], hand_pose], dim=-2)
    rel = rotvec_to_rotmat(rotvecs)
    tips = torch.eye(3, dtype=rel.dtype, device=rel.device).expand(*rel.shape[:-3], 5, 3, 3)
    rel = torch.cat([rel, tips], dim=-3)
    _, joints = forward_kinematics(rel, skeleton.rest_joints.to(rel), HAND21_PARENTS)
    scale = torch.as_tensor(scale, dtype=rel.dtype, device=rel.device)
    return joints[..., list(MEDIAPIPE_FROM_HAND21), :] * scale[..., None, None]
