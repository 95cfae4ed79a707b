"""Phone-style clips made by the tests from a shared real clip with the ffmpeg binary of the `imageio-ffmpeg`
wheel: trimmed by stream copy (an edit list), HEVC 8/10-bit, AV1, VP9, rotation flags, variable and 60 fps, cut
short, audio only, a still image named .mp4. Short (about 1-2 s, 320x240) to keep CI fast.

`expected_presented_frames` asks that ffmpeg how many frames it shows (`ffmpeg -i f -f null -`), the count every
test compares the decoder's against.
"""
from __future__ import annotations

import re
import shutil
import struct
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

from shared_data import clip_path

ROOT = Path(__file__).resolve().parents[2]
SHARED_CLIP = clip_path("asl_wrong_what")


def ffmpeg_exe() -> str:
    """The wheel's ffmpeg; skips (with the reason) where the dev extra or the shared clip is absent."""
    try:
        import imageio_ffmpeg
    except ImportError:
        pytest.skip("imageio-ffmpeg is not installed (pip install -e '.[dev]'); its ffmpeg makes the test clips")
    if not SHARED_CLIP.exists():
        pytest.skip(f"the shared clip {SHARED_CLIP} is absent (../shared/data next to the project root)")
    return imageio_ffmpeg.get_ffmpeg_exe()


def ffmpeg(exe: str, *args: str) -> None:
    res = subprocess.run([exe, "-nostdin", "-hide_banner", "-loglevel", "error", "-y", *args], capture_output=True,
                         text=True, timeout=120)
    if res.returncode != 0:
        raise RuntimeError(f"ffmpeg {' '.join(args)} failed: {res.stderr[-2000:]}")


def has_encoder(exe: str, name: str) -> bool:
    out = subprocess.run([exe, "-hide_banner", "-encoders"], capture_output=True, text=True, timeout=60).stdout
    return re.search(rf"^\s*V\S*\s+{re.escape(name)}\s", out, re.M) is not None


def expected_presented_frames(exe: str, path: Path) -> int:
    """The frames ffmpeg decodes and presents from the first video stream (what a player shows)."""
    res = subprocess.run([exe, "-nostdin", "-hide_banner", "-i", str(path), "-map", "0:v:0", "-f", "null", "-"],
                         capture_output=True, text=True, timeout=120)
    counts = re.findall(r"frame=\s*(\d+)", res.stderr)
    if res.returncode != 0 or not counts:
        raise RuntimeError(f"ffmpeg could not decode {path}: {res.stderr[-1000:]}")
    return int(counts[-1])


def cut_like_head_c(src: Path, dst: Path, keep: float = 0.5) -> Path:
    """The first `keep` share of `src`'s bytes (what `head -c` leaves of an interrupted download)."""
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * keep)])
    return dst


def shorten_edit_list(src: Path, dst: Path, seconds: float) -> Path:
    """`src` (a MOV/MP4 with a one-entry edit list, as a stream-copy trim writes) with the edit cut to `seconds`:
    a clip trimmed at both ends, whose stored frames run past the presented span on either side (what a phone
    gallery's trim of both ends writes)."""
    data = bytearray(src.read_bytes())
    mvhd = data.find(b"mvhd")
    version = data[mvhd + 4]
    timescale_at = mvhd + 8 + (8 if version == 0 else 16)
    timescale = struct.unpack(">I", data[timescale_at:timescale_at + 4])[0]
    elst = data.find(b"elst")
    assert elst > 0 and struct.unpack(">I", data[elst + 8:elst + 12])[0] == 1, "expected one edit list entry"
    duration = int(seconds * timescale)  # in the movie's timescale
    if data[elst + 4] == 0:
        data[elst + 12:elst + 16] = struct.pack(">I", duration)
    else:
        data[elst + 12:elst + 20] = struct.pack(">Q", duration)
    dst.write_bytes(bytes(data))
    return dst


@dataclass(frozen=True)
class Clip:
    path: Path
    expect: str            # "done" or the failure reason
    rotation: int = 0      # display rotation, degrees clockwise
    edit_list: bool = False


H264 = ["-c:v", "libx264", "-preset", "ultrafast", "-pix_fmt", "yuv420p"]
HEVC = ["-c:v", "libx265", "-preset", "ultrafast", "-tag:v", "hvc1", "-x265-params", "log-level=error"]


def make_matrix(exe: str, folder: Path) -> dict[str, Clip]:
    """Every clip of the codec matrix, by video id (the file's stem)."""
    src = str(SHARED_CLIP)
    folder.mkdir(parents=True, exist_ok=True)
    work = folder.parent / f"{folder.name}-sources"
    work.mkdir(exist_ok=True)
    clips: dict[str, Clip] = {}

    def out(name: str, expect: str = "done", **kw) -> str:
        clips[Path(name).stem] = Clip(folder / name, expect, **kw)
        return str(folder / name)

    # Trimmed by stream copy, as a gallery app does: the stored frames from the keyframe on, an edit list to show.
    ffmpeg(exe, "-ss", "0.9", "-t", "1.2", "-i", src, "-c", "copy", out("h264_trimmed.MOV", edit_list=True))
    shorten_edit_list(folder / "h264_trimmed.MOV", Path(out("h264_trimmed_both_ends.mov", edit_list=True)), 0.6)
    ffmpeg(exe, "-t", "2.2", "-i", src, *HEVC, "-pix_fmt", "yuv420p10le", str(work / "hevc10.mov"))
    ffmpeg(exe, "-ss", "0.9", "-t", "1.2", "-i", str(work / "hevc10.mov"), "-c", "copy",
           out("hevc10_trimmed.mov", edit_list=True))
    ffmpeg(exe, "-t", "1", "-i", src, *HEVC, "-pix_fmt", "yuv420p", out("hevc8.mov"))
    av1 = ["-c:v", "libsvtav1", "-preset", "12"] if has_encoder(exe, "libsvtav1") else \
        ["-c:v", "libaom-av1", "-cpu-used", "8", "-row-mt", "1"]
    ffmpeg(exe, "-t", "1", "-i", src, *av1, out("av1.mp4"))
    ffmpeg(exe, "-t", "1", "-i", src, "-c:v", "libvpx-vp9", "-deadline", "realtime", "-cpu-used", "8",
           "-b:v", "300k", out("vp9.webm"))
    for ccw in (90, 180, 270):  # ffmpeg's display_rotation is counter-clockwise
        ffmpeg(exe, "-display_rotation", str(ccw), "-t", "1", "-i", src, "-c", "copy",
               out(f"rot{ccw}ccw.mp4", rotation=(360 - ccw) % 360))
    # Variable frame rate: every fifth frame dropped, the others keep their times.
    ffmpeg(exe, "-t", "1.5", "-i", src, "-vf", r"select=not(eq(mod(n\,5)\,2))", "-fps_mode", "vfr", *H264,
           out("vfr.mp4"))
    ffmpeg(exe, "-t", "1", "-i", src, "-vf", "fps=60", *H264, out("fps60.mp4"))
    # Cut short: index at the end (lost with the tail) and index in front (the media data ends early).
    ffmpeg(exe, "-t", "2", "-i", src, *H264, str(work / "full.mp4"))
    ffmpeg(exe, "-t", "2", "-i", src, *H264, "-movflags", "+faststart", str(work / "full_faststart.mp4"))
    cut_like_head_c(work / "full.mp4", Path(out("cut.mp4", "truncated")))
    cut_like_head_c(work / "full_faststart.mp4", Path(out("cut_faststart.mp4", "truncated")))
    ffmpeg(exe, "-f", "lavfi", "-i", "sine=frequency=440:duration=1", "-c:a", "aac", out("audio_only.mp4",
                                                                                          "not_video"))
    ffmpeg(exe, "-i", src, "-frames:v", "1", str(work / "still.png"))
    shutil.copyfile(work / "still.png", out("still.mp4", "not_video"))
    return clips
