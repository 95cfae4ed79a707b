"""The animation rig of one video, shared by the glTF (workflow.release.glb_writer) and BVH
(workflow.release.bvh_writer) exports: one body shape, the SMPL-X skeleton of that shape, and per frame the local
joint rotations and the root position, in the y-up frame animation tools expect.

Frames. The release is in the OpenCV camera frame (x right, y down, z forward, metres). glTF and BVH are y-up
(x right, y up, z toward the viewer); `CAMERA_TO_Y_UP` (180 degrees about x) turns one into the other, so in the
exported file the camera sits at the origin looking down -z, as a glTF camera does, and the signer stands upright
in front of it. The skeleton's rest pose is the SMPL-X T-pose in the model frame (already y-up), so only the root
carries the turn: root rotation = CAMERA_TO_Y_UP @ global_orient and root position = CAMERA_TO_Y_UP @ (transl +
pelvis rest position); every other joint keeps its SMPL-X local rotation.

Shape. A file holds one skeleton and one mesh, so a video gets one shape: the per-video median of its per-frame
betas (as the npz export's `betas`). The rest joints are regressed without expression (smplx also regresses
them from the expression offsets of the face, which moves the jaw and eye joints by a little): the expression
is carried by the glTF morph targets on the mesh, not by the skeleton.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import pyarrow as pa
from tamaththul3d.kinematics.skeleton import SMPLX_JOINT_NAMES, SMPLX_PARENTS

#: y-up animation frame <- OpenCV camera frame (x right, y down, z forward): 180 degrees about x.
CAMERA_TO_Y_UP = np.diag([1.0, -1.0, -1.0])
#: Expression coefficients of the release table (the `expression` column), exported as glTF morph targets.
NUM_EXPRESSION = 10


@dataclass(frozen=True)
class VideoRig:
    """One video's skeleton and motion, y-up (see the module docstring). T frames, J = 55 SMPL-X joints.

    video_id: the release's video id; timestamps_s (T,) float64 seconds of the source video; frame_index (T,)
    int64; betas (B,) float64, the video's shape; rest_joints (J, 3) float64 metres, model frame (T-pose, y up);
    local_rotmats (T, J, 3, 3) float64, each joint's rotation in its parent's frame, the root's in the y-up frame
    (hands_mean included: absolute hand rotations); root_positions (T, 3) float64 metres, y-up frame: the pelvis;
    expression (T, E) float64, the SMPL-X expression coefficients (morph target weights).
    """

    video_id: str
    timestamps_s: np.ndarray
    frame_index: np.ndarray
    betas: np.ndarray
    rest_joints: np.ndarray
    local_rotmats: np.ndarray
    root_positions: np.ndarray
    expression: np.ndarray

    @property
    def frames(self) -> int:
        return len(self.timestamps_s)

    @property
    def frame_rate_fps(self) -> float:
        """1 / the median frame interval (0 for a one-frame video)."""
        return float(1.0 / np.median(np.diff(self.timestamps_s))) if self.frames > 1 else 0.0

    @property
    def joint_names(self) -> tuple[str, ...]:
        return SMPLX_JOINT_NAMES

    @property
    def parents(self) -> tuple[int, ...]:
        return SMPLX_PARENTS

    def rest_offsets(self) -> np.ndarray:
        """(J, 3) float64 metres: each joint's rest position relative to its parent's (the root's: its own)."""
        parents = np.asarray(SMPLX_PARENTS)
        offsets = self.rest_joints.copy()
        offsets[1:] -= self.rest_joints[parents[1:]]
        return offsets

    def local_quats(self) -> np.ndarray:
        """(T, J, 4) float64 unit quaternions (x, y, z, w) of `local_rotmats`, sign-continuous in time (so that
        interpolating between two keyframes takes the short way)."""
        import torch

        from tamaththul3d.kinematics.rotations import quat_continuous, rotmat_to_quat
        quats = rotmat_to_quat(torch.from_numpy(self.local_rotmats))
        return quat_continuous(quats, dim=0).numpy()


def video_shape(params: Mapping[str, np.ndarray]) -> np.ndarray:
    """(B,) float64: the per-video median of the (T, B) per-frame `betas`."""
    return np.median(np.asarray(params["betas"], np.float64), axis=0)


def shape_drift_m(body_model: Any, params: Mapping[str, np.ndarray]) -> np.ndarray:
    """(T, J) float64 metres: how far each joint of the rows, posed on their own per-frame `betas`, is from the same
    pose on the video's shape (`video_shape`), the one the animation files bake. 0 where the frames share one shape
    (`[align] shape = "segment"`, a video without cuts); the expression's small effect on the rest joints is left
    out on both sides. params: `export.smplx_parameters` of one video's rows."""
    import torch

    p = {k: torch.as_tensor(np.asarray(v, np.float64)) for k, v in params.items()}
    rotmats = body_model.full_pose_rotmats(p["global_orient"], p["body_pose"], p["jaw_pose"], p["left_hand_pose"],
                                           p["right_hand_pose"], p.get("leye_pose"), p.get("reye_pose"))
    shape = torch.from_numpy(video_shape(params)).expand_as(p["betas"])
    _, own = body_model.joints_forward(rotmats, body_model.rest_joints(p["betas"]), p["transl"])
    _, baked = body_model.joints_forward(rotmats, body_model.rest_joints(shape), p["transl"])
    return torch.linalg.norm(own - baked, dim=-1).numpy()


def video_rig(body_model: Any, video: pa.Table, params: Mapping[str, np.ndarray]) -> VideoRig:
    """The rig of one video's release rows. body_model: a `kinematics.body_model.BodyModel`; params:
    `export.smplx_parameters(video)` ((T, n) arrays, hand poses relative to hands_mean as stored)."""
    import torch

    p = {k: torch.as_tensor(np.asarray(v, np.float64)) for k, v in params.items()}
    betas = video_shape(params)
    rel = body_model.full_pose_rotmats(p["global_orient"], p["body_pose"], p["jaw_pose"], p["left_hand_pose"],
                                       p["right_hand_pose"], p["leye_pose"], p["reye_pose"]).numpy().copy()
    rest_joints = body_model.rest_joints(torch.from_numpy(betas)).numpy()
    rel[:, 0] = CAMERA_TO_Y_UP @ rel[:, 0]
    root_positions = (np.asarray(params["transl"], np.float64) + rest_joints[0]) @ CAMERA_TO_Y_UP.T
    return VideoRig(
        video_id=str(video.column("video_id")[0].as_py()),
        timestamps_s=video.column("timestamp_s").to_numpy().astype(np.float64),
        frame_index=video.column("frame_index").to_numpy().astype(np.int64),
        betas=betas, rest_joints=rest_joints.astype(np.float64), local_rotmats=rel,
        root_positions=root_positions,
        expression=np.asarray(params["expression"], np.float64)[:, :NUM_EXPRESSION])
