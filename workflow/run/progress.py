"""What a run is doing: the live progress line of a driver, and `tamaththul3d status` from the run directory."""
from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass
from typing import Any

import pyarrow.compute as pc

from tamaththul3d.operators import pipeline

from tamaththul3d.workflow.run.ledger import state_counts
from tamaththul3d.workflow.run.rundir import RunDir

log = logging.getLogger(__name__)


#: The live counts of a running driver, in the run directory (read by `status` while the run's lock is held).
LIVE_PROGRESS_NAME = "progress.json"
#: Seconds between two live progress lines of `annotate` / `resume`.
PROGRESS_EVERY_S = 5.0
#: A worker reports a shard's frames at most this often (and at every finished video).
FRAME_REPORT_EVERY_S = 0.5


class ShardProgress:
    """A worker's running counts for one attempt of one shard, sent through `send` (a callable taking one dict)
    at every finished video and, while a video decodes, at most every `every_s` seconds.

    Each report is cumulative for the attempt ({"shard", "attempt", "videos_done", "videos_failed", "frames"}), so a
    receiver keeps the latest one per shard and a lost or reordered report costs nothing. Videos done here have
    passed the image stage; the shard's final report (after its geometry) is what counts."""

    def __init__(self, shard: str, attempt: int, send, every_s: float = FRAME_REPORT_EVERY_S):
        self.shard, self.attempt, self.send, self.every_s = shard, attempt, send, every_s
        self.videos_done = self.videos_failed = 0
        self.frames_done = 0      # frames of the videos finished so far
        self.frames_current = 0   # frames of the video decoding now
        self.last_sent = -float("inf")

    def _report(self) -> None:
        self.last_sent = time.monotonic()
        self.send({"shard": self.shard, "attempt": self.attempt, "videos_done": self.videos_done,
                   "videos_failed": self.videos_failed, "frames": self.frames_done + self.frames_current})

    def frames(self, frames_so_far: int) -> None:
        """The video decoding now has passed `frames_so_far` frames through the image operators."""
        self.frames_current = frames_so_far
        if time.monotonic() - self.last_sent >= self.every_s:
            self._report()

    def video_finished(self, frames: int, failed: bool) -> None:
        self.videos_failed += failed
        self.videos_done += not failed
        self.frames_done += 0 if failed else frames
        self.frames_current = 0
        self._report()


class Progress:
    """One status line on `stream`, at most every `every_s` seconds: videos and frames done, failures,
    throughput and ETA (from this session's rate, once a video has finished).

    Counts are the final shard reports (`update`) plus the live reports of shards still running (`live`, see
    `ShardProgress`), so the line moves within a shard. With `rundir`, each line is also written to the run
    directory's LIVE_PROGRESS_NAME for `status`."""

    def __init__(self, videos_total: int, *, videos_before: int = 0, frames_before: int = 0,
                 failed_before: int = 0, every_s: float = PROGRESS_EVERY_S, stream=sys.stderr,
                 rundir: RunDir | None = None):
        self.videos_total = videos_total
        self.every_s = every_s
        self.stream = stream
        self.rundir = rundir
        self.t0 = time.monotonic()
        self.last = 0.0
        self.videos_before = videos_before
        self.videos = videos_before  # done or failed, over the whole run, from final shard reports
        self.frames = frames_before
        self.failed = failed_before
        self.session_videos = self.session_frames = 0
        self.attempts: dict[str, int] = {}            # shard -> attempt running now
        self.running: dict[str, dict[str, Any]] = {}  # shard -> latest live report of that attempt

    def started(self, shard: str, attempt: int) -> None:
        """`shard` was handed out (again): live reports of earlier attempts no longer count."""
        self.attempts[shard] = attempt
        self.running.pop(shard, None)

    def live(self, reports: dict[str, dict[str, Any]]) -> None:
        """The latest live report per shard (from the workers); reports of other attempts are ignored."""
        for shard, report in reports.items():
            if self.attempts.get(shard) == report["attempt"]:
                self.running[shard] = report

    def lost(self, shard: str) -> None:
        """The shard's attempt ended without a report (a lost worker): its live counts no longer hold."""
        self.attempts.pop(shard, None)
        self.running.pop(shard, None)

    def update(self, report: dict[str, Any]) -> None:
        """A shard's final report: it replaces the shard's live counts."""
        self.lost(report.get("shard", ""))
        n = report["videos_done"] + report["videos_failed"]
        self.videos += n
        self.session_videos += n
        self.failed += report["videos_failed"]
        self.frames += report["frames"]
        self.session_frames += report["frames"]
        self.show()

    def counts(self) -> dict[str, int]:
        """videos (done or failed), failed and frames over the run, and videos / frames of this session."""
        live_videos = sum(r["videos_done"] + r["videos_failed"] for r in self.running.values())
        live_frames = sum(r["frames"] for r in self.running.values())
        return {"videos": self.videos + live_videos,
                "failed": self.failed + sum(r["videos_failed"] for r in self.running.values()),
                "frames": self.frames + live_frames, "session_videos": self.session_videos + live_videos,
                "session_frames": self.session_frames + live_frames}

    def line(self) -> str:
        c = self.counts()
        dt = max(time.monotonic() - self.t0, 1e-9)
        rate = c["session_videos"] / dt
        left = max(self.videos_total - c["videos"], 0)
        eta = "?" if rate <= 0 else f"{int(left / rate // 3600)}h{int(left / rate % 3600 // 60):02d}m" \
                                    f"{int(left / rate % 60):02d}s"
        return (f"[tamaththul3d] {c['videos']}/{self.videos_total} videos ({c['failed']} failed), {c['frames']} "
                f"frames; {c['session_frames'] / dt:.1f} frames/s, {rate:.2f} videos/s; ETA {eta}")

    def show(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self.last < self.every_s:
            return
        self.last = now
        line = self.line()
        self.stream.write(line + "\n")
        self.stream.flush()
        if self.rundir is not None:
            self._write_live(line)

    def _write_live(self, line: str) -> None:
        import datetime as dt
        import json

        from tamaththul3d import storage
        live = {"updated_at": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), "line": line,
                "videos_total": self.videos_total, **self.counts(),
                "running_shards": {s: {k: r[k] for k in ("videos_done", "videos_failed", "frames")}
                                   for s, r in sorted(self.running.items())}}
        try:
            storage.write_bytes(self.rundir.fs, self.rundir.path(LIVE_PROGRESS_NAME), json.dumps(live).encode())
        except OSError as error:  # progress is advisory: a full disk or a storage hiccup must not stop the run
            log.warning("could not write %s: %s", LIVE_PROGRESS_NAME, error)


@dataclass
class RunStatus:
    """Where a run stands, from its ledger and markers (what `tamaththul3d status` prints)."""
    run_dir: str
    videos_total: int
    videos_done: int
    videos_failed: int
    videos_pending: int
    frames: int
    shards_total: int
    shards_complete: int
    failures: dict[str, str]
    failed_by_reason: dict[str, int]
    lock: str | None
    #: Videos whose container presents fewer frames than it stores (an edit list: trimmed without re-encoding).
    edit_list_videos: int = 0
    #: The running driver's live counts (LIVE_PROGRESS_NAME), while the run's lock is held; else None.
    live: dict[str, Any] | None = None

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)

    def render(self, max_listed: int = 200) -> str:
        lines = [f"run {self.run_dir}",
                 f"  videos: {self.videos_done} done, {self.videos_failed} failed, {self.videos_pending} pending "
                 f"of {self.videos_total}; {self.frames} frames",
                 f"  shards: {self.shards_complete}/{self.shards_total} complete",
                 f"  lock: {self.lock or 'free'}"]
        if self.live is not None:
            lines.append(f"  running now (as of {self.live['updated_at']}): {self.live['videos']}/"
                         f"{self.live['videos_total']} videos ({self.live['failed']} failed), {self.live['frames']} "
                         f"frames, counting the shards in flight")
        if self.edit_list_videos:
            lines.append(f"  {self.edit_list_videos} video(s) with an edit list (trimmed without re-encoding): "
                         "annotated as presented")
        if self.failed_by_reason:
            reasons = ", ".join(f"{k} {v}" for k, v in sorted(self.failed_by_reason.items()))
            lines.append(f"  failures by reason: {reasons}")
        for vid, err in sorted(self.failures.items())[:max_listed]:
            lines.append(f"  failed {vid}: {err}")
        if len(self.failures) > max_listed:
            lines.append(f"  ... and {len(self.failures) - max_listed} more (--json lists all)")
        return "\n".join(lines)


def _reason_of(error: str, kind: str | None) -> str:
    if kind == "system":
        return "system"
    if error.startswith("[") and "]" in error:
        return error[1:error.index("]")]
    return "error"


def run_status(run_dir: "str | RunDir") -> RunStatus:
    """The status of a run directory (local path or URI)."""
    from tamaththul3d.workflow.run.lock import read_lock
    rundir = run_dir if isinstance(run_dir, RunDir) else RunDir.open(run_dir)
    manifest = rundir.manifest()
    ledger = rundir.ledger()
    counts = state_counts(ledger)
    failed = ledger.filter(pc.equal(ledger.column("state"), "failed")).select(["video_id", "error", "error_kind"])
    failures, by_reason = {}, {}
    for r in failed.to_pylist():
        failures[r["video_id"]] = r["error"]
        reason = _reason_of(r["error"] or "", r["error_kind"])
        by_reason[reason] = by_reason.get(reason, 0) + 1
    done_rows = ledger.filter(pc.equal(ledger.column("state"), "done"))
    shards = rundir.shards()
    complete = len(set.intersection(*(rundir.completed_shards(t) for t in pipeline().tables))) if shards else 0
    lock = read_lock(rundir.fs, rundir.path("run.lock"))
    live = _read_live(rundir) if lock is not None else None
    done = counts.get("done", 0)
    return RunStatus(run_dir=rundir.uri, videos_total=manifest.num_rows, videos_done=done,
                     videos_failed=len(failures), videos_pending=manifest.num_rows - done - len(failures),
                     frames=pc.sum(done_rows.column("frames")).as_py() or 0, shards_total=len(shards),
                     shards_complete=complete, failures=failures, failed_by_reason=by_reason,
                     lock=None if lock is None else lock.describe(),
                     edit_list_videos=pc.sum(pc.fill_null(ledger.column("edit_list"), False)).as_py() or 0,
                     live=live)


def _read_live(rundir: RunDir) -> dict[str, Any] | None:
    """The driver's live counts, or None where it has written none (or they cannot be read)."""
    import json

    from tamaththul3d import storage
    path = rundir.path(LIVE_PROGRESS_NAME)
    try:
        if not storage.exists(rundir.fs, path):
            return None
        return json.loads(storage.read_bytes(rundir.fs, path))
    except (OSError, ValueError) as error:
        log.warning("could not read %s: %s", path, error)
        return None
