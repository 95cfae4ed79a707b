"""The per-video ledger of a run: state, attempts, errors, frames and timings, one Parquet file per shard.

Each shard's rows live in their own file `ledger/<shard>.parquet`, rewritten whole (atomically) by the one runner
that owns the shard, so concurrent workers never contend for a file. Reading the ledger merges every shard file
into one table of the declared `schemas.ledger` schema.

`ShardLedger` is the runner's in-memory view of one shard: it starts as all-pending rows for the shard's videos
and moves each video through pending -> running -> done | failed. `to_table()` gives the rows to write.
"""
from __future__ import annotations

import datetime as dt
import json
from dataclasses import dataclass, field, replace
from typing import Iterable, Mapping

import pyarrow as pa
import pyarrow.compute as pc
from tamaththul3d.schemas import ledger as ledger_schema

from tamaththul3d import schemas

STATES = ledger_schema.STATES
ERROR_KINDS = ledger_schema.ERROR_KINDS


class LedgerError(ValueError):
    """Ledger rows that break the ledger's rules (unknown state, duplicated video, wrong shard)."""


def _utcnow() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


@dataclass(frozen=True)
class LedgerRow:
    """One video's ledger entry. `seconds_by_stage`: operator name -> wall seconds spent on this video;
    declared_frames / presented_frames / edit_list / video_codec: what decoding found (`decode_fields`)."""

    video_id: str
    shard: str
    state: str = "pending"
    attempts: int = 0
    error: str | None = None
    error_kind: str | None = None
    frames: int = 0
    seconds_by_stage: Mapping[str, float] = field(default_factory=dict)
    declared_frames: int | None = None
    presented_frames: int | None = None
    edit_list: bool | None = None
    video_codec: str | None = None
    started_at: dt.datetime | None = None
    finished_at: dt.datetime | None = None

    def __post_init__(self) -> None:
        if self.state not in STATES:
            raise LedgerError(f"video {self.video_id!r}: state {self.state!r} is not one of {STATES}")
        if self.error_kind is not None and self.error_kind not in ERROR_KINDS:
            raise LedgerError(f"video {self.video_id!r}: error_kind {self.error_kind!r} is not one of {ERROR_KINDS}")
        if self.state == "failed" and (not self.error or self.error_kind is None):
            raise LedgerError(f"video {self.video_id!r}: a failed row needs an error message and an error_kind "
                              f"({' or '.join(ERROR_KINDS)})")


class ShardLedger:
    """Ledger rows of one shard, kept in memory by the shard's runner and written with `RunDir.write_ledger`.

    Create it with `ShardLedger.new(shard, video_ids)` for a first run, or `ShardLedger.from_table(...)` from the
    rows of a previous attempt (so attempts accumulate across resumes).
    """

    def __init__(self, shard: str, rows: Iterable[LedgerRow]):
        self.shard = shard
        self._rows: dict[str, LedgerRow] = {}
        for row in rows:
            if row.shard != shard:
                raise LedgerError(f"row for video {row.video_id!r} belongs to shard {row.shard!r}, not {shard!r}")
            if row.video_id in self._rows:
                raise LedgerError(f"video {row.video_id!r} appears twice in the ledger of shard {shard!r}")
            self._rows[row.video_id] = row

    @classmethod
    def new(cls, shard: str, video_ids: Iterable[str]) -> "ShardLedger":
        return cls(shard, (LedgerRow(v, shard) for v in video_ids))

    @classmethod
    def from_table(cls, shard: str, table: pa.Table, video_ids: Iterable[str] | None = None) -> "ShardLedger":
        """Rows of `shard` from a (possibly merged) ledger table; `video_ids` not in it are added as pending."""
        rows = [row for row in rows_from_table(table) if row.shard == shard]
        known = {r.video_id for r in rows}
        rows += [LedgerRow(v, shard) for v in (video_ids or ()) if v not in known]
        return cls(shard, rows)

    def __getitem__(self, video_id: str) -> LedgerRow:
        try:
            return self._rows[video_id]
        except KeyError:
            raise KeyError(f"video {video_id!r} is not in the ledger of shard {self.shard!r}") from None

    def __iter__(self):
        return iter(self._rows.values())

    def __len__(self) -> int:
        return len(self._rows)

    def start(self, video_id: str, at: dt.datetime | None = None) -> LedgerRow:
        """Mark `video_id` running; counts one more attempt and clears the previous error."""
        row = self[video_id]
        row = replace(row, state="running", attempts=row.attempts + 1, error=None, error_kind=None,
                      started_at=at or _utcnow(), finished_at=None,
                      **{name: None for name in ledger_schema.DECODE_FIELDS})
        self._rows[video_id] = row
        return row

    def finish(self, video_id: str, frames: int, seconds_by_stage: Mapping[str, float],
               at: dt.datetime | None = None, decode: Mapping[str, object] | None = None) -> LedgerRow:
        """Mark `video_id` done with its frame count, per-operator seconds and decode findings (`decode_fields`)."""
        row = replace(self[video_id], state="done", frames=int(frames),
                      seconds_by_stage={k: float(v) for k, v in seconds_by_stage.items()},
                      finished_at=at or _utcnow(), error=None, error_kind=None, **dict(decode or {}))
        self._rows[video_id] = row
        return row

    def fail(self, video_id: str, error: str, error_kind: str, *, frames: int = 0,
             seconds_by_stage: Mapping[str, float] | None = None, at: dt.datetime | None = None,
             decode: Mapping[str, object] | None = None) -> LedgerRow:
        """Mark `video_id` failed. `error_kind`: "video" (bad input; retried only on request) or "system"
        (worker/infrastructure; always retried on resume). `decode`: what decoding found, where it got that far."""
        row = replace(self[video_id], state="failed", error=str(error), error_kind=error_kind, frames=int(frames),
                      seconds_by_stage=dict(seconds_by_stage or {}), finished_at=at or _utcnow(),
                      **dict(decode or {}))
        self._rows[video_id] = row
        return row

    def to_table(self) -> pa.Table:
        return rows_to_table(self._rows.values())


def decode_fields(findings) -> dict[str, object]:
    """The ledger's decode columns from a `frames.DecodeFindings`."""
    return {"declared_frames": findings.declared_frames, "presented_frames": findings.presented_frames,
            "edit_list": findings.edit_list, "video_codec": (f"{findings.codec}/{findings.pixel_format}"
                                                             if findings.codec else None)}


def _ms(ts: dt.datetime | None) -> dt.datetime | None:
    if ts is None:
        return None
    if ts.tzinfo is None:
        raise LedgerError(f"timestamp {ts!r} has no time zone; ledger timestamps are UTC, pass an aware datetime")
    return ts.astimezone(dt.timezone.utc)


def rows_to_table(rows: Iterable[LedgerRow]) -> pa.Table:
    """Ledger rows -> a table of the declared ledger schema (validated)."""
    rows = list(rows)
    schema = schemas.get(ledger_schema.NAME)
    columns = {
        "video_id": [r.video_id for r in rows],
        "shard": [r.shard for r in rows],
        "state": [r.state for r in rows],
        "attempts": [r.attempts for r in rows],
        "error": [r.error for r in rows],
        "error_kind": [r.error_kind for r in rows],
        "frames": [r.frames for r in rows],
        "seconds_by_stage": [json.dumps(dict(r.seconds_by_stage), sort_keys=True) for r in rows],
        **{name: [getattr(r, name) for r in rows] for name in ledger_schema.DECODE_FIELDS},
        "started_at": [_ms(r.started_at) for r in rows],
        "finished_at": [_ms(r.finished_at) for r in rows],
    }
    table = pa.Table.from_arrays([pa.array(columns[f.name], type=f.type) for f in schema], schema=schema)
    return validate_ledger(table)


def rows_from_table(table: pa.Table) -> list[LedgerRow]:
    """A ledger table -> rows (seconds_by_stage decoded from JSON)."""
    table = validate_ledger(table)
    out = []
    for rec in table.to_pylist():
        rec["seconds_by_stage"] = json.loads(rec["seconds_by_stage"] or "{}")
        out.append(LedgerRow(**rec))
    return out


def validate_ledger(table: pa.Table, shard: str | None = None) -> pa.Table:
    """Check the declared schema, the state/error_kind vocabularies, unique video ids and (if given) the shard.
    A ledger written before the decode fields existed gets them as nulls."""
    declared = schemas.get(ledger_schema.NAME)
    for name in ledger_schema.DECODE_FIELDS:
        if name not in table.schema.names:
            table = table.append_column(declared.field(name), pa.nulls(table.num_rows, declared.field(name).type))
    table = schemas.validate(table, ledger_schema.NAME)
    bad_states = set(pc.unique(table.column("state")).to_pylist()) - set(STATES)
    if bad_states:
        raise LedgerError(f"ledger has unknown state(s) {sorted(bad_states)}; allowed: {STATES}")
    kinds = set(pc.unique(table.column("error_kind")).to_pylist()) - {None}
    if kinds - set(ERROR_KINDS):
        raise LedgerError(f"ledger has unknown error_kind(s) {sorted(kinds - set(ERROR_KINDS))}; "
                          f"allowed: {ERROR_KINDS}")
    if shard is not None:
        others = set(pc.unique(table.column("shard")).to_pylist()) - {shard}
        if others:
            raise LedgerError(f"ledger rows for shard {shard!r} name other shard(s) {sorted(others)}; "
                              "each shard writes only its own rows")
    if pc.count_distinct(table.column("video_id")).as_py() != table.num_rows:
        counts = pc.value_counts(table.column("video_id")).to_pylist()
        dups = sorted(c["values"] for c in counts if c["counts"] > 1)
        raise LedgerError(f"ledger lists video(s) {dups[:5]} more than once; a video belongs to exactly one shard")
    return table


def merge_ledgers(tables: Iterable[pa.Table]) -> pa.Table:
    """One ledger table from per-shard tables, sorted by (shard, video_id); duplicates across shards raise."""
    tables = [validate_ledger(t) for t in tables]
    if not tables:
        return schemas.empty(ledger_schema.NAME)
    merged = pa.concat_tables(tables).combine_chunks()
    merged = merged.sort_by([("shard", "ascending"), ("video_id", "ascending")])
    return validate_ledger(merged)


def state_counts(table: pa.Table) -> dict[str, int]:
    """{state: number of videos} over all STATES (zeros included), for progress reports."""
    counts = {s: 0 for s in STATES}
    for c in pc.value_counts(table.column("state")).to_pylist():
        counts[c["values"]] = c["counts"]
    return counts


def needs_rerun(table: pa.Table, retry_failed: bool) -> pa.ChunkedArray:
    """Boolean per row: the video must run again on resume.

    Pending and running rows (a crashed or never-started attempt) and "system" failures always rerun; "video"
    failures (bad input) rerun only with `retry_failed`.
    """
    state = table.column("state")
    unfinished = pc.is_in(state, pa.array(["pending", "running"]))
    failed = pc.equal(state, "failed")
    kind_video = pc.fill_null(pc.equal(table.column("error_kind"), "video"), False)
    failed_rerun = failed if retry_failed else pc.and_(failed, pc.invert(kind_video))
    return pc.or_(unfinished, failed_rerun)
