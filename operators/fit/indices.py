"""Index facts of the fits, each once: which SMPL-X joint, body-pose row, MediaPipe landmark or hand-tree point a
position in an array is. Sides are always (left, right), the subject's own."""
from __future__ import annotations

import numpy as np

from tamaththul3d.kinematics.skeleton import (
    L_COLLAR,
    L_ELBOW,
    L_SHOULDER,
    L_WRIST,
    LEFT_HAND_JOINTS,
    PELVIS,
    R_COLLAR,
    R_ELBOW,
    R_SHOULDER,
    R_WRIST,
    RIGHT_HAND_JOINTS,
    SPINE1,
    SPINE2,
    SPINE3,
)

#: The two sides of every per-side array, in this order (index 0 left, 1 right).
SIDES = ("left", "right")

# ---- the arm tree (SMPL-X joints) ---------------------------------------------------------------------------
#: The sub-tree that carries the arms: pelvis -> spine1..3 -> collars -> shoulders -> elbows -> wrists.
#: Only these 12 of the 55 joints are needed to place shoulders, elbows and wrists.
ARM_TREE_JOINTS: tuple[int, ...] = (PELVIS, SPINE1, SPINE2, SPINE3, L_COLLAR, R_COLLAR,
                                    L_SHOULDER, R_SHOULDER, L_ELBOW, R_ELBOW, L_WRIST, R_WRIST)
#: Parents inside ARM_TREE_JOINTS (positions in that tuple).
ARM_TREE_PARENTS: tuple[int, ...] = (-1, 0, 1, 2, 3, 3, 4, 5, 6, 7, 8, 9)
#: Positions in ARM_TREE_JOINTS of (collar, shoulder, elbow, wrist), index 0 left, 1 right.
ARM_SLOTS = {"collar": (4, 5), "shoulder": (6, 7), "elbow": (8, 9), "wrist": (10, 11)}
#: Body joints (1..21) of the arm tree that have a local rotation in body_pose; the pelvis is global_orient.
SIDE_JOINTS = {"left": (L_COLLAR, L_SHOULDER, L_ELBOW, L_WRIST), "right": (R_COLLAR, R_SHOULDER, R_ELBOW, R_WRIST)}
#: Rows of body_pose (21, 3) (0-based: SMPL-X joint - 1) of the collars, shoulders and elbows, (left, right).
COLLAR_BODY_ROWS = (L_COLLAR - 1, R_COLLAR - 1)
SHOULDER_BODY_ROWS = (L_SHOULDER - 1, R_SHOULDER - 1)
ELBOW_BODY_ROWS = (L_ELBOW - 1, R_ELBOW - 1)

# ---- pose keypoints (MediaPipe Pose) -------------------------------------------------------------------------
#: The six supervised joints, in this order: SMPL-X joint and MediaPipe Pose landmark (subject's own sides).
SUPERVISED_SMPLX = (L_SHOULDER, R_SHOULDER, L_ELBOW, R_ELBOW, L_WRIST, R_WRIST)
SUPERVISED_MEDIAPIPE = (11, 12, 13, 14, 15, 16)

# ---- hands (MediaPipe Hands, MANO, SMPL-X) -------------------------------------------------------------------
#: SMPL-X hand joints in MANO order (wrist, index1-3, middle1-3, pinky1-3, ring1-3, thumb1-3).
HAND_JOINTS = {"left": (L_WRIST,) + LEFT_HAND_JOINTS, "right": (R_WRIST,) + RIGHT_HAND_JOINTS}
#: MediaPipe landmark of each MANO joint: wrist, index MCP/PIP/DIP, middle, pinky, ring, thumb CMC/MCP/IP.
MANO_FROM_MEDIAPIPE = (0, 5, 6, 7, 9, 10, 11, 17, 18, 19, 13, 14, 15, 1, 2, 3)
#: MediaPipe landmark of each fingertip, in MANO finger order (index, middle, pinky, ring, thumb).
TIPS_FROM_MEDIAPIPE = (8, 12, 20, 16, 4)
#: The 21-point hand tree (MANO's 16 joints, then the 5 tips): hand21[k] = mediapipe[HAND21_FROM_MEDIAPIPE[k]];
#: mediapipe[m] = hand21[MEDIAPIPE_FROM_HAND21[m]].
HAND21_FROM_MEDIAPIPE = MANO_FROM_MEDIAPIPE + TIPS_FROM_MEDIAPIPE
MEDIAPIPE_FROM_HAND21 = tuple(int(i) for i in np.argsort(HAND21_FROM_MEDIAPIPE))
#: Parents in hand21: MANO's tree (every finger's first joint hangs from the wrist) plus a tip under each DIP.
HAND21_PARENTS = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14, 3, 6, 9, 12, 15)
#: Hand size: the 2D distance of these two MediaPipe hand landmarks (wrist -> middle MCP) ...
HAND_SIZE_LANDMARKS = (0, 9)
#: ... and of the same two points in the 21-point hand tree.
HAND21_SIZE_POINTS = (HAND21_FROM_MEDIAPIPE.index(0), HAND21_FROM_MEDIAPIPE.index(9))
#: The wrist and four knuckles (index / middle / ring / pinky MCP) as hand targets: MediaPipe landmarks and the
#: SMPL-X joints at the same places (wrist, index1, middle1, ring1, pinky1), per side. The knuckles hang from the
#: wrist alone, so their positions follow from the wrist's position and global rotation whatever the finger pose.
HAND_TARGET_LANDMARKS = (0, 5, 9, 13, 17)
HAND_TARGET_JOINTS = {"left": (L_WRIST, 25, 28, 34, 31), "right": (R_WRIST, 40, 43, 49, 46)}
