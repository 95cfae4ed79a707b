"""ledger: per-video state of a run, written by the runner (never by operators), one file per shard."""
import pyarrow as pa

from . import declare
from ._fields import scalar

NAME = "ledger"
#: The fields of decode findings; a ledger written before they existed reads with them null.
DECODE_FIELDS = ("declared_frames", "presented_frames", "edit_list", "video_codec")
STATES = ("pending", "running", "done", "failed")
ERROR_KINDS = ("video", "system")
SCHEMA = declare(NAME, [
    scalar("video_id", pa.string()),
    scalar("shard", pa.string()),
    scalar("state", pa.string(), convention="|".join(STATES)),
    scalar("attempts", pa.int32(), doc="how many times the video's shard was attempted"),
    scalar("error", pa.string(), nullable=True, doc="what went wrong and how to fix it, for failed videos"),
    scalar("error_kind", pa.string(), nullable=True,
           convention="|".join(ERROR_KINDS) + ": video errors are not retried unless --retry-failed"),
    scalar("frames", pa.int32(), doc="frames annotated"),
    scalar("seconds_by_stage", pa.string(), convention="JSON object operator -> seconds"),
    # What decoding found (workflow/run/frames.py DecodeFindings; schema 1.3.0): null where the video never opened.
    scalar("declared_frames", pa.int32(), nullable=True, unit="frame",
           doc="frames the container's header declares (a stored-sample count, or an estimate for some containers); "
               "null where it declares none"),
    scalar("presented_frames", pa.int32(), nullable=True, unit="frame",
           doc="frames the container presents and that decoded, what a player shows (before frames.stride and "
               "max_frames); fewer than declared_frames where an edit list hides stored frames"),
    scalar("edit_list", pa.bool_(), nullable=True,
           doc="true where the container presents fewer frames than it stores: an edit list (a trim without "
               "re-encoding) hides stored frames, which were decoded only as references"),
    scalar("video_codec", pa.string(), nullable=True, convention="FFmpeg decoder name / pixel format",
           doc="e.g. h264/yuv420p, hevc/yuv420p10le"),
    scalar("started_at", pa.timestamp("ms", tz="UTC"), nullable=True),
    scalar("finished_at", pa.timestamp("ms", tz="UTC"), nullable=True),
])
