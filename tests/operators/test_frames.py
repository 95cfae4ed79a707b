"""workflow/frames.py: decoding, batching, timestamps, rotation, downscaling, sources and the failure reasons."""
from __future__ import annotations

import struct
import warnings
from pathlib import Path

import cv2
import numpy as np
import pyarrow.fs as pafs
import pytest

from tamaththul3d.workflow.config import Config, FramesConfig
from tamaththul3d.workflow.run.frames import (FrameStream, VideoError, _Timestamps, downscale_factor, iter_frame_batches,
                             parse_synthetic, probe_video)
from shared_data import needs_clips, shared_videos

SHARED_VIDEOS = shared_videos()
needs_shared = needs_clips()

W, H, FPS = 64, 48, 10.0


def frame_level(i: int) -> int:
    """Grey level of frame i in the generated videos (wide steps survive mp4v compression)."""
    return 30 + 20 * i


def make_video(path: Path, n: int = 10, width: int = W, height: int = H, fps: float = FPS) -> Path:
    """n frames: grey level frame_level(i), a pure-red (BGR 0,0,255) block in the top-left quarter."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    assert writer.isOpened()
    for i in range(n):
        img = np.full((height, width, 3), frame_level(i), np.uint8)
        img[: height // 4, : width // 4] = (0, 0, 255)
        writer.write(img)
    writer.release()
    return path


def _boxes(data: bytes, start: int = 0, end: int | None = None):
    end = len(data) if end is None else end
    while start < end:
        size, kind = struct.unpack(">I4s", data[start:start + 8])
        yield kind, start, size
        start += size


def faststart(data: bytes) -> bytes:
    """Move the 'moov' index before 'mdat' (as `ffmpeg -movflags faststart` does), fixing the chunk offsets, so
    that cutting the file's tail truncates the media data but keeps the header (an interrupted download)."""
    boxes = {kind: (start, size) for kind, start, size in _boxes(data)}
    ms, msize = boxes[b"moov"]
    ds, dsize = boxes[b"mdat"]
    assert ms > ds, "already faststart"
    moov = bytearray(data[ms:ms + msize])
    at = moov.find(b"stco")
    while at >= 0:
        count = struct.unpack(">I", moov[at + 8:at + 12])[0]
        for k in range(count):
            o = at + 12 + 4 * k
            moov[o:o + 4] = struct.pack(">I", struct.unpack(">I", moov[o:o + 4])[0] + msize)
        at = moov.find(b"stco", at + 4)
    return data[:ds] + bytes(moov) + data[ds:ds + dsize]


def set_rotation(data: bytes, degrees: int) -> bytes:
    """Write a display matrix rotating by `degrees` clockwise into the (first) video track header."""
    out = bytearray(data)
    at = out.find(b"tkhd")
    version = out[at + 4]
    matrix_at = at + 8 + (20 if version == 0 else 32) + 16
    c, s = {90: (0, 1), 180: (-1, 0), 270: (0, -1)}[degrees]
    one = 1 << 16
    out[matrix_at:matrix_at + 36] = struct.pack(">9i", c * one, s * one, 0, -s * one, c * one, 0, 0, 0, 1 << 30)
    return bytes(out)


def collect(stream):
    batches = list(stream)
    return batches, (np.concatenate([b.frame_indices for b in batches]) if batches else np.zeros(0, int))


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> Path:
    return make_video(tmp_path_factory.mktemp("videos") / "clip.mp4")


def test_probe(video):
    info = probe_video(video)
    assert (info.width, info.height, info.frame_count, info.rotation) == (W, H, 10, 0)
    assert info.fps == pytest.approx(FPS)


def test_batches_cover_every_frame_in_order_rgb(video):
    cfg = FramesConfig(batch_size=4)
    stream = iter_frame_batches(video, cfg)
    batches, idx = collect(stream)
    assert [len(b) for b in batches] == [4, 4, 2]
    np.testing.assert_array_equal(idx, np.arange(10))
    assert stream.decoded_frames == 10 and stream.yielded_frames == 10 and stream.issue is None
    for b in batches:
        assert b.video_id == "clip" and b.images.dtype == np.uint8 and b.images.shape[1:] == (H, W, 3)
        assert (b.original_width, b.original_height, b.scale) == (W, H, 1.0)
        assert b.frame_indices.dtype == np.int32 and b.timestamps_s.dtype == np.float64
        # RGB: the block written as BGR (0, 0, 255) is red.
        block = b.images[:, 2:8, 2:10].reshape(len(b), -1, 3).mean(1)
        assert (block[:, 0] > 200).all() and (block[:, 2] < 60).all()
        levels = b.images[:, H // 2:, W // 2:].reshape(len(b), -1).mean(1)
        np.testing.assert_allclose(levels, [frame_level(i) for i in b.frame_indices], atol=6)
    times = np.concatenate([b.timestamps_s for b in batches])
    np.testing.assert_allclose(times, np.arange(10) / FPS, atol=1e-6)


def test_stride_and_max_frames(video):
    _, idx = collect(iter_frame_batches(video, FramesConfig(stride=3, batch_size=2)))
    np.testing.assert_array_equal(idx, [0, 3, 6, 9])
    stream = iter_frame_batches(video, FramesConfig(stride=2, max_frames=5))
    batches, idx = collect(stream)
    np.testing.assert_array_equal(idx, [0, 2, 4])  # max_frames counts source frames
    np.testing.assert_allclose(batches[0].timestamps_s, [0.0, 0.2, 0.4], atol=1e-6)
    assert stream.issue is None  # stopping early is not a truncation


def test_full_config_accepted_and_stream_decodes_once(video):
    stream = iter_frame_batches(video, Config())
    assert sum(len(b) for b in stream) == 10
    with pytest.raises(RuntimeError, match="once"):
        list(stream)


def test_downscale_large_frames(tmp_path):
    path = make_video(tmp_path / "big.mp4", n=3, width=320, height=160)
    (b,) = list(iter_frame_batches(path, FramesConfig(max_side=64)))
    assert b.scale == pytest.approx(0.2)
    assert b.images.shape == (3, 32, 64, 3)
    assert (b.original_width, b.original_height) == (320, 160)
    assert downscale_factor(3840, 2160, 1280) == pytest.approx(1 / 3)
    assert downscale_factor(640, 480, 1280) == 1.0


@pytest.mark.parametrize("degrees", [90, 180, 270])
def test_rotation_metadata_is_applied(tmp_path, video, degrees):
    path = tmp_path / f"rot{degrees}.mp4"
    path.write_bytes(set_rotation(video.read_bytes(), degrees))
    info = probe_video(path)
    assert info.rotation == degrees
    upright = (H, W) if degrees in (90, 270) else (W, H)
    assert (info.width, info.height) == upright
    (b,) = list(iter_frame_batches(path, FramesConfig()))
    assert (b.original_width, b.original_height) == upright
    img = b.images[0].astype(float)
    red = (img[..., 0] > 200) & (img[..., 2] < 60)
    rows, cols = np.nonzero(red)
    # The block stored top-left is shown top-right (90 cw), bottom-right (180) or bottom-left (270).
    hh, ww = img.shape[:2]
    top, left = rows.mean() < hh / 2, cols.mean() < ww / 2
    assert (top, left) == {90: (True, False), 180: (False, False), 270: (False, True)}[degrees]


def test_truncated_video_yields_what_decodes(tmp_path, video):
    full = faststart(video.read_bytes())
    path = tmp_path / "cut.mp4"
    mdat = {kind: (start, size) for kind, start, size in _boxes(full)}[b"mdat"]
    path.write_bytes(full[: mdat[0] + mdat[1] // 3])  # keep the header and the first third of the media data
    assert probe_video(path).frame_count == 10
    stream = iter_frame_batches(path, FramesConfig())
    with pytest.warns(RuntimeWarning, match="truncated"):
        _, idx = collect(stream)
    assert 0 < stream.decoded_frames < 10
    np.testing.assert_array_equal(idx, np.arange(stream.decoded_frames))
    assert f"after {stream.decoded_frames} frames" in stream.issue and "of the 1.00 s" in stream.issue
    strict = iter_frame_batches(path, FramesConfig(), on_truncated="error")
    with pytest.raises(VideoError) as e:
        collect(strict)
    assert e.value.reason == "truncated" and strict.yielded_frames == strict.decoded_frames


def test_faststart_copy_is_complete(tmp_path, video):
    # The helper itself must not lose frames, else the truncation test would prove nothing.
    path = tmp_path / "fast.mp4"
    path.write_bytes(faststart(video.read_bytes()))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, idx = collect(iter_frame_batches(path, FramesConfig()))
    np.testing.assert_array_equal(idx, np.arange(10))


@pytest.mark.parametrize("case, reason", [("missing", "missing"), ("empty", "empty"), ("text", "not_video"),
                                          ("garbage", "not_video"), ("no_index", "unreadable")])
def test_bad_files_raise_with_reason(tmp_path, video, case, reason):
    path = tmp_path / f"{case}.mp4"
    if case == "empty":
        path.write_bytes(b"")
    elif case == "text":
        path.write_text("this is not a video\nreally\n")
    elif case == "garbage":
        path.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    elif case == "no_index":
        data = video.read_bytes()  # moov at the end: cutting it off leaves ftyp + mdat, no index
        path.write_bytes(data[: data.find(b"moov") - 4])
    with pytest.raises(VideoError) as e:
        probe_video(path)
    assert e.value.reason == reason and str(path) in str(e.value)
    with pytest.raises(VideoError) as e:
        list(iter_frame_batches(path, FramesConfig()))
    assert e.value.reason == reason
    assert isinstance(e.value, ValueError)


def test_timestamp_fallbacks():
    # Container gives nothing: index / fps.
    t = _Timestamps(25.0)
    np.testing.assert_allclose([t(i, None) for i in range(4)], np.arange(4) / 25.0)
    # Non-monotonic and NaN values mid-stream: continue from the last good time at 1/fps, strictly increasing.
    t = _Timestamps(10.0)
    out = [t(0, 0.0), t(1, 0.1), t(2, 0.05), t(3, float("nan")), t(4, 0.4)]
    np.testing.assert_allclose(out, [0.0, 0.1, 0.2, 0.3, 0.4])
    assert np.all(np.diff(out) > 0)


def test_synthetic_scheme():
    uri = "synthetic://vid_7?frames=10&width=1920&height=1080&fps=25"
    assert parse_synthetic(uri).video_id == "vid_7"
    info = probe_video(uri)
    assert (info.width, info.height, info.frame_count, info.fps) == (1920, 1080, 10, 25.0)
    stream = iter_frame_batches(uri, FramesConfig(batch_size=4, stride=2))
    batches, idx = collect(stream)
    np.testing.assert_array_equal(idx, [0, 2, 4, 6, 8])
    assert batches[0].images.shape == (4, 1, 1, 3) and batches[0].video_id == "vid_7"
    assert (batches[0].original_width, batches[0].original_height) == (1920, 1080)
    np.testing.assert_allclose(batches[1].timestamps_s, [0.32])
    with pytest.raises(VideoError, match="synthetic://<video_id>"):
        parse_synthetic("synthetic://x?width=3")


def test_pyarrow_filesystem_source_is_copied_locally(video):
    fs = pafs._MockFileSystem()  # an in-memory, non-local pyarrow filesystem
    fs.create_dir("bucket")
    with fs.open_output_stream("bucket/remote.mp4") as out:
        out.write(video.read_bytes())
    assert probe_video("bucket/remote.mp4", filesystem=fs).frame_count == 10
    stream = FrameStream("bucket/remote.mp4", FramesConfig(), filesystem=fs)
    _, idx = collect(stream)
    assert stream.video_id == "remote" and len(idx) == 10
    with pytest.raises(VideoError) as e:
        probe_video("bucket/absent.mp4", filesystem=fs)
    assert e.value.reason == "missing"


@pytest.mark.s3
def test_s3_uri(s3_server, video, monkeypatch):
    for k, v in s3_server.env().items():
        monkeypatch.setenv(k, v)
    fs = s3_server.filesystem()
    with fs.open_output_stream(f"{s3_server.bucket}/videos/s3clip.mp4") as out:
        out.write(video.read_bytes())
    uri = s3_server.uri("videos", "s3clip.mp4")
    assert probe_video(uri).frame_count == 10
    stream = iter_frame_batches(uri, FramesConfig(batch_size=3))
    _, idx = collect(stream)
    assert stream.video_id == "s3clip" and len(idx) == 10


@needs_shared
@pytest.mark.realdata
@pytest.mark.parametrize("path", SHARED_VIDEOS, ids=lambda p: p.stem)
def test_real_videos(path):
    info = probe_video(path)
    stream = iter_frame_batches(path, FramesConfig(batch_size=32))
    batches, idx = collect(stream)
    assert stream.issue is None and stream.decoded_frames == info.frame_count
    np.testing.assert_array_equal(idx, np.arange(info.frame_count))
    times = np.concatenate([b.timestamps_s for b in batches])
    assert np.all(np.diff(times) > 0)
    np.testing.assert_allclose(np.diff(times).mean(), 1 / info.fps, rtol=0.02)
    assert batches[0].images.shape[1:] == (info.height, info.width, 3)
