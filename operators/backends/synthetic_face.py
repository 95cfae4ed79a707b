"""Synthetic face backend: Face-Mesh-like landmarks of the synthetic ground truth's SMPL-X face.

The batch's video is regenerated as the other synthetic backends do (backends/synthetic.py). Per frame, the body
model's 68 iBUG landmarks are posed with the ground truth (betas, expression, jaw, the head's global rotation and
position from forward kinematics, `transl`), projected with the ground-truth weak-perspective camera, and perturbed
with seeded Gaussian noise of `NOISE_REL` x the face width (MediaPipe-like jitter). They are written into the
478-point layout at the MediaPipe points the iBUG correspondence reads (kinematics/face_landmarks.py; a point shared
by two iBUG landmarks is set so that both means come out right), the iris centres at the eye-corner midpoints
(the ground truth has no eye rotation: gaze straight ahead); every other mesh point is NaN.
Depth: s x (z - z_head), MediaPipe's relative depth convention. Every frame has a face (score 1).
"""
from __future__ import annotations

import zlib
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np
import torch

from ..base import FrameBatch, ModelTimer, OperatorStats
from tamaththul3d.synthetic.observations import ibug_to_face_mesh

from .synthetic import SyntheticVideoError, SyntheticBackend

if TYPE_CHECKING:
    import pyarrow as pa

NUM_POINTS = 478
NOISE_REL = 0.004
#: The iBUG -> Face Mesh layout, one source with the synthetic observations' faces table.
ibug_to_mesh_layout = ibug_to_face_mesh


class SyntheticFaceBackend(SyntheticBackend):
    table = "faces"

    def __getstate__(self) -> dict[str, Any]:
        return {**super().__getstate__(), "_heavy_faces": {}}  # per-worker cache, not shipped

    def identity(self) -> dict[str, Any]:
        return {**super().identity(), "model": "synthetic face landmarks (SMPL-X face of the ground truth)",
                "noise_rel": NOISE_REL}

    def predict(self, frames: FrameBatch, inputs: Mapping[str, "pa.Table"], stats: OperatorStats) -> dict[str, Any]:
        with ModelTimer(stats):
            cache = self.__dict__.setdefault("_heavy_faces", {})
            if frames.video_id not in cache:
                cache.clear()
                cache[frames.video_id] = self._landmarks(frames)
            lm = cache[frames.video_id]
        wanted = np.asarray(frames.frame_indices, np.int64)
        if wanted.size and wanted.max() >= len(lm):
            raise SyntheticVideoError(frames.video_id, "frame_out_of_range",
                                      f"it has {len(lm)} frames but the batch asks for frame {wanted.max()}")
        n = len(frames)
        return dict(face_detected=np.ones(n, bool), face_score=np.ones(n, np.float32),
                    face_landmarks_3d=lm[wanted].astype(np.float32))

    def _landmarks(self, frames: FrameBatch) -> np.ndarray:
        from tamaththul3d.kinematics.face_fit import contour_view, face_landmarks_local, face_model_from_body_model
        from tamaththul3d.kinematics.rotations import rotvec_to_rotmat
        from tamaththul3d.kinematics.skeleton import HEAD
        from tamaththul3d.synthetic.motion import FAIL_VIDEO_MARKER, corpus_settings, corpus_video

        video_id, num_frames, fps, width, height = self._video(frames)
        if FAIL_VIDEO_MARKER in video_id:
            raise SyntheticVideoError(video_id, "injected_failure", "video ids containing "
                                      f"{FAIL_VIDEO_MARKER!r} fail on purpose (fault tests)")
        if self._heavy_model is None:
            self.setup()
        bm = self._heavy_model
        seq = corpus_video(self.settings.seed, video_id, corpus_settings(self.settings, fps=fps,
                                                                        image_size=(width, height)),
                           num_frames=num_frames, body_model=bm)
        t = lambda a: torch.as_tensor(np.asarray(a, np.float64))  # noqa: E731
        n = len(seq.frame_indices)
        rot = bm.full_pose_rotmats(t(seq.global_orient), t(seq.body_pose).reshape(n, 63), t(seq.jaw_pose))
        glob, joints = bm.joints_forward(rot, bm.rest_joints(t(seq.betas), t(seq.expression)), t(seq.transl))
        head_rot, head_pos = glob[:, HEAD], joints[:, HEAD]
        fm = face_model_from_body_model(bm)
        local = face_landmarks_local(fm, t(seq.betas), t(seq.expression), rotvec_to_rotmat(t(seq.jaw_pose)),
                                     contour_view(head_rot))
        world = (torch.einsum("nij,nlj->nli", head_rot, local) + head_pos[:, None]).numpy()   # (N, 68, 3) camera
        cam = np.asarray(seq.camera_weak_perspective, np.float64)
        px = np.empty_like(world)
        px[..., 0] = cam[:, None, 0] * world[..., 0] + cam[:, None, 1]
        px[..., 1] = cam[:, None, 0] * world[..., 1] + cam[:, None, 2]
        px[..., 2] = cam[:, None, 0] * (world[..., 2] - head_pos[:, None, 2].numpy())
        rng = np.random.default_rng([self.settings.seed, zlib.crc32(video_id.encode()), 11])
        px += rng.normal(0.0, 1.0, px.shape) * (NOISE_REL * 0.14 * cam[:, None, :1])
        mesh = ibug_to_mesh_layout(px)
        for iris, corners in ((468, (36, 39)), (473, (42, 45))):
            mesh[:, iris] = px[:, list(corners)].mean(axis=1)
        return mesh
