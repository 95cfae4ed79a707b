"""One BVH motion file per video (`export --format bvh`), for retargeting in Blender, MotionBuilder, Maya, Unity or
Unreal.

Layout (the rig, frames and shape: workflow.release.rig):
- HIERARCHY: the 55 SMPL-X joints, named as SMPL-X names them, depth first (`hierarchy_order`; the motion's
  channels follow that order, as BVH requires); OFFSET = the joint's rest position relative to its parent for the video's shape, in METRES, y up
  (the SMPL-X T-pose); the root `pelvis` has OFFSET 0 and six channels (Xposition Yposition Zposition Zrotation
  Xrotation Yrotation), every other joint three (Zrotation Xrotation Yrotation); a leaf joint ends in an End Site
  END_SITE_FRACTION of its own bone further on;
- MOTION: one line per release row; `Frame Time` = 1 / the video's frame rate (the median timestamp step).
  Rotations are Euler angles in degrees, applied Z then X then Y about the joint's rotating axes (R = Rz Rx Ry),
  the standard BVH reading of that channel order. The root position is the pelvis in the y-up camera frame (the
  camera at the origin looking down -z).
BVH has no mesh, no expression and no timestamps: a video with dropped frames plays at the median rate (the
release's `timestamp_s` and the glTF animation keep the real times).
"""
from __future__ import annotations

import io
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tamaththul3d.workflow.release.rig import VideoRig

BVH_DIR = "bvh"
ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
JOINT_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")
#: scipy's intrinsic Euler sequence for JOINT_CHANNELS (R = Rz Rx Ry).
EULER_SEQUENCE = "ZXY"
#: Length of a leaf joint's End Site, as a fraction of the bone that ends in it.
END_SITE_FRACTION = 0.5


def _children(parents: tuple[int, ...]) -> dict[int, list[int]]:
    children: dict[int, list[int]] = {j: [] for j in range(len(parents))}
    for j, parent in enumerate(parents):
        if parent >= 0:
            children[parent].append(j)
    return children


def hierarchy_order(parents: tuple[int, ...]) -> list[int]:
    """The joints in the order the HIERARCHY writes them: depth first from the root, children in index order."""
    children, order, stack = _children(parents), [], [0]
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children[j]))
    return order


def _hierarchy_lines(rig: VideoRig) -> list[str]:
    offsets = rig.rest_offsets()
    offsets[0] = 0.0
    children = _children(rig.parents)
    lines: list[str] = ["HIERARCHY"]

    def joint(j: int, depth: int) -> None:
        pad = "\t" * depth
        keyword = "ROOT" if rig.parents[j] < 0 else "JOINT"
        channels = ROOT_CHANNELS if rig.parents[j] < 0 else JOINT_CHANNELS
        lines.extend([f"{pad}{keyword} {rig.joint_names[j]}", f"{pad}{{",
                      f"{pad}\tOFFSET {' '.join(f'{v:.6f}' for v in offsets[j])}",
                      f"{pad}\tCHANNELS {len(channels)} {' '.join(channels)}"])
        for child in children[j]:
            joint(child, depth + 1)
        if not children[j]:
            end = offsets[j] * END_SITE_FRACTION
            lines.extend([f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET {' '.join(f'{v:.6f}' for v in end)}",
                          f"{pad}\t}}"])
        lines.append(f"{pad}}}")

    joint(0, 0)
    return lines


def motion_values(rig: VideoRig) -> np.ndarray:
    """(T, 6 + 3 * 54) float64: per frame the root position (m) then every joint's Euler angles (degrees), in the
    hierarchy's channel order (`hierarchy_order`)."""
    from scipy.spatial.transform import Rotation

    ordered = rig.local_rotmats[:, hierarchy_order(rig.parents)]
    t, j = ordered.shape[:2]
    eulers = Rotation.from_matrix(ordered.reshape(-1, 3, 3)).as_euler(EULER_SEQUENCE, degrees=True)
    return np.concatenate([rig.root_positions, eulers.reshape(t, j * 3)], axis=1)


def bvh_text(rig: VideoRig) -> str:
    """The whole BVH file of one video."""
    frame_time = 1.0 / rig.frame_rate_fps if rig.frame_rate_fps > 0 else 0.0
    motion = io.StringIO()
    np.savetxt(motion, motion_values(rig), fmt="%.6f")
    header = _hierarchy_lines(rig) + ["MOTION", f"Frames: {rig.frames}", f"Frame Time: {frame_time:.9f}"]
    return "\n".join(header) + "\n" + motion.getvalue()


def write_video_bvh(path: Path, rig: VideoRig) -> Path:
    """Write one video's .bvh to `path` (folders made); returns `path`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(bvh_text(rig))
    return path


@dataclass(frozen=True)
class BvhFile:
    """A parsed BVH file: joint names, parents (-1 for the root), offsets (J, 3), channels per joint, the frame
    time (s) and the motion (T, channels) as written."""

    names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    frame_time_s: float
    motion: np.ndarray


_TOKEN = re.compile(r"\S+")


def read_bvh(path: Path) -> BvhFile:
    """Parse a BVH file (any joint layout); ValueError saying where it is malformed."""
    text = Path(path).read_text()
    head, sep, motion_text = text.partition("MOTION")
    if not sep:
        raise ValueError(f"{path}: no MOTION section; not a BVH file")
    tokens = _TOKEN.findall(head)
    names, parents, offsets, channels, stack = [], [], [], [], []
    i, in_end_site = 0, False
    while i < len(tokens):
        token = tokens[i]
        if token in ("ROOT", "JOINT"):
            names.append(tokens[i + 1])
            parents.append(stack[-1] if stack else -1)
            i += 2
        elif token == "End":
            in_end_site, i = True, i + 2
        elif token == "{":
            stack.append(-2 if in_end_site else len(names) - 1)
            i += 1
        elif token == "}":
            stack.pop()
            in_end_site, i = False, i + 1
        elif token == "OFFSET":
            if stack and stack[-1] != -2:
                offsets.append([float(v) for v in tokens[i + 1:i + 4]])
            i += 4
        elif token == "CHANNELS":
            n = int(tokens[i + 1])
            channels.append(tuple(tokens[i + 2:i + 2 + n]))
            i += 2 + n
        else:
            i += 1
    frames = re.search(r"Frames:\s*(\d+)", motion_text)
    frame_time = re.search(r"Frame Time:\s*([0-9.eE+-]+)", motion_text)
    if not names or frames is None or frame_time is None or len(offsets) != len(names):
        raise ValueError(f"{path}: malformed BVH (joints {len(names)}, offsets {len(offsets)}, 'Frames:' and "
                         f"'Frame Time:' lines {'found' if frames and frame_time else 'missing'})")
    body = motion_text[frame_time.end():].strip()
    values = np.array(body.split(), dtype=np.float64) if body else np.zeros(0)
    width = sum(len(c) for c in channels)
    if width == 0 or values.size != int(frames[1]) * width:
        raise ValueError(f"{path}: {values.size} motion values, expected Frames {frames[1]} x {width} channels")
    return BvhFile(tuple(names), tuple(parents), np.array(offsets), tuple(channels), float(frame_time[1]),
                   values.reshape(int(frames[1]), width))
