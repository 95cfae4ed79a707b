"""keypoints from pose-format `.pose` files (sign-language-processing/pose) of MediaPipe Holistic layout.

Why a reader of our own: the `pose-format` package would pull PyAV (~37 MB) and a video helper package for what is a
small binary format. Format (little-endian), as written by pose-format:

    header:  float32 version | uint16 width, height, depth | uint16 number of components
             per component: str name | str point format (e.g. "XYZC") | uint16 points, limbs, colors
                            points x str | limbs x (uint16, uint16) | colors x (uint16 r, g, b)
             (str = uint16 byte length + UTF-8 bytes)
    body v0.1: uint16 fps | uint16 frames (unreliable: overflows, so the count is taken from the bytes left)
               | uint16 people | float32 data (frames, people, points, dims)
               | float32 confidence (frames, people, points)
    body v0.2: float32 fps | uint32 frames | uint16 people | data | confidence (as v0.1)

dims = len(longest point format) - 1 (the last letter, "C", is the confidence, stored apart).

Holistic layout: components POSE_LANDMARKS (33), FACE_LANDMARKS (468/478), LEFT_HAND_LANDMARKS (21),
RIGHT_HAND_LANDMARKS (21), optionally POSE_WORLD_LANDMARKS (33). pose-format writes x * width and y * height
(pixels of the header's frame size) and z as MediaPipe gives it, for EVERY component - the world landmarks too, so
their metres are (x / width, y / height, z). A frame where nothing was found has zeros with confidence 0; pose
"detected" = some POSE_LANDMARKS confidence > 0.

The backend finds `<video_id>.pose` in `[keypoints] pose_dir`, else `<stem>.pose` next to the video (local or on
the video's pyarrow filesystem). Frame i of the batch is pose frame i (the file was made from the same video);
frames beyond the file's frame count are "not detected" (with a warning). Pixel coordinates are rescaled from the
file's frame size to the batch's original frame size when they differ.
"""
from __future__ import annotations

import os
import struct
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, Mapping
from urllib.parse import urlparse

import numpy as np

from ..base import FrameBatch, ModelTimer, OperatorContext, OperatorStats
from .pose_landmarks import NUM_LANDMARKS

if TYPE_CHECKING:
    import pyarrow as pa

    from ..keypoints import KeypointsConfig

POSE_COMPONENT = "POSE_LANDMARKS"
WORLD_COMPONENT = "POSE_WORLD_LANDMARKS"


class PoseFileError(ValueError):
    """A .pose file is missing, truncated, of an unknown version or not of MediaPipe Holistic layout."""


@dataclass(frozen=True)
class PoseComponent:
    """One component of a pose file. data: (F, people, P, dims) float32; confidence: (F, people, P) float32."""
    name: str
    point_format: str
    points: tuple[str, ...]
    data: np.ndarray = field(repr=False)
    confidence: np.ndarray = field(repr=False)


@dataclass(frozen=True)
class PoseFile:
    version: float
    width: int
    height: int
    depth: int
    fps: float
    frame_count: int
    people: int
    components: dict[str, PoseComponent]


class _Reader:
    def __init__(self, data: bytes, where: str):
        self.data, self.at, self.where = data, 0, where

    def unpack(self, fmt: str) -> tuple:
        s = struct.Struct("<" + fmt)
        if self.at + s.size > len(self.data):
            raise PoseFileError(f"{self.where}: file ends inside the header (at byte {self.at}); it is truncated")
        out = s.unpack_from(self.data, self.at)
        self.at += s.size
        return out

    def string(self) -> str:
        (n,) = self.unpack("H")
        raw = self.unpack(f"{n}s")[0]
        return raw.decode("utf-8")

    def floats(self, shape: tuple[int, ...]) -> np.ndarray:
        count = int(np.prod(shape))
        if self.at + 4 * count > len(self.data):
            raise PoseFileError(f"{self.where}: expected {count} float32 values at byte {self.at}, the file has "
                                f"{(len(self.data) - self.at) // 4}; it is truncated")
        out = np.frombuffer(self.data, "<f4", count, self.at).reshape(shape)
        self.at += 4 * count
        return out


def read_pose_file(source: str | os.PathLike | bytes | BinaryIO, where: str | None = None) -> PoseFile:
    """Parse a pose-format file (v0.1 or v0.2): a path, the file's bytes, or an open binary file."""
    if isinstance(source, (bytes, bytearray)):
        data, where = bytes(source), where or "<bytes>"
    elif hasattr(source, "read"):
        data, where = source.read(), where or getattr(source, "name", "<stream>")
    else:
        path = Path(source)
        if not path.is_file():
            raise PoseFileError(f"pose file {path} does not exist")
        data, where = path.read_bytes(), where or str(path)
    r = _Reader(data, where)
    (version,) = r.unpack("f")
    version = round(version, 3)
    if version not in (0.1, 0.2):
        raise PoseFileError(f"{where}: pose-format version {version} is not supported (0.1 and 0.2 are); "
                            "is this a .pose file?")
    width, height, depth = r.unpack("HHH")
    (n_components,) = r.unpack("H")
    headers = []
    for _ in range(n_components):
        name, point_format = r.string(), r.string()
        n_points, n_limbs, n_colors = r.unpack("HHH")
        points = tuple(r.string() for _ in range(n_points))
        r.at += 4 * n_limbs + 6 * n_colors  # limbs and colours: drawing only
        headers.append((name, point_format, points))
    if not headers:
        raise PoseFileError(f"{where}: the header declares no components")
    total_points = sum(len(h[2]) for h in headers)
    dims = max(len(h[1]) for h in headers) - 1
    if version == 0.1:
        fps, _frames16 = r.unpack("HH")
        (people,) = r.unpack("H")
        frame_bytes = people * total_points * (dims + 1) * 4
        frames = (len(data) - r.at) // frame_bytes if frame_bytes else 0
    else:
        (fps,) = r.unpack("f")
        (frames,) = r.unpack("I")
        (people,) = r.unpack("H")
    values = r.floats((frames, people, total_points, dims))
    confidence = r.floats((frames, people, total_points))
    components = {}
    start = 0
    for name, point_format, points in headers:
        sl = slice(start, start + len(points))
        start += len(points)
        components[name] = PoseComponent(name, point_format, points, values[:, :, sl], confidence[:, :, sl])
    return PoseFile(float(version), width, height, depth, float(fps), int(frames), int(people), components)


def holistic_pose_landmarks(pose: PoseFile, person: int = 0) -> dict[str, np.ndarray]:
    """The 33 MediaPipe Pose landmarks of a Holistic pose file, in our keypoints convention.

    Returns pose_detected (F,) bool; keypoints_2d (F, 33, 2) float32 pixels of the file's frame (width x height);
    keypoints_conf (F, 33) float32 visibility; world_landmarks (F, 33, 3) float32 metres (NaN when the file has no
    POSE_WORLD_LANDMARKS component). Undetected frames: NaN landmarks, confidence 0.
    """
    comp = pose.components.get(POSE_COMPONENT)
    if comp is None or len(comp.points) != NUM_LANDMARKS or comp.data.shape[-1] < 2:
        raise PoseFileError(f"pose file is not of MediaPipe Holistic layout: needs a {POSE_COMPONENT} component "
                            f"of 33 points with x, y; components: "
                            f"{ {k: len(c.points) for k, c in pose.components.items()} }")
    if not 0 <= person < pose.people:
        raise PoseFileError(f"pose file has {pose.people} people, asked for person {person}")
    conf = np.asarray(comp.confidence[:, person], np.float32)
    detected = (conf > 0).any(axis=1)
    kp2d = np.array(comp.data[:, person, :, :2], np.float32)
    world = np.full((pose.frame_count, NUM_LANDMARKS, 3), np.nan, np.float32)
    wcomp = pose.components.get(WORLD_COMPONENT)
    if wcomp is not None and len(wcomp.points) == NUM_LANDMARKS and wcomp.data.shape[-1] >= 3:
        # pose-format multiplied the world x, y by the frame size like image landmarks (see the module docstring).
        unscale = np.array([pose.width or 1, pose.height or 1, 1], np.float32)
        world = np.array(wcomp.data[:, person, :, :3], np.float32) / unscale
    kp2d[~detected] = np.nan
    world[~detected] = np.nan
    conf = np.where(detected[:, None], np.clip(conf, 0, 1), 0).astype(np.float32)
    return dict(pose_detected=detected, keypoints_2d=kp2d, keypoints_conf=conf, world_landmarks=world)


class PoseFileBackend:
    name = "pose_file"

    def __init__(self, config: "KeypointsConfig", context: OperatorContext):
        self.pose_dir = config.pose_dir
        self._video_id: str | None = None
        self._heavy_landmarks: dict[str, np.ndarray] | None = None
        self._heavy_file: PoseFile | None = None
        self._path: str | None = None
        self._warned = False

    def __getstate__(self) -> dict[str, Any]:
        state = {k: v for k, v in self.__dict__.items() if not k.startswith("_heavy")}
        state.update(_heavy_landmarks=None, _heavy_file=None, _video_id=None)
        return state

    def setup(self) -> None:
        pass

    def identity(self) -> dict[str, Any]:
        return {"model": "pose-format .pose file (MediaPipe Holistic layout)", "pose_dir": self.pose_dir}

    def _candidates(self, frames: FrameBatch) -> list[str]:
        out = []
        if self.pose_dir:
            out.append(self.pose_dir.rstrip("/") + f"/{frames.video_id}.pose")
        src = frames.source_uri
        if src and not src.startswith("synthetic://"):
            if "://" in src:
                parsed = urlparse(src)
                stem_path = parsed.path.rsplit(".", 1)[0] if "." in Path(parsed.path).name else parsed.path
                out.append(f"{parsed.scheme}://{parsed.netloc}{stem_path}.pose")
            else:
                out.append(str(Path(src).with_suffix(".pose")))
        return out

    def _load(self, frames: FrameBatch) -> None:
        tried = self._candidates(frames)
        for cand in tried:
            data = _read_bytes(cand)
            if data is not None:
                self._heavy_file = read_pose_file(data, where=cand)
                self._heavy_landmarks = self.landmarks_of(self._heavy_file)
                self._path = cand
                self._video_id = frames.video_id
                self._warned = False
                return
        raise PoseFileError(
            f"no pose file for video {frames.video_id!r}: looked for {tried or 'nothing'}. Put <video_id>.pose in "
            f"{self.pose_dir_keys}, or <stem>.pose next to the video")

    #: Where the error message says the .pose files go.
    pose_dir_keys = "[keypoints] pose_dir"

    def landmarks_of(self, pose_file: "PoseFile") -> dict[str, np.ndarray]:
        """The landmarks this backend reads from a Holistic .pose file (the body's POSE_LANDMARKS)."""
        return holistic_pose_landmarks(pose_file)

    #: The column that says a frame was detected, and the pixel column scaled to the video's frame size (with how
    #: many of its coordinates are image x / y: x, y, and for the face's relative depth, x again).
    detected_key = "pose_detected"
    pixel_key = "keypoints_2d"
    pixel_dims = 2

    def predict(self, frames: FrameBatch, inputs: Mapping[str, "pa.Table"], stats: OperatorStats) -> dict[str, Any]:
        with ModelTimer(stats):
            if self._video_id != frames.video_id or self._heavy_landmarks is None:
                self._load(frames)
            assert self._heavy_landmarks is not None and self._heavy_file is not None
            lm, pf = self._heavy_landmarks, self._heavy_file
            idx = np.asarray(frames.frame_indices, np.int64)
            inside = idx < pf.frame_count
            if not inside.all() and not self._warned:
                warnings.warn(f"pose file {self._path} has {pf.frame_count} frames; video {frames.video_id!r} frame "
                              f"{int(idx[~inside][0])} and later are marked as not detected", RuntimeWarning)
                self._warned = True
            safe = np.where(inside, idx, 0)
            out = {k: v[safe].copy() for k, v in lm.items()}
            out[self.detected_key] &= inside
            if pf.width and pf.height and (pf.width, pf.height) != (frames.original_width, frames.original_height):
                sx, sy = frames.original_width / pf.width, frames.original_height / pf.height
                out[self.pixel_key] *= np.array([sx, sy, sx][:self.pixel_dims], np.float32)
        return out


def _read_bytes(location: str) -> bytes | None:
    """The bytes at a local path or pyarrow.fs URI, None when there is nothing there."""
    if "://" not in location or location.startswith("file://"):
        p = Path(urlparse(location).path if location.startswith("file://") else location)
        return p.read_bytes() if p.is_file() else None
    import pyarrow.fs as pafs
    from tamaththul3d.storage import open_location  # S3 endpoint and credentials as the run directory's
    fs, path = open_location(location)
    if fs.get_file_info(path).type != pafs.FileType.File:
        return None
    with fs.open_input_stream(path) as f:
        return f.read()
