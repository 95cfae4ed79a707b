"""What flows from the frame source into the image operators: `FrameBatch`, `VideoError`, `synthetic://` sources.

A neutral module below both `operators` (which consume frame batches) and `workflow` (which decodes videos into
them), so that neither has to import the other for these types.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal
from urllib.parse import parse_qs, urlparse

import numpy as np

SYNTHETIC_SCHEME = "synthetic"


@dataclass
class FrameBatch:
    """Consecutive decoded frames of one video.

    images: (N, H, W, 3) uint8 RGB, rotation-corrected, possibly downscaled by `scale` (processed = original * scale);
    frame_indices: (N,) int32 indices of the frames in the source video; timestamps_s: (N,) float64 container times.
    Operators report pixel coordinates in the ORIGINAL frame (divide by `scale`).
    """
    video_id: str
    frame_indices: np.ndarray
    timestamps_s: np.ndarray
    images: np.ndarray
    original_width: int
    original_height: int
    scale: float = 1.0
    source_uri: str | None = None  # where the frames came from (lets a backend find side files, e.g. <stem>.pose)

    def __len__(self) -> int:
        return len(self.frame_indices)


VideoErrorReason = Literal["missing", "empty", "not_video", "unreadable", "truncated"]


class VideoError(ValueError):
    """A video cannot be (fully) decoded; `reason` is a short code, the message says what is wrong and what to do."""

    def __init__(self, path: str, reason: VideoErrorReason, detail: str):
        self.path = path
        self.reason = reason
        self.detail = detail
        self.decode: dict | None = None  # what decoding found before it failed (the ledger's decode columns)
        super().__init__(f"video {path}: {reason}: {detail}")


# ---- synthetic sources ---------------------------------------------------------------------------------------------

def is_synthetic(uri: str) -> bool:
    return uri.startswith(f"{SYNTHETIC_SCHEME}://")


@dataclass(frozen=True)
class SyntheticVideo:
    video_id: str
    frames: int
    width: int
    height: int
    fps: float


def parse_synthetic(uri: str) -> SyntheticVideo:
    """`synthetic://<video_id>?frames=N&width=W&height=H&fps=F` (width 640, height 480, fps 30 by default)."""
    parsed = urlparse(uri)
    video_id = parsed.netloc + parsed.path.rstrip("/")
    query = {k: v[-1] for k, v in parse_qs(parsed.query).items()}
    unknown = set(query) - {"frames", "width", "height", "fps"}
    if not video_id or "frames" not in query or unknown:
        raise VideoError(uri, "not_video", "a synthetic video is synthetic://<video_id>?frames=N&width=W&height=H&fps=F"
                         + (f" (unknown parameter(s) {sorted(unknown)})" if unknown else ""))
    try:
        out = SyntheticVideo(video_id, int(query["frames"]), int(query.get("width", 640)),
                             int(query.get("height", 480)), float(query.get("fps", 30.0)))
    except ValueError as e:
        raise VideoError(uri, "not_video", f"bad synthetic parameter: {e}") from None
    if out.frames < 0 or out.width < 1 or out.height < 1 or not out.fps > 0:
        raise VideoError(uri, "not_video", "synthetic frames must be >= 0, width/height >= 1 and fps > 0")
    return out
