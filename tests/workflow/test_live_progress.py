"""Live progress on a real Ray cluster (ray.cluster_utils.Cluster: a head without CPUs and one 1-CPU worker
node): during a one-shard run of 12 videos the driver's line moves video by video, frames count before the first
video finishes, and `status` shows the running counts while the run's lock is held."""
from __future__ import annotations

import io
import os
import re
import tempfile
import threading
import time
from pathlib import Path

import pytest

from run_fixtures import ray_environment, synthetic_config, synthetic_uris
from tamaththul3d.workflow.run import driver, scheduler
from tamaththul3d.workflow.run.progress import LIVE_PROGRESS_NAME

pytestmark = [pytest.mark.ray, pytest.mark.slow]
LINE = re.compile(r"\] (\d+)/(\d+) videos \((\d+) failed\), (\d+) frames;.*ETA (\S+)")


@pytest.fixture(scope="module")
def cluster():
    tmp = Path(tempfile.mkdtemp(prefix="t3d-live-"))
    saved = dict(os.environ)
    os.environ.update(ray_environment(tmp))  # before Ray starts: its processes (and workers) inherit it
    import ray
    from ray.cluster_utils import Cluster
    ray_tmp = str(tmp / "ray")
    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "temp_dir": ray_tmp}, enable_token_auth=False)
    c.add_node(num_cpus=1, temp_dir=ray_tmp)
    c.wait_for_nodes()
    yield c
    ray.shutdown()
    c.shutdown()
    os.environ.clear()
    os.environ.update(saved)


class Lines(io.StringIO):
    """A progress stream that keeps each line with the time it was written."""

    def __init__(self):
        super().__init__()
        self.timed: list[tuple[float, str]] = []

    def write(self, text: str) -> int:
        self.timed += [(time.monotonic(), line) for line in text.splitlines() if line]
        return super().write(text)


def test_one_shard_of_12_videos_moves_the_line_video_by_video(tmp_path, cluster, standin_model_dir):
    assert scheduler.LIVE_POLL_S < 0.75
    # 16-18 frames in batches of 4 at 0.25 s per batch: 1-1.25 s per video, one shard on one worker. A video's
    # frames are reported from its first batch on, 0.75 s or more before it finishes: longer than the driver's
    # poll interval (scheduler.LIVE_POLL_S), so the line shows them.
    config = synthetic_config(standin_model_dir, frames={"batch_size": 4},
                              body={"backend": "python", "plugin": "run_fixtures:PacedBody"}, run={"workers": 1})
    uris = synthetic_uris(12, frames=16)
    out = tmp_path / "run"
    stream = Lines()
    statuses: list[str] = []
    done = threading.Event()

    def poll_status() -> None:  # `tamaththul3d status` while the driver runs
        while not done.wait(0.3):
            try:
                status = driver.run_status(str(out))
            except Exception:  # noqa: BLE001 - the run directory is not created yet
                continue
            if status.live is not None:
                statuses.append(status.render())

    poller = threading.Thread(target=poll_status, daemon=True)
    poller.start()
    try:
        summary = driver.annotate(list(uris.values()), str(out), config=config, shard_size=12,
                                  address=cluster.address, progress_stream=stream, progress_every_s=0.1)
    finally:
        done.set()
        poller.join()
    assert summary.ok and summary.shards_total == 1 and summary.videos_done == 12
    parsed = [(t, *LINE.search(line).groups()) for t, line in stream.timed if LINE.search(line)]
    videos = [int(v) for _, v, total, _, _, _ in parsed if total == "12"]
    below = sorted({v for v in videos if v < 12})
    assert len(below) >= 4 and below[0] == 0, videos  # 0 and at least three values between it and the end
    assert videos == sorted(videos), "the count never goes back"
    # Frames are counted while the first video is still decoding.
    assert any(v == "0" and int(frames) > 0 for _, v, _, _, frames, _ in parsed), stream.getvalue()
    # The ETA appears once videos have finished, before the shard does.
    assert any(eta != "?" and 0 < int(v) < 12 for _, v, _, _, _, eta in parsed), stream.getvalue()
    final = parsed[-1]
    assert final[1:5] == ("12", "12", "0", str(sum(int(u.split("frames=")[1].split("&")[0])
                                                    for u in uris.values())))
    # `status` from the run directory moved within the shard too.
    running = sorted({int(m.group(1)) for s in statuses for m in re.finditer(r"running now .*?: (\d+)/12", s)})
    assert len([v for v in running if v < 12]) >= 2, statuses[-3:]
    assert (out / LIVE_PROGRESS_NAME).exists()
