"""Synthetic face backend: Face-Mesh-like landmarks of the synthetic ground truth's SMPL-X face.

The batch's video is regenerated as the other synthetic backends do (backends/synthetic.py) and observed as the
synthetic observations' faces table is (`synthetic.observations.face_mesh_observation`: the body model's 68 iBUG
landmarks posed with the ground truth, projected with the video's perspective camera, MediaPipe's relative depth,
seeded jitter of `FACE_NOISE_REL` x the face width, written into the 478-point layout, the oval closed, the iris
centres at the eye-corner midpoints). Every frame has a face (score 1).
"""
from __future__ import annotations

import zlib
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from ..base import FrameBatch, ModelTimer, OperatorStats
from tamaththul3d.synthetic.observations import FACE_NOISE_REL, ibug_to_face_mesh

from .synthetic import SyntheticVideoError, SyntheticBackend

if TYPE_CHECKING:
    import pyarrow as pa

NUM_POINTS = 478
NOISE_REL = FACE_NOISE_REL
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
        from tamaththul3d.synthetic.motion import FAIL_VIDEO_MARKER, corpus_settings, corpus_video
        from tamaththul3d.synthetic.observations import face_mesh_observation, pose_ground_truth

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
        rng = np.random.default_rng([self.settings.seed, zlib.crc32(video_id.encode()), 11])
        return face_mesh_observation(seq, pose_ground_truth(seq, bm), bm, rng)
