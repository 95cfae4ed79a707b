"""Check a release bundle end to end: `verify_bundle(path) -> list of problems` (empty: the bundle is good).

What is checked (every problem is collected; nothing stops at the first one):
1. SHA256SUMS exists, every file it lists exists with that sha256, and no file is missing from it.
2. The fixed files are there: manifest.parquet, provenance.json (valid JSON), README.md, the quality table.
3. manifest.parquet has the bundle-manifest schema and unique video ids.
4. Every data/*.parquet file is readable, has the release schema, its name fits `<split>-IIIII-of-NNNNN` with
   every index of the split present; rows of a video are contiguous and strictly increasing in frame_index (so
   every frame appears exactly once); a video lies in one file only, the file the manifest names, with the
   manifest's row count and first/last frame.
5. quality/video_quality.parquet has its schema and one row per manifest video with the same frame count.
6. Every mcap/*.mcap file is readable with valid CRCs; its `video` records name the videos the manifest puts in
   it; per video, each channel (scene, transforms, parameters) has exactly one message per parquet row; and the
   parameter messages carry exactly the parquet rows' frame indices and SMPL-X values (compared by digest).
7. npz files (when exported) load and have one pose row per frame.
8. pose files (when exported) parse (operators/backends/pose_file.py's reader), have the documented components
   (workflow.release.pose_export.COMPONENTS) and point formats, and one frame per manifest row.
9. Rerun recordings (when exported) load with the SDK's reader, carry the video id as recording id, and have one
   row per manifest frame (the same first and last frame_index) on their per-frame entities. Without rerun-sdk
   installed this check is reported as a problem (with the pip command), never skipped silently.
10. glTF files (when exported) are glTF 2.0 binaries with one skin over the 55 SMPL-X joints (named as SMPL-X
   names them) and one animation with one keyframe per manifest frame; BVH files (when exported) parse, name the
   55 SMPL-X joints and hold one motion line per manifest frame; FBX files (when exported) are FBX binaries (their
   content needs Blender to read: tests/workflow/test_blender_import.py re-imports them).

Memory: one data file at a time, MCAP files are streamed; plus a 32-byte digest per video.
"""
from __future__ import annotations

import hashlib
import json
import logging
import re
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tamaththul3d.schemas import release as release_schema
from tamaththul3d.schemas import video_quality as quality_schema
from tamaththul3d.schemas._fields import HAND_SOURCES
from tamaththul3d.workflow.release import mcap_writer
from tamaththul3d.workflow.release.export import (
    BUNDLE_MANIFEST_SCHEMA,
    CARD_NAME,
    MANIFEST_NAME,
    PROVENANCE_NAME,
    QUALITY_PATH,
    SUMS_NAME,
    sha256_file,  # one checksum routine for writing and checking
    parse_file_name,
)
from tamaththul3d.workflow.release.quality import video_runs as _video_runs

from tamaththul3d import schemas

log = logging.getLogger(__name__)

#: Manifest columns added after the first bundles were released: an older bundle lacks them.
ADDED_MANIFEST_COLUMNS = ("pose_file", "pose3d_file", "rrd_file", "glb_file", "bvh_file", "fbx_file")
#: The first bytes of a binary FBX file.
FBX_MAGIC = b"Kaydara FBX Binary  \x00"
_SUM_LINE = re.compile(r"^(?P<digest>[0-9a-f]{64}) [ *](?P<path>.+)$")


def _source_codes(values: Any) -> np.ndarray:
    """Hand sources (T,) strings -> (T,) int8 index in HAND_SOURCES (-1: not a declared value)."""
    lookup = {v: i for i, v in enumerate(HAND_SOURCES)}
    return np.array([lookup.get(v, -1) for v in values], dtype=np.int8)


def row_bytes(frame_index: np.ndarray, params: dict[str, np.ndarray],
              hand_sources: dict[str, Any] | None = None) -> bytes:
    """The bytes a video's rows are digested over: per row, frame_index (int32), the SMPL-X parameters
    (float32, PARAM_FIELDS order), then the hand sources (int8 index in HAND_SOURCES, SOURCE_FIELDS order) when
    given, rows in order. frame_index (T,), params name -> (T, n) or (T, ...), hand_sources name -> (T,) strings.

    The parquet rows and the MCAP parameter messages of a video must give the same sha256 of these bytes:
    protobuf floats are float32 like the parquet values, so equality is exact.
    """
    frame_index = np.ascontiguousarray(frame_index, dtype=np.int32).reshape(-1, 1)
    t = len(frame_index)
    parts = [frame_index.view(np.uint8)] + [
        np.ascontiguousarray(params[name], dtype=np.float32).reshape(t, size).view(np.uint8)
        for name, size in mcap_writer.PARAM_FIELDS]
    if hand_sources is not None:
        parts += [_source_codes(hand_sources[name]).reshape(t, 1).view(np.uint8)
                  for name in mcap_writer.SOURCE_FIELDS]
    return np.hstack(parts).tobytes()


def message_bytes(message: Any) -> bytes:
    """`row_bytes` of one SmplxParameters message (one row)."""
    values = np.concatenate([np.asarray(getattr(message, name), np.float32) for name, _ in mcap_writer.PARAM_FIELDS])
    sources = _source_codes([getattr(message, name) for name in mcap_writer.SOURCE_FIELDS])
    return np.int32(message.frame_index).tobytes() + values.tobytes() + sources.tobytes()


def _check_checksums(root: Path, problems: list[str]) -> None:
    sums = root / SUMS_NAME
    if not sums.is_file():
        problems.append(f"{SUMS_NAME} is missing: the bundle is incomplete (the export writes it last) or was "
                        "copied partially; re-export or copy it again")
        return
    listed = {}
    for n, line in enumerate(sums.read_text().splitlines(), 1):
        if not line.strip():
            continue
        m = _SUM_LINE.match(line)
        if not m:
            problems.append(f"{SUMS_NAME} line {n} is malformed: {line[:80]!r}")
            continue
        listed[m["path"]] = m["digest"]
    present = {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file() and p.name != SUMS_NAME}
    for rel, digest in sorted(listed.items()):
        path = root / rel
        if not path.is_file():
            problems.append(f"{rel}: listed in {SUMS_NAME} but missing")
        elif sha256_file(path) != digest:
            problems.append(f"{rel}: sha256 mismatch (corrupted, truncated or modified after export)")
    for rel in sorted(present - set(listed)):
        problems.append(f"{rel}: present but not listed in {SUMS_NAME} (added after export?)")


def _read_parquet(path: Path, what: str, problems: list[str]) -> pa.Table | None:
    try:
        return pq.read_table(path)
    except FileNotFoundError:
        problems.append(f"{what}: missing")
    except (pa.ArrowException, OSError) as error:
        problems.append(f"{what}: not a readable parquet file ({error})")
    return None


def _numbered_files(root: Path, folder: str, ext: str, problems: list[str]) -> list[Path]:
    """The `<split>-IIIII-of-NNNNN.<ext>` files of `folder`, after checking every split's numbering."""
    files = sorted((root / folder).glob(f"*.{ext}")) if (root / folder).is_dir() else []
    by_split: dict[str, list[tuple[int, int]]] = defaultdict(list)
    good = []
    for path in files:
        parsed = parse_file_name(path.name)
        if parsed is None or parsed["ext"] != ext:
            problems.append(f"{folder}/{path.name}: name does not follow <split>-IIIII-of-NNNNN.{ext}")
            continue
        by_split[parsed["split"]].append((parsed["index"], parsed["count"]))
        good.append(path)
    for split, entries in sorted(by_split.items()):
        counts = {c for _, c in entries}
        indices = sorted(i for i, _ in entries)
        if len(counts) != 1 or indices != list(range(next(iter(counts)))):
            problems.append(f"{folder}/{split}-*.{ext}: files {indices} of counts {sorted(counts)} do not make a "
                            "complete numbered set (a file is missing or misnamed)")
    return good


def verify_bundle(bundle: str | Path) -> list[str]:
    """Every problem found in the bundle at `bundle` (a local folder, or a URI such as s3://bucket/b1, read into a
    temporary copy first), as one sentence each; [] if none."""
    from .remote import RemoteBundleError, is_remote, readable_bundle
    if is_remote(bundle):
        try:
            with readable_bundle(bundle) as local:
                return verify_bundle(local)
        except RemoteBundleError as error:
            return [str(error)]
    root = Path(bundle)
    if not root.is_dir():
        return [f"{root} is not a folder; pass the bundle folder written by `tamaththul3d export`"]
    problems: list[str] = []
    _check_checksums(root, problems)

    for name in (PROVENANCE_NAME, CARD_NAME):
        if not (root / name).is_file():
            problems.append(f"{name}: missing")
    if (root / PROVENANCE_NAME).is_file():
        try:
            json.loads((root / PROVENANCE_NAME).read_text())
        except ValueError as error:
            problems.append(f"{PROVENANCE_NAME}: not valid JSON ({error})")

    manifest = _read_parquet(root / MANIFEST_NAME, MANIFEST_NAME, problems)
    if manifest is None:
        problems.append("without manifest.parquet the rows cannot be checked against the videos; re-export")
        return problems
    for name in ADDED_MANIFEST_COLUMNS:
        if name not in manifest.schema.names:  # a bundle exported before that format existed: none of those files
            field = BUNDLE_MANIFEST_SCHEMA.field(name)
            manifest = manifest.append_column(field, pa.nulls(manifest.num_rows, field.type))
    if set(manifest.schema.names) == set(BUNDLE_MANIFEST_SCHEMA.names):
        manifest = manifest.select(BUNDLE_MANIFEST_SCHEMA.names)  # the added columns in their declared place
    if manifest.schema.names != BUNDLE_MANIFEST_SCHEMA.names or not all(
            a.type.equals(b.type) for a, b in zip(manifest.schema, BUNDLE_MANIFEST_SCHEMA)):
        problems.append(f"{MANIFEST_NAME}: schema {manifest.schema.names} is not the bundle manifest schema "
                        f"{BUNDLE_MANIFEST_SCHEMA.names}")
        return problems
    videos = {r["video_id"]: r for r in manifest.to_pylist()}
    if len(videos) != manifest.num_rows:
        problems.append(f"{MANIFEST_NAME}: video ids are not unique ({manifest.num_rows} rows, {len(videos)} ids)")

    digests = _check_data_files(root, videos, problems)
    _check_quality(root, videos, problems)
    if any(v["mcap_file"] for v in videos.values()):
        _check_mcap_files(root, videos, digests, problems)
    _check_npz(root, videos, problems)
    _check_pose(root, videos, problems)
    _check_rrd(root, videos, problems)
    _check_animation_files(root, videos, problems)
    return problems


def _check_data_files(root: Path, videos: dict[str, dict[str, Any]], problems: list[str]) -> dict[str, str]:
    """Check data/*.parquet against the manifest; return {video_id: sha256 of row_bytes} of the videos seen."""
    seen: dict[str, str] = {}  # video -> file it was found in
    digests: dict[str, str] = {}
    files = _numbered_files(root, "data", "parquet", problems)
    if not files:
        problems.append("data/: no parquet file")
    for path in files:
        rel = path.relative_to(root).as_posix()
        table = _read_parquet(path, rel, problems)
        if table is None:
            continue
        try:
            table = schemas.validate(table, release_schema.NAME)
        except schemas.SchemaError as error:
            problems.append(f"{rel}: {error}")
            continue
        for video_id, start, count in _video_runs(table):
            if video_id in seen:
                problems.append(f"{rel}: video {video_id!r} also appears in {seen[video_id]} (a video must lie in "
                                "one file)")
                continue
            seen[video_id] = rel
            row = videos.get(video_id)
            if row is None:
                problems.append(f"{rel}: video {video_id!r} is not in {MANIFEST_NAME}")
                continue
            rows = table.slice(start, count)
            frames = rows.column("frame_index").to_numpy()
            if row["data_file"] != rel:
                problems.append(f"{rel}: video {video_id!r} is here but {MANIFEST_NAME} says {row['data_file']}")
            if count != row["frames"] or frames[0] != row["first_frame_index"] or frames[-1] != row["last_frame_index"]:
                problems.append(f"{rel}: video {video_id!r} has {count} rows (frames {frames[0]}..{frames[-1]}), "
                                f"{MANIFEST_NAME} says {row['frames']} ({row['first_frame_index']}.."
                                f"{row['last_frame_index']})")
            params = {name: schemas.column_to_numpy(rows, name, np.float32) for name, _ in mcap_writer.PARAM_FIELDS}
            sources = {name: rows.column(name).to_pylist() for name in mcap_writer.SOURCE_FIELDS}
            for name, values in sources.items():
                unknown = sorted(set(values) - set(HAND_SOURCES))
                if unknown:
                    problems.append(f"{rel}: video {video_id!r} has {name} values {unknown}, not one of "
                                    f"{HAND_SOURCES}")
            digests[video_id] = hashlib.sha256(row_bytes(frames, params, sources)).hexdigest()
        del table
    for video_id in sorted(set(videos) - set(seen)):
        problems.append(f"video {video_id!r}: in {MANIFEST_NAME} but has no rows in data/")
    return digests


def _check_quality(root: Path, videos: dict[str, dict[str, Any]], problems: list[str]) -> None:
    quality = _read_parquet(root / QUALITY_PATH, QUALITY_PATH, problems)
    if quality is None:
        return
    try:
        quality = schemas.validate(quality, quality_schema.NAME)
    except schemas.SchemaError as error:
        problems.append(f"{QUALITY_PATH}: {error}")
        return
    frames = dict(zip(quality.column("video_id").to_pylist(), quality.column("frames").to_pylist()))
    if len(frames) != quality.num_rows or set(frames) != set(videos):
        problems.append(f"{QUALITY_PATH}: its videos differ from {MANIFEST_NAME} "
                        f"({len(frames)} distinct of {quality.num_rows} rows, {len(videos)} in the manifest)")
    for video_id, n in frames.items():
        if video_id in videos and n != videos[video_id]["frames"]:
            problems.append(f"{QUALITY_PATH}: video {video_id!r} has frames={n}, the manifest {videos[video_id]['frames']}")


def _check_mcap_files(root: Path, videos: dict[str, dict[str, Any]], digests: dict[str, str],
                      problems: list[str]) -> None:
    from mcap.reader import make_reader

    expected_files = defaultdict(set)
    for video_id, row in videos.items():
        if row["mcap_file"]:
            expected_files[row["mcap_file"]].add(video_id)
    files = _numbered_files(root, "mcap", "mcap", problems)
    for rel in sorted(set(expected_files) - {p.relative_to(root).as_posix() for p in files}):
        problems.append(f"{rel}: named in {MANIFEST_NAME} but missing")
    for path in files:
        rel = path.relative_to(root).as_posix()
        try:
            with open(path, "rb") as f:
                records, _provenance = mcap_writer.read_video_index(f)
                ranges = {r["video_id"]: (int(r["log_time_start_ns"]), int(r["log_time_end_ns"])) for r in records}
                counts: dict[tuple[str, str], int] = defaultdict(int)
                starts = sorted((lo, hi, v) for v, (lo, hi) in ranges.items())
                lows = np.array([s[0] for s in starts], dtype=np.int64)
                hashers: dict[str, Any] = defaultdict(hashlib.sha256)
                f.seek(0)
                reader = make_reader(f, validate_crcs=True)
                for _schema, channel, message in reader.iter_messages(log_time_order=True):
                    k = int(np.searchsorted(lows, message.log_time, side="right")) - 1
                    video_id = starts[k][2] if k >= 0 and message.log_time <= starts[k][1] else "<none>"
                    counts[(video_id, channel.topic)] += 1
                    if channel.topic == mcap_writer.PARAMS_TOPIC:
                        msg = mcap_writer.SmplxParameters.FromString(message.data)
                        if msg.video_id != video_id:
                            problems.append(f"{rel}: a parameter message of video {msg.video_id!r} lies in the "
                                            f"log-time range of {video_id!r}")
                        hashers[msg.video_id].update(message_bytes(msg))
        except Exception as error:  # noqa: BLE001 - any decoding failure means the file is damaged
            problems.append(f"{rel}: not a readable MCAP file ({type(error).__name__}: {error})")
            continue
        expected = expected_files.get(rel, set())
        if set(ranges) != expected:
            problems.append(f"{rel}: holds videos {sorted(ranges)[:5]}, {MANIFEST_NAME} puts {sorted(expected)[:5]} "
                            "in it")
        if counts.get(("<none>", mcap_writer.PARAMS_TOPIC)) or any(v == "<none>" for v, _ in counts):
            problems.append(f"{rel}: messages outside every video's log-time range")
        for video_id in sorted(expected & set(ranges)):
            want = videos[video_id]["frames"]
            for topic in mcap_writer.TOPICS:
                got = counts.get((video_id, topic), 0)
                if got != want:
                    problems.append(f"{rel}: video {video_id!r} has {got} messages on {topic}, expected {want} "
                                    "(one per parquet row)")
            if video_id in digests and hashers[video_id].hexdigest() != digests[video_id]:
                problems.append(f"{rel}: video {video_id!r}: the SMPL-X parameter messages differ from the "
                                "parquet rows (frame indices or values)")


def _check_npz(root: Path, videos: dict[str, dict[str, Any]], problems: list[str]) -> None:
    for video_id, row in sorted(videos.items()):
        rel = row["npz_file"]
        if not rel:
            continue
        try:
            with np.load(root / rel, allow_pickle=False) as npz:
                poses, frame_index = npz["poses"], npz["frame_index"]
        except FileNotFoundError:
            problems.append(f"{rel}: missing (video {video_id!r})")
            continue
        except Exception as error:  # noqa: BLE001 - zip/npy decoding errors of a damaged file
            problems.append(f"{rel}: not a readable npz file ({type(error).__name__}: {error})")
            continue
        if poses.shape != (row["frames"], 165) or len(frame_index) != row["frames"]:
            problems.append(f"{rel}: poses {poses.shape}, {len(frame_index)} frame indices; expected "
                            f"({row['frames']}, 165)")


def _check_pose(root: Path, videos: dict[str, dict[str, Any]], problems: list[str]) -> None:
    from tamaththul3d.operators.backends.pose_file import PoseFileError, read_pose_file
    from tamaththul3d.workflow.release import pose_export

    want = [(c.name, c.points) for c in pose_export.COMPONENTS]
    for video_id, row in sorted(videos.items()):
        for key, point_format in (("pose_file", "XYC"), ("pose3d_file", "XYZC")):
            rel = row.get(key)
            if not rel:
                continue
            try:
                pose = read_pose_file(root / rel)
            except PoseFileError as error:
                problems.append(f"{rel}: {error}")
                continue
            got = [(c.name, list(c.points)) for c in pose.components.values()]
            formats = {c.point_format for c in pose.components.values()}
            if got != want or formats != {point_format}:
                problems.append(f"{rel}: components {[n for n, _ in got]} with point formats {sorted(formats)}, "
                                f"expected {[n for n, _ in want]} ({point_format}), see workflow/release/pose_export.py")
            if pose.frame_count != row["frames"] or pose.people != 1:
                problems.append(f"{rel}: {pose.frame_count} frames of {pose.people} people, the manifest says "
                                f"{row['frames']} frames of video {video_id!r} (one person)")


def _check_rrd(root: Path, videos: dict[str, dict[str, Any]], problems: list[str]) -> None:
    listed = {v: r["rrd_file"] for v, r in sorted(videos.items()) if r.get("rrd_file")}
    if not listed:
        return
    from tamaththul3d.workflow.release import rrd_writer

    try:
        rrd_writer.import_rerun()
    except rrd_writer.RrdUnavailableError:
        problems.append(f"{len(listed)} Rerun recording(s) cannot be checked: rerun-sdk is not installed; install "
                        f"it with: {rrd_writer.INSTALL_HINT}")
        return
    for video_id, rel in listed.items():
        if not (root / rel).is_file():
            problems.append(f"{rel}: missing (video {video_id!r})")
            continue
        row = videos[video_id]
        for problem in rrd_writer.check_recording(root / rel, video_id, frames=row["frames"],
                                                  first=row["first_frame_index"], last=row["last_frame_index"]):
            problems.append(problem.replace(str(root / rel), rel))


def _glb_problems(path: Path, frames: int) -> list[str]:
    from tamaththul3d.kinematics.skeleton import SMPLX_JOINT_NAMES
    from tamaththul3d.workflow.release.glb_writer import read_glb

    document, _binary = read_glb(path)
    problems = []
    skins, animations = document.get("skins", []), document.get("animations", [])
    names = [document["nodes"][j].get("name") for j in skins[0]["joints"]] if len(skins) == 1 else []
    if tuple(names) != SMPLX_JOINT_NAMES:
        problems.append(f"{len(skins)} skin(s), joints {names[:3]}...; expected one skin over the 55 SMPL-X joints")
    if len(animations) != 1:
        problems.append(f"{len(animations)} animations, expected 1")
    else:
        inputs = {s["input"] for s in animations[0]["samplers"]}
        counts = sorted({document["accessors"][i]["count"] for i in inputs})
        if counts != [frames]:
            problems.append(f"animation keyframes {counts}, the manifest says {frames} frames")
    return problems


def _check_animation_files(root: Path, videos: dict[str, dict[str, Any]], problems: list[str]) -> None:
    from tamaththul3d.kinematics.skeleton import SMPLX_JOINT_NAMES
    from tamaththul3d.workflow.release.bvh_writer import read_bvh

    for video_id, row in sorted(videos.items()):
        for key in ("glb_file", "bvh_file", "fbx_file"):
            rel = row.get(key)
            if not rel:
                continue
            if not (root / rel).is_file():
                problems.append(f"{rel}: missing (video {video_id!r})")
                continue
            try:
                if key == "glb_file":
                    found = _glb_problems(root / rel, row["frames"])
                elif key == "fbx_file":
                    with open(root / rel, "rb") as f:
                        found = [] if f.read(len(FBX_MAGIC)) == FBX_MAGIC else ["not an FBX binary file"]
                else:
                    bvh = read_bvh(root / rel)
                    found = [] if sorted(bvh.names) == sorted(SMPLX_JOINT_NAMES) else [
                        f"joints {bvh.names[:3]}..., expected the 55 SMPL-X joints"]
                    if len(bvh.motion) != row["frames"]:
                        found.append(f"{len(bvh.motion)} motion frames, the manifest says {row['frames']}")
            except (ValueError, KeyError, IndexError) as error:
                found = [f"unreadable ({type(error).__name__}: {error})"]
            problems.extend(f"{rel}: {p} (video {video_id!r})" for p in found)
