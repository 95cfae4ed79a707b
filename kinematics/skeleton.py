"""The SMPL-X kinematic tree: joint names, parents and the indices the method uses.

Facts from the SMPL-X model files (see ../shared/notes/method.md); fixed here once so that every module
names joints the same way.
"""
from __future__ import annotations

import numpy as np

#: Parent of each of the 55 SMPL-X joints (-1 for the pelvis), in SMPL-X order.
SMPLX_PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15,
    20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35, 20, 37, 38,
    21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50, 21, 52, 53,
)
NUM_JOINTS = 55
NUM_BODY_JOINTS = 21  # joints 1..21 make up the 63-value body_pose
NUM_HAND_JOINTS = 15

_FINGERS = ("index", "middle", "pinky", "ring", "thumb")
SMPLX_JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "jaw", "left_eye_smplhf", "right_eye_smplhf",
) + tuple(f"left_{f}{i}" for f in _FINGERS for i in (1, 2, 3)) + tuple(
    f"right_{f}{i}" for f in _FINGERS for i in (1, 2, 3)
)

PELVIS = 0
L_HIP, R_HIP = 1, 2
SPINE1, SPINE2, SPINE3 = 3, 6, 9
NECK, HEAD, JAW = 12, 15, 22
L_COLLAR, R_COLLAR = 13, 14
L_SHOULDER, R_SHOULDER = 16, 17
L_ELBOW, R_ELBOW = 18, 19
L_WRIST, R_WRIST = 20, 21
L_EYE, R_EYE = 23, 24
LEFT_HAND_JOINTS = tuple(range(25, 40))   # index1-3, middle1-3, pinky1-3, ring1-3, thumb1-3
RIGHT_HAND_JOINTS = tuple(range(40, 55))

#: Slices of the 63-value body_pose (joint j occupies (j-1)*3:(j-1)*3+3).
def body_pose_slice(joint: int) -> slice:
    """Slice of `body_pose` [63] holding the axis-angle of body joint `joint` (1..21)."""
    if not 1 <= joint <= NUM_BODY_JOINTS:
        raise ValueError(f"joint {joint} is not a body joint; body_pose covers joints 1..21")
    return slice((joint - 1) * 3, joint * 3)


def descendant_mask(parents: tuple[int, ...] | np.ndarray, joints: int | None = None) -> np.ndarray:
    """(P, joints) float64 0/1: mask[k, j] = 1 where joint k hangs below joint j in the tree, k itself included
    (the joints whose rotation moves k). joints: the first how many joints are columns (default all P)."""
    parents = np.asarray(parents)
    joints = len(parents) if joints is None else joints
    mask = np.zeros((len(parents), joints))
    for k in range(len(parents)):        # the tree's joints (not frames)
        node = k
        while node >= 0:
            if node < joints:
                mask[k, node] = 1.0
            node = parents[node]
    return mask


def depth_levels(parents: tuple[int, ...] | np.ndarray = SMPLX_PARENTS) -> list[np.ndarray]:
    """Group joints by depth in the tree: level k holds every joint whose path to the root has k edges.

    Forward kinematics processes one level at a time, so siblings are composed in one batched matmul.
    """
    parents = np.asarray(parents)
    depth = np.zeros(len(parents), dtype=int)
    for j, p in enumerate(parents):
        if p >= j and p != -1:
            raise ValueError(f"parents must be topologically ordered, joint {j} has parent {p}")
        depth[j] = 0 if p < 0 else depth[p] + 1
    return [np.flatnonzero(depth == d) for d in range(depth.max() + 1)]
