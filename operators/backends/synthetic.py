"""Synthetic estimator backends: the four image operators' outputs computed from the synthetic ground truth.

They ignore pixels. A batch's video is regenerated from `[synthetic] seed` and the video id
(`synthetic.motion.corpus_video`), with its length, size and rate taken from the frame source (a
`synthetic://<video_id>?frames=N&width=W&height=H&fps=F` URI; without one, the length comes from the
`[synthetic]` length range and the size from the batch), and observed once (`synthetic.observations.observe`).
The four tables of a video are cached per worker process and shared by the four backends, so each video is
generated and observed once per worker however many batches and operators ask for it. `predict` returns exactly
the rows of the batch's frames, keyed by the batch's frame indices and timestamps.

A video id containing `synthetic.motion.FAIL_VIDEO_MARKER` ("fail-video") stands for a video the estimators cannot
process: `predict` raises SyntheticVideoError (a ValueError), so fault-handling tests can mix bad videos in.
"""
from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Any, ClassVar, Mapping

import numpy as np
import pyarrow as pa

from ..base import FrameBatch, ModelTimer, OperatorContext, OperatorStats, table_columns

__all__ = ["SyntheticVideoError", "SyntheticKeypointsBackend", "SyntheticDetectBackend", "SyntheticBodyBackend",
           "SyntheticHandBackend", "clear_cache"]


class SyntheticVideoError(ValueError):
    """A synthetic video cannot be served: it is a fault-injection video, or the batch asks for frames it lacks."""

    def __init__(self, video_id: str, reason: str, detail: str):
        self.video_id = video_id
        self.reason = reason
        super().__init__(f"synthetic video {video_id!r}: {reason}: {detail}")


#: Per-process caches shared by the four backends: body models by (path, allow_standin) and the observed tables of
#: the most recent videos (a worker processes one video at a time, through four operators).
_MODELS: dict[tuple[str | None, bool], Any] = {}
_OBSERVATIONS: "OrderedDict[tuple, dict[str, pa.Table]]" = OrderedDict()
_CACHE_VIDEOS = 8
_LOCK = threading.Lock()


def clear_cache() -> None:
    """Forget cached models and observations (tests that count regenerations use it)."""
    with _LOCK:
        _MODELS.clear()
        _OBSERVATIONS.clear()


def _body_model(context: OperatorContext):
    key = (context.body_model.path, context.body_model.allow_standin)
    with _LOCK:
        if key not in _MODELS:
            _MODELS[key] = context.body_model_instance()
        return _MODELS[key]


class SyntheticBackend:
    """Shared by the four backends; a subclass names the table it returns."""

    name = "synthetic"
    table: ClassVar[str]

    def __init__(self, config: Any, context: OperatorContext):
        self.settings = context.synthetic
        self.context = context
        self._heavy_model = None

    def __getstate__(self) -> dict[str, Any]:
        # The body model is per-worker state: a worker that receives the backend loads it in setup().
        return {**self.__dict__, "_heavy_model": None}

    def setup(self) -> None:
        self._heavy_model = _body_model(self.context)

    def identity(self) -> dict[str, Any]:
        s = self.settings
        return {"model": f"synthetic {self.table} estimator (synthetic/observations.py)", "seed": s.seed,
                "body_quality": s.body_quality, "hand_miss_rate": s.hand_miss_rate,
                "body_model": None if self._heavy_model is None else self._heavy_model.identity}

    def _video(self, frames: FrameBatch) -> tuple[str, int | None, float, int, int]:
        """(video id, declared length or None, fps, width, height) of the batch's video."""
        from tamaththul3d.media import parse_synthetic

        uri = frames.source_uri or ""
        if uri.startswith("synthetic://"):
            declared = parse_synthetic(uri)
            return frames.video_id, declared.frames, declared.fps, frames.original_width, frames.original_height
        return frames.video_id, None, 30.0, frames.original_width, frames.original_height

    def _observations(self, frames: FrameBatch) -> dict[str, pa.Table]:
        from tamaththul3d.synthetic.motion import FAIL_VIDEO_MARKER, corpus_settings, corpus_video
        from tamaththul3d.synthetic.observations import observe

        video_id, num_frames, fps, width, height = self._video(frames)
        if FAIL_VIDEO_MARKER in video_id:
            raise SyntheticVideoError(video_id, "injected_failure",
                                      f"video ids containing {FAIL_VIDEO_MARKER!r} fail on purpose (fault tests)")
        if self._heavy_model is None:
            self.setup()
        s = self.settings
        key = (self._heavy_model.identity, s, video_id, num_frames, fps, width, height)
        with _LOCK:
            if key in _OBSERVATIONS:
                _OBSERVATIONS.move_to_end(key)
                return _OBSERVATIONS[key]
        settings = corpus_settings(s, fps=fps, image_size=(width, height))
        seq = corpus_video(s.seed, video_id, settings, num_frames=num_frames, body_model=self._heavy_model)
        tables = observe(seq, self._heavy_model, s.seed, body_quality=s.body_quality,
                         hand_miss_rate=s.hand_miss_rate)
        with _LOCK:
            _OBSERVATIONS[key] = tables
            while len(_OBSERVATIONS) > _CACHE_VIDEOS:
                _OBSERVATIONS.popitem(last=False)
        return tables

    def predict(self, frames: FrameBatch, inputs: Mapping[str, pa.Table], stats: OperatorStats) -> dict[str, Any]:
        """The rows of this backend's table for exactly `frames.frame_indices`, in batch order."""
        with ModelTimer(stats):
            table = self._observations(frames)[self.table]
        wanted = np.asarray(frames.frame_indices, np.int64)
        if wanted.size and (wanted.min() < 0 or wanted.max() >= table.num_rows):
            raise SyntheticVideoError(
                frames.video_id, "frame_out_of_range",
                f"it has {table.num_rows} frames (from its synthetic:// URI or the [synthetic] length range) but the "
                f"batch asks for frames {wanted.min()}..{wanted.max()}; declare the length in the URI (frames=N)")
        rows = table.take(pa.array(wanted))
        # Key columns come from the batch (its decode's timestamps), not from the regenerated sequence.
        i = rows.schema.get_field_index("timestamp_s")
        rows = rows.set_column(i, rows.schema.field(i), pa.array(np.asarray(frames.timestamps_s, np.float64)))
        return table_columns(rows)


class SyntheticKeypointsBackend(SyntheticBackend):
    """MediaPipe-Pose-like 33 landmarks (table `keypoints`)."""
    table = "keypoints"


class SyntheticDetectBackend(SyntheticBackend):
    """Signer and hand boxes (table `detections`)."""
    table = "detections"


class SyntheticBodyBackend(SyntheticBackend):
    """SMPLer-X-like whole-body SMPL-X parameters (table `body`); `[synthetic] body_quality` picks the noise."""
    table = "body"


class SyntheticHandBackend(SyntheticBackend):
    """WiLoR-like MANO hands (table `hands`): poses relative to the flat hand, left hands as mirrored right hands."""
    table = "hands"
    hand_pose_convention = "flat"
    left_hand_mirrored = "true"
