"""Release bundles: pack a finished run into files other researchers can load, check and view.

`export_bundle(run_dir, out)` writes into the local folder `out` (the run directory may be anywhere pyarrow.fs
reaches, e.g. s3://):

    data/<split>-00000-of-000NN.parquet    the release table (schemas.release, zstd); rows of a video contiguous and
                                           in frame order; a video never spans files; at most
                                           [export].rows_per_shard rows per file unless one video is longer
    mcap/<split>-00000-of-000NN.mcap       [export].videos_per_mcap videos per file (workflow.mcap_writer)
    npz/<split>/<video>.npz                with formats including "npz" (AMASS / Motion-X-like keys)
    pose/<split>/<video>.pose, .3d.pose    with "pose": the avatar's 2D (projected) and 3D joints in pose-format's
                                           layout (workflow.release.pose_export)
    rrd/<split>/<video>.rrd                with "rrd": one Rerun recording per video (workflow.release.rrd_writer;
                                           needs rerun-sdk, the `viz` extra)
    glb/<split>/<video>.glb                with "glb": the skinned SMPL-X avatar, animated on the video's timestamps
                                           (workflow.release.glb_writer)
    bvh/<split>/<video>.bvh                with "bvh": its skeleton and joint rotations (workflow.release.bvh_writer)
    fbx/<split>/<video>.fbx                with "fbx": the glTF avatar through Blender's FBX exporter (needs bpy in a
                                           Python of its own, workflow.release.fbx_writer)
    quality/video_quality.parquet          per-video quality figures (schemas.video_quality)
    manifest.parquet                       one row per exported video: split, signer, sentence, frames, its files
    provenance.json                        run.json's config hash, code version, estimators, body model; the export's
                                           own settings; the videos that failed or never finished
    README.md                              the dataset card (workflow.dataset_card)
    SHA256SUMS                             sha256 of every other file (`sha256sum -c` format); written LAST: a
                                           bundle without it is incomplete

Only videos whose ledger state is `done` are exported. The export STREAMS: it reads one shard's `smooth` stage at
a time, appends its videos to the open parquet/MCAP files of their split and drops it, so memory is bounded by one
shard plus one parquet row group, whatever the corpus size. Files are written under hidden temporary names and
renamed to their `-of-NN` names at the end, when the number of files per split is known.
"""
from __future__ import annotations

import datetime as dt
import hashlib
import json
import logging
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Mapping, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from tamaththul3d.schemas import release as release_schema
from tamaththul3d.schemas import video_quality as quality_schema
from tamaththul3d.schemas._fields import scalar

from tamaththul3d import schemas

from tamaththul3d.workflow import code_version

from tamaththul3d.workflow.release import dataset_card

from tamaththul3d.workflow.release import mcap_writer
from tamaththul3d.workflow.release.formats import DEFAULT_FORMATS, FORMATS  # noqa: F401 (public names here too)
from tamaththul3d.workflow.release.npz import face_npz_arrays, npz_arrays
from tamaththul3d.workflow.release.quality import evidence_tables, video_image_agreement, video_quality_row
from tamaththul3d.workflow.release.quality import video_runs as _video_runs
from tamaththul3d.workflow.config import Config, ConfigError, from_dict

if TYPE_CHECKING:
    from tamaththul3d.kinematics.body_model import BodyModelConfig

log = logging.getLogger(__name__)

SUMS_NAME = "SHA256SUMS"
MANIFEST_NAME = "manifest.parquet"
PROVENANCE_NAME = "provenance.json"
CARD_NAME = "README.md"
QUALITY_PATH = "quality/video_quality.parquet"
#: The stage table a release is made of (the pipeline's final table).
FINAL_TABLE = "smoothed"
#: Split name of every row when no split column is given (the Hugging Face default split).
DEFAULT_SPLIT = "train"
#: Split name of rows whose split column is null.
UNASSIGNED_SPLIT = "unassigned"
#: Rows per parquet row group: large enough for fast scans, small enough to bound the writer's memory.
ROW_GROUP_ROWS = 65_536
_FILE_NAME = re.compile(r"^(?P<split>\w+)-(?P<index>\d{5})-of-(?P<count>\d{5})\.(?P<ext>parquet|mcap)$")

BUNDLE_MANIFEST_SCHEMA = schemas.declare("bundle_manifest", [
    scalar("video_id", pa.string(), doc="video identifier from the run's manifest"),
    scalar("split", pa.string(), doc="split (file name prefix) the video's rows are in"),
    scalar("signer", pa.string(), nullable=True, doc="signer id from the manifest"),
    scalar("sentence", pa.string(), nullable=True, doc="sentence id or text from the manifest"),
    scalar("frames", pa.int32(), unit="frame", doc="rows of the video in the release table"),
    scalar("first_frame_index", pa.int32(), unit="frame", doc="frame_index of its first row"),
    scalar("last_frame_index", pa.int32(), unit="frame", doc="frame_index of its last row"),
    scalar("data_file", pa.string(), doc="bundle-relative parquet file holding all its rows"),
    scalar("mcap_file", pa.string(), nullable=True, doc="bundle-relative MCAP file holding its messages"),
    scalar("npz_file", pa.string(), nullable=True, doc="bundle-relative npz file (with --format npz)"),
    scalar("pose_file", pa.string(), nullable=True,
           doc="bundle-relative pose-format file of the projected 2D joints (with --format pose)"),
    scalar("pose3d_file", pa.string(), nullable=True,
           doc="bundle-relative pose-format file of the 3D joints, camera frame, metres (with --format pose)"),
    scalar("rrd_file", pa.string(), nullable=True, doc="bundle-relative Rerun recording (with --format rrd)"),
    scalar("glb_file", pa.string(), nullable=True,
           doc="bundle-relative binary glTF 2.0 file: the skinned, animated avatar (with --format glb)"),
    scalar("bvh_file", pa.string(), nullable=True,
           doc="bundle-relative BVH motion file: the skeleton and its joint rotations (with --format bvh)"),
    scalar("fbx_file", pa.string(), nullable=True,
           doc="bundle-relative FBX file of the avatar, written by Blender (with --format fbx)"),
])


class ExportError(RuntimeError):
    """The run cannot be exported as asked (unfinished stages, inconsistent rows, a non-empty output folder)."""


@dataclass
class ExportSummary:
    """What an export wrote. `files`: bundle-relative path -> bytes; `failed`: video ids not exported."""

    out: "Path | str"  # the local folder, or the URI the bundle was uploaded to
    videos: int
    rows: int
    seconds: float
    files: dict[str, int] = field(default_factory=dict)
    failed: list[str] = field(default_factory=list)

    @property
    def total_bytes(self) -> int:
        return sum(self.files.values())

    @property
    def rows_per_s(self) -> float:
        return self.rows / self.seconds if self.seconds > 0 else float("inf")


# ---- forward kinematics of table rows -------------------------------------------------------------------------

def _numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    return np.asarray(value)


def smplx_parameters(table: pa.Table, dtype: type = np.float32) -> dict[str, np.ndarray]:
    """The SMPL-X parameter columns of a smoothed/release table as flat (T, n) arrays, in the `smplx` layout.

    The arrays are writable copies (zero-copy Arrow views are read-only, which torch.from_numpy warns about)."""
    out = {}
    for name, _ in mcap_writer.PARAM_FIELDS:
        values = schemas.column_to_numpy(table, name, dtype).reshape(table.num_rows, -1)
        out[name] = values if values.flags.writeable else values.copy()
    return out


def forward_joints(model: Any, params: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Joints and global rotations of every row with the project's own forward kinematics.

    model: a `kinematics.body_model.BodyModel`; params: `smplx_parameters(table)` (hands mean-relative).
    Returns (joints (T, 55, 3) float64 metres, camera frame, transl applied; glob_rotmats (T, 55, 3, 3) float64).
    """
    import torch

    p = {k: torch.as_tensor(np.asarray(v, dtype=np.float64)) for k, v in params.items()}
    rel_rotmats = model.full_pose_rotmats(p["global_orient"], p["body_pose"], p["jaw_pose"], p["left_hand_pose"],
                                          p["right_hand_pose"])
    rest_joints = model.rest_joints(p["betas"], p["expression"])  # smplx shapes joints with the expression too
    glob_rotmats, joints = model.joints_forward(rel_rotmats, rest_joints, p["transl"])
    return _numpy(joints).astype(np.float64), _numpy(glob_rotmats).astype(np.float64)


# The quality figures live in workflow/release/quality.py, the npz arrays in workflow/release/npz.py.

def face_motion_columns(video: pa.Table) -> dict[str, Any]:
    """The `/signer/face` channel's values of one video (see workflow/mcap_writer.py)."""
    return {**face_npz_arrays(video), "face_score": video.column("face_score").to_numpy().astype(np.float32)}


def safe_file_stem(video_id: str) -> str:
    """A file name for `video_id`: itself when it is plain, else a cleaned name plus a short hash (unique)."""
    clean = re.sub(r"[^A-Za-z0-9._-]", "_", video_id).strip(".") or "video"
    if clean == video_id:
        return clean
    return f"{clean[:80]}-{hashlib.sha1(video_id.encode()).hexdigest()[:8]}"


def split_name(value: str | None) -> str:
    """The file-name form of a split value (word characters only; null -> UNASSIGNED_SPLIT)."""
    if value is None:
        return UNASSIGNED_SPLIT
    clean = re.sub(r"\W", "_", str(value)).strip("_")
    return clean or UNASSIGNED_SPLIT


# ---- streaming writers -----------------------------------------------------------------------------------------

class _SplitFiles:
    """The files of one split being written: a parquet file and an MCAP file open at a time, rotated by size."""

    def __init__(self, out: Path, split: str, schema: pa.Schema, rows_per_file: int, videos_per_mcap: int,
                 mcap_provenance: Mapping[str, Any] | None):
        self.out, self.split, self.schema = out, split, schema
        self.rows_per_file, self.videos_per_mcap = rows_per_file, videos_per_mcap
        self.mcap_provenance = mcap_provenance
        self.parquet_parts: list[Path] = []
        self.mcap_parts: list[Path] = []
        self._pq: pq.ParquetWriter | None = None
        self._pq_rows = 0
        self._buffer: list[pa.Table] = []
        self._buffer_rows = 0
        self._mcap_stream = None
        self._mcap: mcap_writer.BundleMcapWriter | None = None
        self._mcap_videos = 0

    def _part(self, kind: str, index: int) -> Path:
        folder = "data" if kind == "parquet" else kind
        return self.out / folder / f".{self.split}-{index:05d}.{kind}.partial"

    def discard(self) -> None:
        """Remove the part files (after a failed export), so no half-written file looks like data."""
        self.close()
        for part in self.parquet_parts + self.mcap_parts:
            part.unlink(missing_ok=True)

    def add_rows(self, video: pa.Table) -> int:
        """Append a video's rows; returns the index of the parquet part holding them."""
        if self._pq is not None and self._pq_rows and self._pq_rows + video.num_rows > self.rows_per_file:
            self._close_parquet()
        if self._pq is None:
            path = self._part("parquet", len(self.parquet_parts))
            path.parent.mkdir(parents=True, exist_ok=True)
            self._pq = pq.ParquetWriter(path, self.schema, compression="zstd")
            self.parquet_parts.append(path)
            self._pq_rows = 0
        # A copy, so the buffer never keeps the whole shard table alive through a zero-copy slice of it.
        self._buffer.append(video.take(np.arange(video.num_rows)))
        self._buffer_rows += video.num_rows
        self._pq_rows += video.num_rows
        if self._buffer_rows >= ROW_GROUP_ROWS:
            self._flush()
        return len(self.parquet_parts) - 1

    def add_motion(self, motion: mcap_writer.VideoMotion) -> int:
        if self._mcap is not None and self._mcap_videos >= self.videos_per_mcap:
            self._close_mcap()
        if self._mcap is None:
            path = self._part("mcap", len(self.mcap_parts))
            path.parent.mkdir(parents=True, exist_ok=True)
            self._mcap_stream = open(path, "wb")
            self._mcap = mcap_writer.BundleMcapWriter(self._mcap_stream, self.mcap_provenance or {})
            self.mcap_parts.append(path)
            self._mcap_videos = 0
        self._mcap.write_video(motion)
        self._mcap_videos += 1
        return len(self.mcap_parts) - 1

    def _flush(self) -> None:
        if self._buffer:
            self._pq.write_table(pa.concat_tables(self._buffer), row_group_size=max(self._buffer_rows, 1))
            self._buffer, self._buffer_rows = [], 0

    def _close_parquet(self) -> None:
        if self._pq is not None:
            self._flush()
            self._pq.close()
            self._pq = None

    def _close_mcap(self) -> None:
        if self._mcap is not None:
            self._mcap.finish()
            self._mcap_stream.close()
            self._mcap = self._mcap_stream = None

    def close(self) -> None:
        self._close_parquet()
        self._close_mcap()

    def final_names(self) -> dict[str, dict[int, str]]:
        """part index -> bundle-relative final name, per kind ("parquet", "mcap")."""
        out = {}
        for kind, parts, folder in (("parquet", self.parquet_parts, "data"), ("mcap", self.mcap_parts, "mcap")):
            out[kind] = {i: f"{folder}/{self.split}-{i:05d}-of-{len(parts):05d}.{kind}" for i in range(len(parts))}
        return out


def _run_config(run_info: Mapping[str, Any], fallback: Config) -> Config:
    try:
        return from_dict(run_info.get("config") or {})
    except (ConfigError, TypeError) as error:
        log.warning("run.json's config does not load with this code version (%s); using the given config for the "
                    "body model and thresholds", error)
        return fallback


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def write_checksums(out: Path) -> dict[str, int]:
    """Write SHA256SUMS over every file under `out` (but itself); return {relative path: bytes}."""
    files = sorted(p for p in out.rglob("*") if p.is_file() and p.name != SUMS_NAME)
    sizes, lines = {}, []
    for p in files:
        rel = p.relative_to(out).as_posix()
        lines.append(f"{sha256_file(p)}  {rel}")
        sizes[rel] = p.stat().st_size
    (out / SUMS_NAME).write_text("\n".join(lines) + "\n")
    sizes[SUMS_NAME] = (out / SUMS_NAME).stat().st_size
    return sizes




@dataclass
class _VideoFormats:
    """What the per-video writers of one export need (built once per export by `_video_formats`)."""

    out: Path
    formats: frozenset[str]
    config: Config
    run_config: Config
    body_model: Any
    faces: np.ndarray | None = None          # (F, 3) int64 for the MCAP mesh (export.include_mesh)
    hands_mean: tuple[np.ndarray, np.ndarray] | None = None
    blender_python: Path | None = None       # the Python with bpy, for "fbx"

    @property
    def rrd_mesh(self) -> bool:
        return "rrd" in self.formats and self.config.export.rrd_geometry == "mesh"


def _check_formats(formats: Sequence[str], config: Config) -> None:
    """Refuse an unknown format, or a format whose optional package is missing, before anything is written."""
    unknown = sorted(set(formats) - set(FORMATS))
    if unknown:
        raise ValueError(f"unknown export format(s) {unknown}; choose from {', '.join(FORMATS)}")
    if "rrd" in formats:
        from tamaththul3d.workflow.release import rrd_writer
        rrd_writer.import_rerun()  # fail before writing anything, with the pip command
        if config.export.rrd_geometry not in rrd_writer.GEOMETRIES:
            raise ConfigError(f"[export] rrd_geometry = {config.export.rrd_geometry!r}: choose one of "
                              f"{', '.join(rrd_writer.GEOMETRIES)}")


def _video_files(ctx: _VideoFormats, split: str, video: pa.Table, params: Mapping[str, np.ndarray],
                 joints: np.ndarray, vertices: np.ndarray | None, observed: tuple[Any, Any]) -> dict[str, str | None]:
    """Write the per-video files of the formats asked for (npz, pose, rrd, glb, bvh); returns the manifest's
    file columns (bundle-relative paths, None for a format not exported)."""
    out, formats, video_id = ctx.out, ctx.formats, video.column("video_id")[0].as_py()
    stem = safe_file_stem(video_id)
    files: dict[str, str | None] = {k: None for k in ("npz_file", "pose_file", "pose3d_file", "rrd_file",
                                                      "glb_file", "bvh_file", "fbx_file")}
    if "npz" in formats:
        files["npz_file"] = f"npz/{split}/{stem}.npz"
        (out / files["npz_file"]).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(out / files["npz_file"], **npz_arrays(video, params, *ctx.hands_mean))
    if "pose" in formats:
        from tamaththul3d.workflow.release import pose_export
        p2, p3 = pose_export.write_video_pose_files(out / pose_export.POSE_DIR / split, stem, video, joints,
                                                    camera=ctx.run_config.body.camera)
        files["pose_file"], files["pose3d_file"] = p2.relative_to(out).as_posix(), p3.relative_to(out).as_posix()
    if "rrd" in formats:
        from tamaththul3d.workflow.release import rrd_writer
        files["rrd_file"] = f"{rrd_writer.RRD_DIR}/{split}/{stem}.rrd"
        # The mesh in blocks of frames (unless the MCAP already has it whole): bounded memory.
        mesh = vertices if vertices is not None else (
            lambda a, b, p=params: mesh_vertices(ctx.body_model, {k: v[a:b] for k, v in p.items()}))
        rrd_writer.write_video_rrd(
            out / files["rrd_file"], video, joints, geometry=ctx.config.export.rrd_geometry,
            vertices=mesh if ctx.rrd_mesh else None,
            faces=np.asarray(ctx.body_model.faces) if ctx.rrd_mesh else None,
            observed=rrd_writer.observed_for(video, *observed), camera=ctx.run_config.body.camera)
    if formats & {"glb", "bvh", "fbx"}:
        files.update(_animation_files(ctx, split, stem, video, params))
    return files


def _animation_files(ctx: _VideoFormats, split: str, stem: str, video: pa.Table,
                     params: Mapping[str, np.ndarray]) -> dict[str, str]:
    """Write the glb / bvh / fbx files of one video; returns their manifest columns."""
    from tamaththul3d.workflow.release import bvh_writer, glb_writer
    from tamaththul3d.workflow.release.rig import video_rig
    rig, files = video_rig(ctx.body_model, video, params), {}
    glb_path = ctx.out / glb_writer.GLB_DIR / split / f"{stem}.glb"
    if "glb" in ctx.formats or "fbx" in ctx.formats:
        glb_writer.write_video_glb(glb_path, rig, ctx.body_model)
    if "glb" in ctx.formats:
        files["glb_file"] = glb_path.relative_to(ctx.out).as_posix()
    if "bvh" in ctx.formats:
        files["bvh_file"] = f"{bvh_writer.BVH_DIR}/{split}/{stem}.bvh"
        bvh_writer.write_video_bvh(ctx.out / files["bvh_file"], rig)
    if "fbx" in ctx.formats:
        from tamaththul3d.workflow.release import fbx_writer
        files["fbx_file"] = f"{fbx_writer.FBX_DIR}/{split}/{stem}.fbx"
        fbx_writer.write_video_fbx(ctx.out / files["fbx_file"], glb_path, rig.frame_rate_fps, ctx.blender_python)
        if "glb" not in ctx.formats:
            glb_path.unlink()
            for folder in (glb_path.parent, glb_path.parent.parent):
                if not any(folder.iterdir()):
                    folder.rmdir()
    return files


def _export_provenance(rd: Any, run_info: Mapping[str, Any], config: Config, formats: Sequence[str],
                       split_by: str | None, body_model: Any, failed: list[dict[str, Any]],
                       unfinished: list[str]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(provenance.json's content, the compact part the parquet footers and MCAP records carry)."""
    exported_at = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    provenance = {
        "run": {k: run_info.get(k) for k in ("config_hash", "code_version", "body_model", "estimators", "config",
                                             "created_at")},
        "export": {"exported_at": exported_at, "code_version": code_version(), "formats": sorted(set(formats)),
                   "split_by": split_by, "rows_per_shard": config.export.rows_per_shard,
                   "videos_per_mcap": config.export.videos_per_mcap, "include_mesh": config.export.include_mesh,
                   "body_model": str(getattr(body_model, "identity", "unknown")), "source": rd.uri},
        "failed_videos": failed,
        "unfinished_videos": unfinished,
    }
    file_provenance = {"config_hash": run_info.get("config_hash"), "code_version": run_info.get("code_version"),
                       "body_model": run_info.get("body_model"), "estimators": run_info.get("estimators"),
                       "exported_at": exported_at}
    return provenance, file_provenance


def _ledger_states(rd: Any, manifest: pa.Table) -> tuple[set[str], dict[str, int], list[dict[str, Any]], list[str]]:
    """(done video ids, ledger frames per video, failed videos with their errors, unfinished video ids); raises
    ExportError when no video is done."""
    ledger = rd.ledger()
    states = dict(zip(ledger.column("video_id").to_pylist(), ledger.column("state").to_pylist()))
    ledger_frames = dict(zip(ledger.column("video_id").to_pylist(), ledger.column("frames").to_pylist()))
    failed_rows = ledger.filter(pc.equal(ledger.column("state"), "failed"))
    failed = [dict(video_id=v, error=e, error_kind=k) for v, e, k in zip(
        failed_rows.column("video_id").to_pylist(), failed_rows.column("error").to_pylist(),
        failed_rows.column("error_kind").to_pylist())]
    all_ids = manifest.column("video_id").to_pylist()
    unfinished = [v for v in all_ids if states.get(v) not in ("done", "failed")]
    done = {v for v in all_ids if states.get(v) == "done"}
    if not done:
        raise ExportError(f"run {rd.uri} has no finished video ({len(failed)} failed, {len(unfinished)} unfinished); "
                          "run or resume it first (`tamaththul3d resume`)")
    if unfinished:
        log.warning("%d video(s) of %s are not finished and are left out (resume the run to include them)",
                    len(unfinished), rd.uri)
    return done, ledger_frames, failed, unfinished


def _export_shard(rd: Any, shard: str, ctx: _VideoFormats, done: set[str], ledger_frames: Mapping[str, int],
                  meta: Mapping[str, Mapping[str, Any]], split_by: str | None,
                  open_split: Any) -> Iterator[tuple[dict[str, Any], dict[str, Any]]]:
    """Export the done videos of one shard; yields (manifest row, quality row) per video. open_split(split) gives
    the split's `_SplitFiles`."""
    shard_done = [v for v in rd.videos(shard) if v in done]
    if not shard_done:
        return
    table = schemas.validate(rd.read_stage(FINAL_TABLE, shard), FINAL_TABLE)
    runs = {v: (s, n) for v, s, n in _video_runs(table)}
    # Kinematics once per shard: one batched call instead of one per video.
    shard_params = smplx_parameters(table)
    shard_joints, shard_glob_rotmats = forward_joints(ctx.body_model, shard_params)
    evidence = evidence_tables(rd, shard)
    contacts = _contact_stage(rd, shard)
    observed = _observed_stages(rd, shard) if "rrd" in ctx.formats else (None, None)
    broken_wrist_rad = float(np.deg2rad(ctx.run_config.align.broken_wrist_deg))
    for video_id in shard_done:
        if video_id not in runs:
            raise ExportError(f"video {video_id!r} is done in the ledger but has no rows in "
                              f"stages/{FINAL_TABLE}/{shard}.parquet; the run is inconsistent: resume it "
                              "with --retry-failed or re-run that shard")
        start, count = runs[video_id]
        expected = ledger_frames.get(video_id) or 0
        if expected and expected != count:
            raise ExportError(f"video {video_id!r}: the ledger records {expected} frames but the smooth "
                              f"stage holds {count} rows; re-run shard {shard}")
        m = meta[video_id]
        split = split_name(m[split_by]) if split_by else DEFAULT_SPLIT
        video = _release_rows(table.slice(start, count), m, contacts)
        files = open_split(split)
        part = files.add_rows(video)
        params = {k: v[start:start + count] for k, v in shard_params.items()}
        joints, glob_rotmats = shard_joints[start:start + count], shard_glob_rotmats[start:start + count]
        quality = video_quality_row(video, joints, broken_wrist_rad, video_image_agreement(
            evidence, video_id, video, joints, ctx.body_model, ctx.run_config.body.camera))
        vertices = mesh_vertices(ctx.body_model, params) if ctx.faces is not None else None
        mcap_part = None
        if "mcap" in ctx.formats:
            mcap_part = files.add_motion(mcap_writer.VideoMotion(
                video_id, m["signer"], m["sentence"], m["split"], video.column("frame_index").to_numpy(),
                video.column("timestamp_s").to_numpy(), params, joints, glob_rotmats, vertices, ctx.faces,
                {name: video.column(name).to_pylist() for name in mcap_writer.SOURCE_FIELDS},
                face=face_motion_columns(video)))
        frames = video.column("frame_index")
        row = dict(video_id=video_id, split=split, signer=m["signer"], sentence=m["sentence"], frames=count,
                   first_frame_index=frames[0].as_py(), last_frame_index=frames[-1].as_py(), _part=part,
                   _mcap_part=mcap_part, **_video_files(ctx, split, video, params, joints, vertices, observed))
        yield row, quality
    # A logged warning's traceback can keep this frame alive (pytest keeps the records): drop the shard's arrays.
    del table, shard_params, shard_joints, shard_glob_rotmats, evidence, contacts, observed, video, params, vertices


def _finish_bundle(out: Path, rd: Any, splits: Mapping[str, _SplitFiles], index_rows: list[dict[str, Any]],
                   quality_rows: list[dict[str, Any]], provenance: Mapping[str, Any], formats: Sequence[str],
                   name: str | None) -> dict[str, int]:
    """Rename the parts to their final -of-NN names, write the manifest, quality table, provenance, card and
    SHA256SUMS (last); returns {relative path: bytes}."""
    names = {}
    for split, files in splits.items():
        names[split] = files.final_names()
        for kind, parts in (("parquet", files.parquet_parts), ("mcap", files.mcap_parts)):
            for i, part in enumerate(parts):
                os.replace(part, out / names[split][kind][i])
    for r in index_rows:
        r["data_file"] = names[r["split"]]["parquet"][r.pop("_part")]
        mp = r.pop("_mcap_part")
        r["mcap_file"] = None if mp is None else names[r["split"]]["mcap"][mp]
    pq.write_table(pa.Table.from_pylist(index_rows, schema=BUNDLE_MANIFEST_SCHEMA), out / MANIFEST_NAME,
                   compression="zstd")
    quality = schemas.validate(pa.Table.from_pylist(quality_rows, schema=quality_schema.SCHEMA), quality_schema.NAME)
    (out / QUALITY_PATH).parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(quality, out / QUALITY_PATH, compression="zstd")
    (out / PROVENANCE_NAME).write_text(json.dumps(provenance, indent=1, sort_keys=True, default=str) + "\n")
    split_stats: dict[str, tuple[int, int]] = {}
    for r in index_rows:
        v, f = split_stats.get(r["split"], (0, 0))
        split_stats[r["split"]] = (v + 1, f + r["frames"])
    card = dataset_card.render_card(
        name=name or f"Tamaththul3D SMPL-X annotations ({Path(rd.base).name})",
        data_files={s: sorted(n["parquet"].values()) for s, n in names.items()},
        release_schema=release_schema.SCHEMA, quality_schema=quality_schema.SCHEMA,
        manifest_schema=BUNDLE_MANIFEST_SCHEMA, provenance=provenance,
        stats={"videos": len(index_rows), "frames": sum(r["frames"] for r in index_rows), "splits": split_stats},
        formats=formats)
    (out / CARD_NAME).write_text(card)
    return write_checksums(out)


def export_bundle(run_dir: str, out: str | os.PathLike, *, split_by: str | None = None,
                  config: Config | None = None, formats: Sequence[str] = DEFAULT_FORMATS,
                  body_model: Any = None, body_model_config: "BodyModelConfig | None" = None,
                  name: str | None = None) -> ExportSummary:
    """Write the release bundle of the run at `run_dir` (a local path or URI) into `out`: a local folder, or a URI
    (s3://bucket/bundles/b1) that the bundle is uploaded to once it is complete (workflow/release/remote.py).

    split_by: a manifest column (signer, sentence or split) whose values name the splits; None puts every row
    in "train". config: export settings ([export]; default: the defaults); the body model and thresholds come from
    the run's own config (run.json). formats: "parquet" is always written; the others of FORMATS on request.
    body_model: a loaded BodyModel (default: the run's [body_model], or `body_model_config` where the model file
    lives elsewhere on this machine; `kinematics.body_model.body_model_for` either way). Raises ExportError when
    the run has no done video, a done video's rows are missing or inconsistent, or `out` is not empty.
    """
    from tamaththul3d.workflow.run.rundir import RunDir

    from .remote import is_remote, writable_bundle
    if is_remote(out):  # written whole into a staging folder, then uploaded (SHA256SUMS last)
        with writable_bundle(out) as staging:
            summary = export_bundle(run_dir, staging, split_by=split_by, config=config, formats=formats,
                                    body_model=body_model, body_model_config=body_model_config, name=name)
        summary.out = os.fspath(out)
        return summary
    started = time.perf_counter()
    config = config or Config()
    _check_formats(formats, config)
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise ExportError(f"output folder {out} is not empty; export into a new or empty folder (a bundle is "
                          "written whole, never merged into an old one)")
    rd = RunDir.open(str(run_dir))
    manifest = rd.manifest()
    if split_by is not None and split_by not in ("signer", "sentence", "split"):
        raise ValueError(f"--split-by {split_by!r}: choose a manifest column: signer, sentence or split")
    run_info = rd.run_info()
    run_config = _run_config(run_info, config)
    if body_model is None:
        from tamaththul3d.kinematics.body_model import body_model_for
        body_model = body_model_for(body_model_config or run_config.body_model)
    _check_body_model(body_model, run_info)
    done, ledger_frames, failed, unfinished = _ledger_states(rd, manifest)
    meta = {v: dict(signer=s, sentence=t, split=p) for v, s, t, p in zip(
        manifest.column("video_id").to_pylist(), manifest.column("signer").to_pylist(),
        manifest.column("sentence").to_pylist(), manifest.column("split").to_pylist())}
    provenance, file_provenance = _export_provenance(rd, run_info, config, formats, split_by, body_model, failed,
                                                     unfinished)
    release_arrow_schema = schemas.with_provenance(schemas.empty(release_schema.NAME), file_provenance).schema
    ctx = _VideoFormats(out, frozenset(formats), config, run_config, body_model,
                        faces=np.asarray(body_model.faces) if ("mcap" in formats and config.export.include_mesh)
                        else None, hands_mean=_hands_mean(body_model) if "npz" in formats else None)
    if "fbx" in formats:  # found (or refused, with the install command) before anything is written
        from tamaththul3d.workflow.release.fbx_writer import blender_python
        ctx.blender_python = blender_python()

    def open_split(split: str) -> _SplitFiles:
        if split not in splits:
            splits[split] = _SplitFiles(out, split, release_arrow_schema, config.export.rows_per_shard,
                                        config.export.videos_per_mcap, file_provenance)
        return splits[split]

    out.mkdir(parents=True, exist_ok=True)
    splits: dict[str, _SplitFiles] = {}
    index_rows: list[dict[str, Any]] = []  # one per video: small next to the frames
    quality_rows: list[dict[str, Any]] = []
    try:
        for shard in rd.shards():
            for row, quality in _export_shard(rd, shard, ctx, done, ledger_frames, meta, split_by, open_split):
                index_rows.append(row)
                quality_rows.append(quality)
    except BaseException:
        for files in splits.values():
            files.discard()
        raise
    for files in splits.values():
        files.close()
    files = _finish_bundle(out, rd, splits, index_rows, quality_rows, provenance, formats, name)
    rows = sum(r["frames"] for r in index_rows)
    summary = ExportSummary(out=out, videos=len(index_rows), rows=rows, seconds=time.perf_counter() - started,
                            files=files, failed=[f["video_id"] for f in failed] + unfinished)
    log.info("exported %d videos, %d rows to %s in %.1f s (%.0f rows/s, %.1f MB)", summary.videos, rows, out,
             summary.seconds, summary.rows_per_s, summary.total_bytes / 1e6)
    return summary


#: `export` is the short name used by the demo and notebooks.
export = export_bundle


def _release_rows(video: pa.Table, meta: Mapping[str, Any], contacts: pa.Table | None = None) -> pa.Table:
    """A video's smoothed rows with the manifest's signer / sentence / split and the hands' contact classes (from
    the run's hand_depth table, `contacts`), in the release schema."""
    n = video.num_rows
    for name in ("signer", "sentence", "split"):
        video = video.append_column(name, pa.array([meta[name]] * n, type=pa.string()))
    for name, column in hand_contact_columns(video, contacts).items():
        video = video.append_column(name, column)
    return schemas.validate(video, release_schema.NAME)


def _contact_stage(rd: Any, shard: str) -> pa.Table | None:
    """The run's hand_depth table of a shard, or None where the run has none (its release contact is null)."""
    return rd.read_stage("hand_depth", shard) if rd.stage_complete("hand_depth", shard) else None


def hand_contact_columns(video: pa.Table, contacts: pa.Table | None) -> dict[str, pa.Array]:
    """`left_hand_contact` / `right_hand_contact` of one video's rows, joined on frame_index from the hand_depth
    table `contacts` (any videos); null for frames it has no row of."""
    n = video.num_rows
    sides = ("left", "right")
    if contacts is None or n == 0:
        return {f"{side}_hand_contact": pa.nulls(n, pa.string()) for side in sides}
    mine = contacts.filter(pc.equal(contacts.column("video_id"), video.column("video_id")[0]))
    frames = mine.column("frame_index").to_numpy()
    wanted = video.column("frame_index").to_numpy()
    at = np.clip(np.searchsorted(frames, wanted), 0, max(len(frames) - 1, 0))  # a video's rows are in frame order
    found = (frames[at] == wanted) if len(frames) else np.zeros(n, bool)
    return {f"{side}_hand_contact": pa.array(
        np.asarray(mine.column(f"{side}_hand_contact").to_pylist() or [None], object)[at], type=pa.string(),
        mask=~found) for side in sides}


def _observed_stages(rd: Any, shard: str) -> tuple[pa.Table | None, pa.Table | None]:
    """The run's `keypoints` and `hands` stage tables of a shard, each None when the run has none (a run made
    from a smoothed table alone): the Rerun recording then shows the avatar's projected joints only."""
    out = []
    for name in ("keypoints", "hands"):
        try:
            out.append(rd.read_stage(name, shard) if rd.stage_complete(name, shard) else None)
        except (OSError, ValueError) as error:
            log.warning("stage %s of shard %s unreadable (%s); the recording leaves the observations out", name,
                        shard, error)
            out.append(None)
    return out[0], out[1]


def mesh_vertices(model: Any, params: Mapping[str, np.ndarray]) -> np.ndarray:
    mesh_params = {k: v for k, v in params.items() if k != "camera_weak_perspective"}
    vertices, _joints = model.mesh_forward(mesh_params)
    return _numpy(vertices).astype(np.float64)


def _hands_mean(model: Any) -> tuple[np.ndarray, np.ndarray]:
    for left, right in (("hands_mean_left", "hands_mean_right"), ("hands_meanl", "hands_meanr")):
        if hasattr(model, left) and hasattr(model, right):
            return np.asarray(getattr(model, left)).reshape(45), np.asarray(getattr(model, right)).reshape(45)
    raise ExportError("the body model exposes no hands_mean; the npz format needs it to write absolute hand poses")


def _check_body_model(model: Any, run_info: Mapping[str, Any]) -> None:
    """Warn when the body model used for the export's joints is not the one the run recorded."""
    recorded = run_info.get("body_model")
    if isinstance(recorded, Mapping):
        recorded = recorded.get("identity")
    identity = getattr(model, "identity", None)
    if recorded and identity and "sha256:" not in str(recorded):
        # Planned with a stand-in not generated yet: run.json names its version and seed, not its hash.
        recorded, identity = str(recorded).split(" (")[0], str(identity).split(" sha256:")[0]
    if recorded and identity and str(recorded) != str(identity):
        log.warning("the run was annotated with body model %s but the export computes joints with %s; the MCAP "
                    "skeleton and quality figures may differ from the run's own", recorded, identity)


def parse_file_name(name: str) -> dict[str, Any] | None:
    """Split / index / count / extension of a bundle data or MCAP file name, or None if it does not match."""
    m = _FILE_NAME.match(name)
    if not m:
        return None
    return dict(split=m["split"], index=int(m["index"]), count=int(m["count"]), ext=m["ext"])
