"""The shard runner: the one code path that a local run and a Ray worker actor both execute.

For each video of a shard: decode once, stream frame batches through the image operators
(keypoints -> detect -> body, hand; keypoints -> face). Then the geometry operators (align -> refine -> smooth)
run batched over all videos of the shard. The order comes from the operators' declarations (`operators.pipeline()`),
never from here. Each stage table is written atomically with its completion marker, then the shard's ledger
(last: a ledger row "done" therefore always has its frames on storage).

A video that fails on its own (missing, empty or unreadable file, truncated, no person, bad parameters) is recorded
in the ledger with its reason and the shard goes on; an error of the system (a lost worker, storage down, a broken
backend) propagates, so that the driver can retry the shard elsewhere.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping

import pyarrow as pa
import pyarrow.compute as pc
from tamaththul3d.operators import build_operators, pipeline
from tamaththul3d.operators.base import Operator

from tamaththul3d import schemas

from tamaththul3d.workflow import code_version
from tamaththul3d.workflow.config import Config
from tamaththul3d.workflow.run.rundir import RunDir

log = logging.getLogger(__name__)

class VideoFailure(Exception):
    """An error of the video itself (no frames, no person, geometry failed on it): recorded in the ledger, not
    retried unless --retry-failed. `reason` is a short code ("no_person", "no_frames", "geometry")."""

    def __init__(self, reason: str, message: str, decode: Mapping[str, Any] | None = None):
        self.reason = reason
        self.decode = decode  # what decoding found (the ledger's decode columns), where it got that far
        super().__init__(message)


class ShardSystemError(RuntimeError):
    """Every video of a shard failed the same generic way: a broken backend or config rather than bad videos.
    Propagates to the driver (a system failure: retried, never recorded as per-video failures)."""


#: Generic errors that a single bad video can raise inside an estimator or a geometry operator.
_GENERIC_VIDEO_ERRORS = (ValueError, ArithmeticError)


def _failure_reason(error: BaseException) -> tuple[str, bool] | None:
    """(reason code, definite) if `error` is an error of the video, None if it is an error of the system.

    Definite: the error says it is about this video (VideoError's reason, VideoFailure, a backend's error with a
    `reason`). Generic: a ValueError / ArithmeticError from inside an operator, most likely bad data, but also what
    a broken backend raises for every video (see ShardSystemError)."""
    from tamaththul3d.operators.backends.python_plugin import PluginError

    from tamaththul3d.workflow.run.frames import VideoError

    if isinstance(error, PluginError):
        return None  # configuration of the worker, not the video
    if isinstance(error, (VideoError, VideoFailure)):
        return error.reason, True
    reason = getattr(error, "reason", None)
    if isinstance(reason, str) and isinstance(error, _GENERIC_VIDEO_ERRORS):
        return reason, True  # e.g. SyntheticVideoError
    if isinstance(error, _GENERIC_VIDEO_ERRORS):
        return "error", False
    return None


@dataclass
class VideoResult:
    video_id: str
    tables: dict[str, pa.Table] = field(default_factory=dict)  # the image operators' tables by name, one video
    frames: int = 0
    seconds_by_stage: dict[str, float] = field(default_factory=dict)
    decode: dict[str, Any] = field(default_factory=dict)  # what decoding found (the ledger's decode columns)


@dataclass
class ShardReport:
    """What a shard run did; small (no tables), returned from the worker to the driver."""
    shard: str
    videos_done: int
    videos_failed: int
    frames: int
    seconds: float
    operator_seconds: dict[str, float]
    model_seconds: float
    write_seconds: float
    failures: dict[str, str]
    worker_pid: int = 0

    def as_dict(self) -> dict[str, Any]:
        return self.__dict__.copy()


def _concat(tables: list[pa.Table], name: str) -> pa.Table:
    """Tables of one declared schema (already validated by the operators that produced them) -> one table."""
    if not tables:
        return schemas.empty(name)
    if len(tables) == 1:
        return tables[0]
    return pa.concat_tables(tables, promote_options="none")


def _empty_geometry() -> dict[str, pa.Table]:
    return {t: schemas.empty(t) for t in pipeline().geometry_tables}


class ShardWorker:
    """Owns the operators of one worker. Construction is cheap; models load in `setup()` (or on first use) and stay
    loaded for every shard the worker runs."""

    def __init__(self, config: Config):
        self.config = config
        self.operators: dict[str, Operator] = build_operators(config)

    def setup(self) -> dict[str, float]:
        """Load every operator's heavy state now (a Ray actor does this once, when it starts). Returns the setup
        seconds per operator."""
        for op in self.operators.values():
            op.ensure_setup()
        return {n: op.stats.setup_seconds for n, op in self.operators.items()}

    def body_model_identity(self) -> str:
        """The loaded body model's identity (file name and sha256, or the stand-in's version and seed)."""
        from tamaththul3d.kinematics.body_model import body_model_for
        return body_model_for(self.config.body_model).identity  # loaded once per process, shared by the operators

    def identities(self) -> dict[str, Any]:
        """Each operator's identity, as computed once after its setup."""
        return {n: op.provenance() for n, op in self.operators.items()}

    # -- image stage ------------------------------------------------------------------------------------------------
    def annotate_video(self, video_id: str, path: str,
                       on_frames: Callable[[int], None] | None = None) -> VideoResult:
        """Decode `path` once and run the image operators over its frame batches. Raises VideoError (frames.py)
        or VideoFailure for a bad video; either carries `decode` (what decoding found) where decoding began.
        A truncated file is a failure (reason "truncated"): its frames decode, but the annotation of a cut-short
        video is not what the corpus holds; re-download it and `resume --retry-failed`.

        on_frames: called after each frame batch with the frames of this video processed so far (live progress).
        """
        from tamaththul3d.workflow.run.frames import iter_frame_batches
        from tamaththul3d.workflow.run.ledger import decode_fields

        ops = self.operators
        image_ops = pipeline().image
        before = {op.name: ops[op.name].stats.seconds for op in image_ops}
        parts: dict[str, list[pa.Table]] = {op.output: [] for op in image_ops}
        t_decode = 0.0
        t0 = time.perf_counter()
        stream = iter_frame_batches(path, self.config, video_id=video_id, on_truncated="error")
        batches = iter(stream)
        frames_so_far = 0
        try:
            while True:
                t1 = time.perf_counter()
                batch = next(batches, None)
                t_decode += time.perf_counter() - t1
                if batch is None:
                    break
                tables: dict[str, pa.Table] = {}
                for op in image_ops:  # in graph order: every input is written before it is read
                    tables[op.output] = ops[op.name]({t: tables[t] for t in pipeline().inputs_of(op)}, batch)
                    parts[op.output].append(tables[op.output])
                frames_so_far += len(batch)
                if on_frames is not None:
                    on_frames(frames_so_far)
        except Exception as error:
            if stream.info is not None and getattr(error, "decode", None) is None:
                try:
                    error.decode = decode_fields(stream.findings)  # the ledger keeps what decoding found
                except (AttributeError, TypeError):  # an exception type that takes no attributes
                    pass
            raise
        result = VideoResult(video_id, decode=decode_fields(stream.findings))
        result.tables = {t: _concat(parts[t], t) for t in parts}
        result.frames = result.tables["keypoints"].num_rows
        result.seconds_by_stage = {op.name: ops[op.name].stats.seconds - before[op.name] for op in image_ops}
        result.seconds_by_stage["decode"] = t_decode
        result.seconds_by_stage["video_total"] = time.perf_counter() - t0
        if result.frames == 0:
            raise VideoFailure("no_frames", f"no frames decoded from {path} (frames.stride / max_frames?)",
                               result.decode)
        signer_seen = (pc.any(result.tables["body"].column("body_valid")).as_py()
                       and pc.any(pc.greater_equal(result.tables["detections"].column("track_id"), 0)).as_py())
        if not signer_seen:
            raise VideoFailure("no_person", f"no person detected in any of the {result.frames} frames of {path}; "
                                            "check that the video shows the signer", result.decode)
        return result

    # -- geometry stage ---------------------------------------------------------------------------------------------
    def run_geometry(self, image_tables: Mapping[str, pa.Table]) -> dict[str, pa.Table]:
        """The geometry operators (align -> refine -> smooth) over the image tables of one or more videos (batched).
        Returns the geometry tables by name."""
        tables = dict(image_tables)
        for op in pipeline().geometry:  # in graph order
            tables[op.output] = self.operators[op.name]({t: tables[t] for t in pipeline().inputs_of(op)})
        return {t: tables[t] for t in pipeline().geometry_tables}

    def _geometry_isolating(self, done: list[VideoResult]) -> tuple[dict[str, pa.Table], dict[str, BaseException]]:
        """Geometry over the whole shard; if that fails on the data, video by video, so that one bad video cannot
        sink the shard. Returns the tables and the videos that failed."""
        if not done:
            return _empty_geometry(), {}
        merged = {t: _concat([v.tables[t] for v in done], t) for t in pipeline().image_tables}
        try:
            return self.run_geometry(merged), {}
        except _GENERIC_VIDEO_ERRORS as error:
            if len(done) == 1:
                return _empty_geometry(), {done[0].video_id: error}
            log.warning("geometry failed on the whole shard (%s); isolating video by video", error)
        outs: dict[str, list[pa.Table]] = {t: [] for t in pipeline().geometry_tables}
        failures: dict[str, BaseException] = {}
        for v in done:
            try:
                res = self.run_geometry(v.tables)
            except _GENERIC_VIDEO_ERRORS as error:
                failures[v.video_id] = error
                continue
            for t in outs:
                outs[t].append(res[t])
        return {t: _concat(parts, t) for t, parts in outs.items()}, failures

    # -- a whole shard ----------------------------------------------------------------------------------------------
    def run_shard(self, run_dir: "str | RunDir", shard: str, videos: Iterable[Mapping[str, Any]], attempt: int = 1,
                  keep_existing: Iterable[str] = (), progress: Callable[[dict], None] | None = None) -> ShardReport:
        """Annotate `videos` (manifest rows with video_id and path) of `shard`; write its stage tables (each with
        its completion marker), then its ledger.

        keep_existing: video ids already done in an earlier attempt whose stages are complete (`resume
        --retry-failed`, or a shard with system failures): their image tables are read back from the run
        directory instead of being recomputed; the geometry runs again over the whole shard.
        progress: called with a cumulative live report of this attempt at every finished video and while frames
        go through (`progress.ShardProgress`), for the driver's live line.
        Raises ShardSystemError (and any error of the system) without writing the ledger.
        """
        import os

        from tamaththul3d.workflow.run.ledger import ShardLedger
        from tamaththul3d.workflow.run.progress import ShardProgress

        rundir = run_dir if isinstance(run_dir, RunDir) else RunDir.open(run_dir)
        t0 = time.perf_counter()
        videos = list(videos)
        keep = set(keep_existing)
        stats0 = {n: (op.stats.seconds, op.stats.model_seconds) for n, op in self.operators.items()}
        video_ids = [v["video_id"] for v in videos]
        previous = rundir.read_ledger(shard)
        # Attempts accumulate across resumes: start from the shard's previous ledger when there is one.
        ledger = (ShardLedger.from_table(shard, previous, video_ids) if previous is not None
                  else ShardLedger.new(shard, video_ids))
        done: list[VideoResult] = []
        if keep:
            old = {t: rundir.read_stage(t, shard) for t in pipeline().image_tables}
            for vid in sorted(keep):
                res = VideoResult(vid, frames=ledger[vid].frames, seconds_by_stage=dict(ledger[vid].seconds_by_stage))
                for t, table in old.items():
                    res.tables[t] = table.filter(pc.equal(table.column("video_id"), vid))
                done.append(res)
        errors: dict[str, BaseException] = {}
        live = ShardProgress(shard, attempt, progress) if progress is not None else None
        for v in videos:
            vid = v["video_id"]
            if vid in keep:
                continue
            ledger.start(vid)
            try:
                done.append(self.annotate_video(vid, v["path"], on_frames=live.frames if live else None))
            except Exception as error:  # noqa: BLE001 - classified right below; system errors re-raised
                if _failure_reason(error) is None:
                    raise
                log.warning("video %s failed: %s", vid, error)
                errors[vid] = error
            if live is not None:
                live.video_finished(done[-1].frames if vid not in errors else 0, failed=vid in errors)
        self._check_not_systemic(shard, errors, done)
        done.sort(key=lambda r: r.video_id)
        geometry, geo_errors = self._geometry_isolating(done)
        decode_of = {r.video_id: r.decode for r in done}
        errors.update({vid: VideoFailure("geometry", f"geometry stage failed: {type(e).__name__}: {e}",
                                         decode_of.get(vid)) for vid, e in geo_errors.items()})
        kept = [r for r in done if r.video_id not in geo_errors]
        image = {t: _concat([r.tables[t] for r in kept], t) for t in pipeline().image_tables}
        provenance = {"config_hash": self.config.hash(), "code_version": code_version(), "shard": shard,
                      "attempt": attempt, "body_model": self.body_model_identity(), "operators": self.identities()}
        t_write = time.perf_counter()
        for name in pipeline().tables:
            table = image[name] if name in image else geometry[name]
            rundir.write_stage(name, shard, schemas.with_provenance(table, provenance))
        geo_seconds = {op.name: self.operators[op.name].stats.seconds - stats0[op.name][0]
                       for op in pipeline().geometry}
        total_frames = sum(r.frames for r in kept) or 1
        for r in kept:
            share = r.frames / total_frames  # geometry runs batched: attribute its time by frame share
            secs = dict(r.seconds_by_stage)
            if r.video_id not in keep:
                secs.update({n: s * share for n, s in geo_seconds.items()})
            ledger.finish(r.video_id, frames=r.frames, seconds_by_stage=secs, decode=r.decode)
        failures: dict[str, str] = {}
        for vid, error in errors.items():
            reason, _ = _failure_reason(error) or ("error", False)
            failures[vid] = f"[{reason}] {type(error).__name__}: {error}"
            ledger.fail(vid, failures[vid], "video", decode=getattr(error, "decode", None))
        rundir.write_ledger(shard, ledger.to_table())
        write_seconds = time.perf_counter() - t_write
        op_secs = {n: op.stats.seconds - stats0[n][0] for n, op in self.operators.items()}
        model_secs = sum(op.stats.model_seconds - stats0[n][1] for n, op in self.operators.items())
        return ShardReport(shard=shard, videos_done=len(kept), videos_failed=len(failures),
                           frames=sum(r.frames for r in kept), seconds=time.perf_counter() - t0,
                           operator_seconds=op_secs, model_seconds=model_secs, write_seconds=write_seconds,
                           failures=failures, worker_pid=os.getpid())

    @staticmethod
    def _check_not_systemic(shard: str, errors: Mapping[str, BaseException], done: list[VideoResult]) -> None:
        """Refuse to record a shard where every video (at least two) failed with the same generic error: that is
        a broken backend or configuration, and recording it as per-video failures would hide it from resume."""
        if done or len(errors) < 2:
            return
        generic = [e for e in errors.values() if not _failure_reason(e)[1]]
        kinds = {type(e) for e in generic}
        if len(generic) == len(errors) and len(kinds) == 1:
            first = next(iter(errors.items()))
            raise ShardSystemError(
                f"all {len(errors)} videos of {shard} failed with {kinds.pop().__name__}, e.g. {first[0]}: "
                f"{first[1]}; this looks like a broken backend or config, not bad videos. Fix it and resume.")
