"""Live progress without Ray: a worker's cumulative shard reports, the driver's line counting final reports plus
the live ones of running shards (never twice, never a stale attempt), and the ledger's decode columns."""
from __future__ import annotations

import io

import pyarrow as pa

from tamaththul3d.workflow.run.ledger import ShardLedger, rows_from_table, rows_to_table
from tamaththul3d.workflow.run.progress import Progress, ShardProgress


def test_shard_progress_reports_cumulative_counts_at_each_video_and_throttles_frames():
    sent: list[dict] = []
    live = ShardProgress("shard-00000", 2, sent.append, every_s=3600.0)
    live.frames(4)                  # the first report goes out at once
    live.frames(8)                  # then at most every every_s ...
    live.video_finished(10, failed=False)  # ... and at every finished video
    live.frames(3)
    live.video_finished(0, failed=True)
    assert [(r["videos_done"], r["videos_failed"], r["frames"]) for r in sent] == [(0, 0, 4), (1, 0, 10), (1, 1, 10)]
    assert {(r["shard"], r["attempt"]) for r in sent} == {("shard-00000", 2)}


def _line(progress: Progress) -> str:
    return progress.line().split("] ")[1]


def test_progress_counts_live_shards_once_and_ignores_stale_attempts():
    progress = Progress(6, every_s=0.0, stream=io.StringIO())
    assert _line(progress).startswith("0/6 videos (0 failed), 0 frames") and progress.line().endswith("ETA ?")
    progress.started("a", 1)
    progress.started("b", 1)
    progress.live({"a": {"shard": "a", "attempt": 1, "videos_done": 0, "videos_failed": 0, "frames": 5}})
    assert _line(progress).startswith("0/6 videos (0 failed), 5 frames") and progress.line().endswith("ETA ?")
    progress.live({"a": {"shard": "a", "attempt": 1, "videos_done": 1, "videos_failed": 1, "frames": 12},
                   "b": {"shard": "b", "attempt": 1, "videos_done": 1, "videos_failed": 0, "frames": 7}})
    assert _line(progress).startswith("3/6 videos (1 failed), 19 frames") and "ETA ?" not in progress.line()
    # b's worker is lost: its live counts go; a report of the lost attempt arriving late is ignored.
    progress.lost("b")
    progress.started("b", 2)
    progress.live({"b": {"shard": "b", "attempt": 1, "videos_done": 2, "videos_failed": 0, "frames": 20}})
    assert _line(progress).startswith("2/6 videos (1 failed), 12 frames")
    # a's final report replaces its live counts (geometry may fail a video that passed the image stage).
    progress.update({"shard": "a", "videos_done": 2, "videos_failed": 1, "frames": 21})
    progress.live({"a": {"shard": "a", "attempt": 1, "videos_done": 3, "videos_failed": 0, "frames": 30}})
    assert _line(progress).startswith("3/6 videos (1 failed), 21 frames")


def test_ledger_decode_columns_round_trip_and_old_ledgers_read_with_nulls():
    ledger = ShardLedger.new("shard-00000", ["trimmed", "cut"])
    ledger.start("trimmed")
    ledger.finish("trimmed", 38, {"decode": 0.1}, decode={"declared_frames": 65, "presented_frames": 38,
                                                           "edit_list": True, "video_codec": "h264/yuv420p"})
    ledger.start("cut")
    ledger.fail("cut", "[truncated] cut short", "video", decode={"declared_frames": 60, "presented_frames": 31,
                                                                  "edit_list": False, "video_codec": "h264/yuv420p"})
    table = ledger.to_table()
    rows = {r.video_id: r for r in rows_from_table(table)}
    assert (rows["trimmed"].declared_frames, rows["trimmed"].presented_frames, rows["trimmed"].edit_list) == \
        (65, 38, True)
    assert rows["cut"].presented_frames == 31 and rows["cut"].state == "failed"
    # A retry clears what the previous attempt found.
    again = ShardLedger.from_table("shard-00000", table)
    assert again.start("cut").presented_frames is None
    old = table.drop_columns(["declared_frames", "presented_frames", "edit_list", "video_codec"])
    assert [r.edit_list for r in rows_from_table(old)] == [None, None]
    assert rows_to_table(rows_from_table(old)).schema.field("edit_list").type == pa.bool_()
