"""Decode each video once and stream it as `FrameBatch` objects for the image operators.

What this module guarantees
- One decode per video, bounded memory: `iter_frame_batches` is a generator that holds at most one batch of frames
  (`config.frames.batch_size`), never the whole video.
- The frames a player shows: FFmpeg (through PyAV) decodes the span the container presents. A clip trimmed without
  re-encoding (a phone gallery's or an editor's "trim", `ffmpeg -ss A -t B -c copy`) keeps every stored frame from
  the keyframe before its start and carries an EDIT LIST saying which part to show; FFmpeg's MOV/MP4 demuxer
  applies it (the stored frames before the edit are decoded as references, flagged "discard" and dropped by the
  decoder), so the frames yielded are exactly those that `ffmpeg -i f -f null -` counts.
- RGB uint8 frames, rotation-corrected, downscaled so that the longer side is at most `frames.max_side`
  (`FrameBatch.scale` = processed / original; operators report pixels of the ORIGINAL, rotation-corrected frame).
  Colour conversion and downscaling are one libswscale pass from the decoder's own format (8- or 10-bit YUV) to the
  processed size, so a 4K frame is never held as full-size RGB. Decoding runs in FFmpeg's threads (frame and slice
  threading, one thread per core).
- `frame_index` is the 0-based index of the presented frame; `frames.stride` keeps every N-th presented frame and
  `frames.max_frames` stops after that many PRESENTED frames (so a stride does not change which part of the clip is
  covered).
- Timestamps are each frame's presentation time from the container (`pts x time_base`), relative to the video
  stream's start, so a variable frame rate keeps its real times. Where a frame has none they are `index / fps`;
  where a value is missing or goes backwards mid-stream, the stream continues from the last good timestamp in
  steps of 1/fps, so timestamps are always strictly increasing.

Rotation: phone videos carry a display matrix instead of rotated pixels. FFmpeg attaches it to every decoded frame
(`VideoFrame.rotation`, degrees counter-clockwise); it is turned into degrees clockwise (0/90/180/270, the
convention of `VideoInfo.rotation`) and the downscaled frame is rotated upright with `cv2.rotate`. Only the
rotation part of the matrix is honoured (flips are not).

What decoding found is kept in `FrameStream.findings` (`DecodeFindings`): the frames the header declares, the
frames presented, whether an edit list hides stored frames, codec and pixel format. The runner writes them into the
video's ledger row.

Failures raise `VideoError` (a ValueError) with a `reason` code - "missing", "empty", "not_video", "unreadable",
"truncated" - so the runner can record a bad video as a failure with a reason instead of crashing the job.
A video is TRUNCATED only when decoding actually stops early: the demuxer or decoder fails before the end of the
stream, or the last presented frame ends far short of the duration the container declares (an interrupted
download with its index in front), or an MP4's media data runs past the end of the file (cut short before its
index). A header frame count that disagrees with the presented frames is never a truncation (it is a stored-sample
count or an estimate, and an edit list makes it larger). Truncation is not an error by default: the frames that
decode are real, so they are yielded, a warning is emitted, and `FrameStream.issue` says what happened (None for a
complete video).
`on_truncated="error"` makes it raise `VideoError(reason="truncated")` after the decoded frames were yielded.

Sources
- a local path or `file://` URI;
- any `pyarrow.fs` URI (`s3://bucket/key.mp4`, ...) or a path on a given `pyarrow.fs.FileSystem`: the object is
  first copied to a local temporary file (deleted when the stream ends);
- `synthetic://<video_id>?frames=N&width=W&height=H&fps=F`: N frames of (1, 1, 3) zero images declaring an original
  size of W x H, for the synthetic estimator backends, which ignore pixels.
"""
from __future__ import annotations

import math
import os
import shutil
import struct
import tempfile
import warnings
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterator, Literal, TYPE_CHECKING
from urllib.parse import urlparse

import numpy as np

from tamaththul3d.media import (  # noqa: F401
    SYNTHETIC_SCHEME,
    FrameBatch,
    SyntheticVideo,
    VideoError,
    VideoErrorReason,
    is_synthetic,
    parse_synthetic,
)
from tamaththul3d.settings import opt

if TYPE_CHECKING:
    import av
    import pyarrow.fs as pafs

#: The [frames] config section; owned here, composed into the run's Config by workflow/config.py.
@dataclass(frozen=True)
class FramesConfig:
    stride: int = opt(1, "annotate every N-th decoded frame", min=1)
    batch_size: int = opt(16, "frames per batch through the image operators", min=1, max=4096)
    max_side: int = opt(1280, "frames larger than this (px, longer side) are downscaled before inference; "
                              "coordinates are reported in the original frame", min=64)
    max_frames: int = opt(0, "stop after this many frames per video (0: all)", min=0)


#: fps assumed when a container declares none (and no timestamps): the most common video rate.
FALLBACK_FPS = 30.0
#: A video is truncated when its last presented frame ends more than max(TRUNCATION_MIN_GAP_S,
#: TRUNCATION_TOLERANCE x duration) before the duration the container declares. Not fitted to any clip: a
#: container's duration may exceed its video legitimately by an audio track that runs on, encoder priming and ms
#: rounding (a fraction of a second), while an interrupted download loses a share of the file.
TRUNCATION_MIN_GAP_S = 0.5
TRUNCATION_TOLERANCE = 0.05
#: libswscale's filter for the one colour-conversion + downscale pass: AREA averages the source pixels, so
#: shrinking a 4K frame does not alias.
RESIZE_INTERPOLATION = "AREA"
#: FFmpeg demuxers of single still images (a photo renamed .mp4 opens as a one-frame "video").
_IMAGE_DEMUXERS = ("image2", "_pipe")


@dataclass(frozen=True)
class VideoInfo:
    """What the container declares. width/height are of the ROTATION-CORRECTED frame (what operators see).

    fps: frames per second from the container (FALLBACK_FPS when it declares none); frame_count: the header's count
    (a stored-sample count, an estimate for some containers, 0 when unknown; an edit list can present fewer);
    rotation: display rotation in degrees clockwise (0/90/180/270); duration_s: the video stream's declared duration
    (else the container's; 0 when unknown); codec / pixel_format: FFmpeg's names ("hevc", "yuv420p10le").
    """
    width: int
    height: int
    fps: float
    frame_count: int
    rotation: int
    duration_s: float = 0.0
    codec: str = ""
    pixel_format: str = ""


@dataclass
class DecodeFindings:
    """What decoding one video found (written into its ledger row).

    declared_frames: the header's frame count (None when it declares none); presented_frames: frames decoded and
    presented (what a player shows; before stride / max_frames); discarded_frames: stored frames outside the edit
    list's span, decoded only as references; edit_list: the container presents fewer frames than it stores (a trim
    without re-encoding); corrupt_frames: frames the decoder flagged as damaged but concealed; decode_error: the
    demuxer's or decoder's error that stopped decoding early, if any.
    """
    declared_frames: int | None = None
    presented_frames: int = 0
    discarded_frames: int = 0
    edit_list: bool = False
    corrupt_frames: int = 0
    codec: str = ""
    pixel_format: str = ""
    decode_error: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


# ---- sources -------------------------------------------------------------------------------------------------------

def _is_local(uri: str, filesystem: "pafs.FileSystem | None") -> bool:
    if filesystem is not None:
        import pyarrow.fs as pafs
        return isinstance(filesystem, pafs.LocalFileSystem)
    scheme = urlparse(uri).scheme
    return scheme in ("", "file") or (len(scheme) == 1 and os.name == "nt")


def _local_path(uri: str) -> str:
    parsed = urlparse(uri)
    return parsed.path if parsed.scheme == "file" else uri


@contextmanager
def local_copy(uri: str, filesystem: "pafs.FileSystem | None" = None) -> Iterator[str]:
    """A local path for `uri`: the path itself when local, else a temporary copy made through pyarrow.fs.

    The temporary file keeps the source's suffix (FFmpeg probes by content, but some demuxers look at it) and is
    deleted when the context exits.
    """
    if _is_local(uri, filesystem):
        yield _local_path(uri)
        return
    import pyarrow.fs as pafs
    if filesystem is not None:
        fs, path = filesystem, uri
    else:
        try:
            from tamaththul3d.storage import open_location  # S3 endpoint/credentials from the run's environment
            fs, path = open_location(uri)
        except ImportError:  # pragma: no cover - storage is part of the package
            fs, path = pafs.FileSystem.from_uri(uri)
    info = fs.get_file_info(path)
    if info.type == pafs.FileType.NotFound:
        raise VideoError(uri, "missing", "no such object; check the manifest's video path and the storage credentials")
    if info.type != pafs.FileType.File:
        raise VideoError(uri, "missing", "this is a directory, not a video file")
    fd, tmp = tempfile.mkstemp(prefix="tamaththul3d-video-", suffix=Path(path).suffix or ".bin")
    try:
        with os.fdopen(fd, "wb") as out, fs.open_input_stream(path) as src:
            shutil.copyfileobj(src, out, length=8 << 20)
        yield tmp
    finally:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass


# ---- probing -------------------------------------------------------------------------------------------------------

# Leading bytes of video containers FFmpeg reads (ISO-BMFF has its box type at offset 4).
_ISO_BOX_TYPES = (b"ftyp", b"moov", b"mdat", b"free", b"wide", b"skip", b"pnot")
_MAGICS = (b"\x1a\x45\xdf\xa3",  # Matroska / WebM
           b"RIFF", b"OggS", b"FLV", b"\x00\x00\x01\xba", b"\x00\x00\x01\xb3", b"\x47", b"\x30\x26\xb2\x75")


def _looks_like_text(head: bytes) -> bool:
    if not head:
        return False
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return all(c.isprintable() or c in "\r\n\t" for c in text)


def _check_file(path: str, shown: str) -> None:
    """Raise VideoError for the failures that can be told from the file alone (before FFmpeg sees it)."""
    p = Path(path)
    if not p.exists():
        raise VideoError(shown, "missing", "no such file; check the manifest's video path")
    if p.is_dir():
        raise VideoError(shown, "missing", "this is a directory, not a video file")
    if p.stat().st_size == 0:
        raise VideoError(shown, "empty", "the file is 0 bytes (an interrupted copy or download?); fetch it again")
    if not os.access(p, os.R_OK):
        raise VideoError(shown, "unreadable", "permission denied; make the file readable by the worker's user")
    with open(p, "rb") as f:
        head = f.read(512)
    if _looks_like_text(head[:256]) and not head.startswith(_MAGICS):
        preview = head[:40].decode("utf-8", "replace").strip().replace("\n", " ")
        raise VideoError(shown, "not_video", f"the file is text, not a video (starts with {preview!r})")


def iso_box_past_end(path: str) -> tuple[bytes, int, int] | None:
    """(box type, declared end, file size) of the first top-level ISO-BMFF box that runs past the end of the file
    (a file cut short), else None. Reads only the box headers."""
    size = os.path.getsize(path)
    at = 0
    with open(path, "rb") as f:
        while at + 8 <= size:
            f.seek(at)
            box_size, kind = struct.unpack(">I4s", f.read(8))
            if box_size == 1:  # 64-bit size follows the type
                extended = f.read(8)
                if len(extended) < 8:
                    return kind, at + 16, size
                box_size = struct.unpack(">Q", extended)[0]
            elif box_size == 0:  # the box runs to the end of the file
                return None
            if box_size < 8:
                return None  # not ISO-BMFF boxes after all
            if at + box_size > size:
                return kind, at + box_size, size
            at += box_size
    return None


def _open_error(path: str, shown: str, error: Exception) -> VideoError:
    """The VideoError for a file FFmpeg cannot open: cut short, a known container that is damaged, or not a video."""
    with open(path, "rb") as f:
        head = f.read(16)
    iso = head[4:8] in _ISO_BOX_TYPES
    cut = iso_box_past_end(path) if iso else None
    if cut is not None:
        kind, end, size = cut
        return VideoError(shown, "truncated", f"the file ends inside its '{kind.decode('latin-1')}' box ({size} of "
                          f"{end} bytes present) and its index is missing: it was cut short (an interrupted "
                          "recording, download or copy); fetch it again")
    if iso or head.startswith(_MAGICS):
        return VideoError(shown, "unreadable", f"FFmpeg could not open it although it looks like a video container "
                          f"({error}; a damaged header, e.g. an MP4 whose 'moov' index is missing); re-encode or "
                          "re-download it")
    return VideoError(shown, "not_video", f"FFmpeg does not recognise the format (first bytes {head[:8]!r})")


def _open_container(path: str, shown: str) -> "tuple[av.container.InputContainer, av.video.stream.VideoStream]":
    """The opened container and its first video stream; VideoError for anything that is not a decodable video."""
    import av
    _check_file(path, shown)
    try:
        container = av.open(path, metadata_errors="ignore")
    except av.error.FFmpegError as error:
        raise _open_error(path, shown, error) from None
    streams = container.streams
    if not streams.video:
        kinds = ", ".join(f"{s.type} ({s.codec_context.name})" for s in streams) or "no streams"
        container.close()
        raise VideoError(shown, "not_video", f"the file holds no video stream ({kinds}): an audio recording or a "
                         "sound track; give the video file itself")
    fmt = container.format.name
    if any(tag in fmt for tag in _IMAGE_DEMUXERS):
        container.close()
        raise VideoError(shown, "not_video", f"the file is a still image ({fmt.replace('_pipe', '').upper()}), not "
                         "a video, whatever its name says; give the recording itself")
    stream = streams.video[0]
    if stream.codec_context is None or not stream.codec_context.name:
        container.close()
        raise VideoError(shown, "unreadable", "this FFmpeg build has no decoder for the video stream's codec; "
                         "re-encode it to H.264 or HEVC")
    return container, stream


def _seconds(value: int | None, time_base) -> float | None:
    return None if value is None or time_base is None else float(value * time_base)


def _duration_s(container, stream) -> float:
    """The video stream's declared duration; else a Matroska DURATION tag; else the container's (0 if none)."""
    duration = _seconds(stream.duration, stream.time_base)
    if duration:
        return duration
    tag = stream.metadata.get("DURATION") or stream.metadata.get("duration")
    if tag:
        try:
            h, m, s = tag.split(":")
            return int(h) * 3600 + int(m) * 60 + float(s)
        except ValueError:
            pass
    return container.duration / 1_000_000 if container.duration else 0.0


def _clockwise(frame_rotation: float | None) -> int:
    """FFmpeg's display rotation (degrees counter-clockwise) -> degrees clockwise, snapped to 0/90/180/270."""
    if frame_rotation is None or not math.isfinite(frame_rotation):
        return 0
    return int(round(-frame_rotation / 90.0)) % 4 * 90


def _stream_info(container, stream, first: "av.VideoFrame | None") -> VideoInfo:
    rate = stream.average_rate or stream.guessed_rate or stream.base_rate
    fps = float(rate) if rate and math.isfinite(float(rate)) and float(rate) > 0 else FALLBACK_FPS
    rotation = _clockwise(first.rotation) if first is not None else 0
    width = first.width if first is not None else stream.codec_context.width
    height = first.height if first is not None else stream.codec_context.height
    if rotation in (90, 270):  # the stored frame is turned on its side: report the upright size
        width, height = height, width
    pix = first.format.name if first is not None else (stream.codec_context.pix_fmt or "")
    return VideoInfo(width=width, height=height, fps=fps, frame_count=int(stream.frames or 0), rotation=rotation,
                     duration_s=_duration_s(container, stream), codec=stream.codec_context.name, pixel_format=pix)


def probe_video(path: str | os.PathLike, filesystem: "pafs.FileSystem | None" = None) -> VideoInfo:
    """The container's declared size (rotation-corrected), fps, frame count, rotation and duration; decodes the
    first frame only (its display matrix gives the rotation).

    path: a local path, a pyarrow.fs URI, a path on `filesystem`, or a synthetic:// URI. Raises VideoError.
    """
    import av
    uri = os.fspath(path)
    if is_synthetic(uri):
        s = parse_synthetic(uri)
        return VideoInfo(s.width, s.height, s.fps, s.frames, 0, s.frames / s.fps)
    with local_copy(uri, filesystem) as local:
        container, stream = _open_container(local, uri)
        try:
            try:
                first = next(container.decode(stream), None)
            except av.error.FFmpegError:
                first = None
            info = _stream_info(container, stream, first)
        finally:
            container.close()
    if info.width <= 0 or info.height <= 0:
        raise VideoError(uri, "unreadable", "the container declares no video frame size and none decoded")
    return info


# ---- decoding ------------------------------------------------------------------------------------------------------

def _rotate_code(rotation: int):
    import cv2
    return {90: cv2.ROTATE_90_CLOCKWISE, 180: cv2.ROTATE_180, 270: cv2.ROTATE_90_COUNTERCLOCKWISE}.get(rotation)


def downscale_factor(width: int, height: int, max_side: int) -> float:
    """processed / original size so that the longer side is at most `max_side` (1.0 when it already fits)."""
    longer = max(width, height)
    return 1.0 if longer <= max_side else max_side / longer


class _Timestamps:
    """Strictly increasing timestamps (s) from the container, falling back to index / fps (see the module
    docstring). `container_s`: the frame's presentation time in seconds from the stream's start, or None / NaN."""

    def __init__(self, fps: float):
        self.fps = fps
        self.last_index = -1
        self.last_s = -math.inf

    def __call__(self, index: int, container_s: float | None) -> float:
        t = container_s if container_s is not None and math.isfinite(container_s) else math.nan
        if math.isfinite(t) and t > self.last_s:
            out = t
        elif self.last_index < 0:
            out = index / self.fps
        else:
            # Missing or non-monotonic value mid-stream: continue from the last good time at the nominal rate.
            out = self.last_s + (index - self.last_index) / self.fps
        self.last_index, self.last_s = index, out
        return out


class _BatchBuffer:
    """Fills one batch of processed frames at a time: one libswscale pass (colour conversion + downscale) into
    the stored orientation, then the upright rotation. Buffers are allocated once per video."""

    def __init__(self, stream: "FrameStream", info: VideoInfo, stored_size: tuple[int, int]):
        cfg = stream.cfg
        self.stream = stream
        self.stored_size = stored_size                         # (width, height) as decoded
        self.size = (info.width, info.height)                  # rotation-corrected original
        self.scale = downscale_factor(*self.size, cfg.max_side)
        sw, sh = stored_size
        self.stored_out = (max(1, round(sw * self.scale)), max(1, round(sh * self.scale)))
        self.rotate = _rotate_code(info.rotation)
        out_w, out_h = (self.stored_out[1], self.stored_out[0]) if info.rotation in (90, 270) else self.stored_out
        self.images = np.empty((cfg.batch_size, out_h, out_w, 3), np.uint8)
        self.indices: list[int] = []
        self.times: list[float] = []

    def add(self, frame: "av.VideoFrame", index: int, time_s: float) -> FrameBatch | None:
        """Put `frame` in the batch; the full batch when this filled it, else None."""
        import cv2
        if (frame.width, frame.height) != self.stored_size:
            raise VideoError(self.stream.uri, "unreadable", f"frame {index} is {frame.width}x{frame.height}, earlier "
                             f"frames {self.stored_size[0]}x{self.stored_size[1]}: size changes mid-stream are not "
                             "supported; re-encode to one size")
        rgb = frame.to_ndarray(width=self.stored_out[0], height=self.stored_out[1], format="rgb24",
                               interpolation=RESIZE_INTERPOLATION)
        slot = self.images[len(self.indices)]
        if self.rotate is None:
            slot[...] = rgb
        else:
            slot[...] = cv2.rotate(rgb, self.rotate)
        self.indices.append(index)
        self.times.append(time_s)
        return self.flush() if len(self.indices) == len(self.images) else None

    def flush(self) -> FrameBatch | None:
        if not self.indices:
            return None
        n = len(self.indices)
        # Copy: the next batch reuses the buffer, and a consumer may keep this one.
        batch = FrameBatch(video_id=self.stream.video_id, frame_indices=np.asarray(self.indices, np.int32),
                           timestamps_s=np.asarray(self.times, np.float64), images=self.images[:n].copy(),
                           original_width=self.size[0], original_height=self.size[1], scale=self.scale,
                           source_uri=self.stream.uri)
        self.stream.yielded_frames += n
        self.indices, self.times = [], []
        return batch


class FrameStream:
    """Iterable of the `FrameBatch`es of one video; iterate once. After iteration, `decoded_frames` (frames
    presented and decoded), `yielded_frames` (frames put in batches), `findings` (`DecodeFindings`) and `issue`
    (None, or why the video was short) are set.

    uri: local path / pyarrow.fs URI / synthetic:// URI; video_id: the key written into every table (default: the
    file's stem, or the synthetic id); frames_config: the run's [frames] section; filesystem: read `uri` as a path on
    this pyarrow filesystem; on_truncated: "keep" (yield what decodes, warn, set `issue`) or "error" (then raise).
    """

    def __init__(self, uri: str | os.PathLike, frames_config: "FramesConfig", video_id: str | None = None, *,
                 filesystem: "pafs.FileSystem | None" = None, on_truncated: Literal["keep", "error"] = "keep"):
        if on_truncated not in ("keep", "error"):
            raise ValueError(f"on_truncated must be 'keep' or 'error', got {on_truncated!r}")
        self.uri = os.fspath(uri)
        self.cfg = frames_config
        self.filesystem = filesystem
        self.on_truncated = on_truncated
        if is_synthetic(self.uri):
            self.synthetic: SyntheticVideo | None = parse_synthetic(self.uri)
            default_id = self.synthetic.video_id
        else:
            self.synthetic = None
            default_id = Path(urlparse(self.uri).path if "://" in self.uri else self.uri).stem
        self.video_id = video_id or default_id
        self.info: VideoInfo | None = None
        self.findings = DecodeFindings()
        self.decoded_frames = 0
        self.yielded_frames = 0
        self.issue: str | None = None
        self._started = False

    def __iter__(self) -> Iterator[FrameBatch]:
        if self._started:
            raise RuntimeError("a FrameStream decodes its video once; create a new one to decode it again")
        self._started = True
        if self.synthetic is not None:
            yield from self._synthetic_batches(self.synthetic)
            return
        with local_copy(self.uri, self.filesystem) as local:
            yield from self._decoded_batches(local)

    # ---- synthetic
    def _synthetic_batches(self, s: SyntheticVideo) -> Iterator[FrameBatch]:
        self.info = VideoInfo(s.width, s.height, s.fps, s.frames, 0, s.frames / s.fps)
        n = s.frames if self.cfg.max_frames == 0 else min(s.frames, self.cfg.max_frames)
        indices = np.arange(0, n, self.cfg.stride, dtype=np.int32)
        self.decoded_frames = n
        self.findings = DecodeFindings(declared_frames=s.frames, presented_frames=n, codec="synthetic")
        for start in range(0, len(indices), self.cfg.batch_size):
            idx = indices[start:start + self.cfg.batch_size]
            self.yielded_frames += len(idx)
            yield FrameBatch(video_id=self.video_id, frame_indices=idx, timestamps_s=idx / s.fps,
                             images=np.zeros((len(idx), 1, 1, 3), np.uint8), original_width=s.width,
                             original_height=s.height, scale=1.0, source_uri=self.uri)

    # ---- real videos
    def _presented_frames(self, container, stream) -> "Iterator[av.VideoFrame]":
        """Every frame the container presents, in order; stops (recording the error) where FFmpeg fails."""
        import av
        findings = self.findings
        try:
            for packet in container.demux(stream):
                if packet.size and packet.is_discard:
                    findings.discarded_frames += 1
                for frame in packet.decode():
                    findings.corrupt_frames += bool(frame.is_corrupt)
                    yield frame
        except av.error.FFmpegError as error:
            findings.decode_error = f"{type(error).__name__}: {error}"

    def _decoded_batches(self, local: str) -> Iterator[FrameBatch]:
        container, stream = _open_container(local, self.uri)
        try:
            # Frame and slice threads, as many as FFmpeg finds cores (thread_count 0).
            stream.thread_type = "AUTO"
            stream.codec_context.thread_count = 0
            cfg = self.cfg
            limit = cfg.max_frames or None
            start_s = _seconds(stream.start_time, stream.time_base) or 0.0
            buffer: _BatchBuffer | None = None
            stamps: _Timestamps | None = None
            index = 0
            last_s = end_s = 0.0
            for frame in self._presented_frames(container, stream):
                if buffer is None:
                    info = self.info = _stream_info(container, stream, frame)
                    self.findings.codec, self.findings.pixel_format = info.codec, info.pixel_format
                    buffer = _BatchBuffer(self, info, (frame.width, frame.height))
                    stamps = _Timestamps(info.fps)
                assert stamps is not None
                t = frame.time
                last_s = stamps(index, None if t is None else t - start_s)
                step = _seconds(frame.duration, frame.time_base) or 1.0 / stamps.fps
                end_s = last_s + step
                if index % cfg.stride == 0:
                    full = buffer.add(frame, index, last_s)
                    if full is not None:
                        yield full
                index += 1
                if limit is not None and index >= limit:
                    break
            self.decoded_frames = index
            if buffer is not None:
                rest = buffer.flush()
                if rest is not None:
                    yield rest
            if self.info is None:
                self.info = _stream_info(container, stream, None)
        finally:
            container.close()
        self._check_complete(self.info, index, end_s, stopped_early=limit is not None and index >= limit)

    def _check_complete(self, info: VideoInfo, decoded: int, end_s: float, stopped_early: bool) -> None:
        findings = self.findings
        findings.presented_frames = decoded
        findings.declared_frames = info.frame_count or None
        if decoded == 0:
            raise VideoError(self.uri, "unreadable", "the container opened but no frame decoded ("
                             + (findings.decode_error or "no data in the video stream") + "); re-encode it to H.264 "
                             "or fetch it again")
        if stopped_early:
            return
        gap = info.duration_s - end_s
        short = info.duration_s > 0 and gap > max(TRUNCATION_MIN_GAP_S, TRUNCATION_TOLERANCE * info.duration_s)
        if findings.decode_error is None and not short:
            # A complete decode that presents fewer frames than stored: an edit list hides the rest.
            findings.edit_list = findings.discarded_frames > 0 or (
                findings.declared_frames is not None and decoded < findings.declared_frames)
            return
        why = (f"decoding failed at {end_s:.2f} s ({findings.decode_error})" if findings.decode_error is not None
               else f"the last frame ends at {end_s:.2f} s")
        self.issue = (f"{why} of the {info.duration_s:.2f} s the container declares, after {decoded} frames (all "
                      "yielded); the file is cut short (an interrupted download or copy?): fetch it again")
        if self.on_truncated == "error":
            raise VideoError(self.uri, "truncated", self.issue)
        warnings.warn(f"video {self.uri}: truncated: {self.issue}", RuntimeWarning, stacklevel=3)


def iter_frame_batches(uri: str | os.PathLike, config: Any, video_id: str | None = None, *,
                       filesystem: "pafs.FileSystem | None" = None,
                       on_truncated: Literal["keep", "error"] = "keep") -> FrameStream:
    """Stream the frames of one video as FrameBatch objects (see `FrameStream`); `config` is its [frames] section
    (`FramesConfig`), or the run's Config, whose [frames] is taken. Errors that can be told before decoding
    (missing, empty, not a video, unreadable) are raised when iteration starts."""
    frames_config = getattr(config, "frames", config)
    return FrameStream(uri, frames_config, video_id, filesystem=filesystem, on_truncated=on_truncated)
