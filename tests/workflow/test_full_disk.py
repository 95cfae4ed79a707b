"""A full disk under the run directory (a small tmpfs, mounted by root): the shards that cannot be written fail
as system errors naming "No space left on device", nothing written is lost, and a resume after space is freed
completes the run, whose bundle then verifies."""
from __future__ import annotations

import io
import os
import subprocess
from pathlib import Path

import pytest

from run_fixtures import (
    assert_every_frame_once, frames_of, local_ray as local_ray_session, synthetic_config, synthetic_uris)
from tamaththul3d.workflow.run import driver
from tamaththul3d.workflow.run.rundir import RunDir

pytestmark = [pytest.mark.ray, pytest.mark.slow,
              pytest.mark.skip_ok_in_ci("mounting a tmpfs needs root (CAP_SYS_ADMIN); CI runs as root")]


@pytest.fixture
def small_disk(tmp_path):
    mount = tmp_path / "disk"
    mount.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mount)], capture_output=True,
                         text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {res.stderr.strip()}")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=False)


@pytest.fixture(scope="module")
def local_ray():
    with local_ray_session("t3d-disk-"):
        yield


def _fill(folder: Path, leave: int) -> Path:
    """Write a ballast file until the file system is full, then give back `leave` bytes (room for the run's lock
    and ledgers, not for its stage tables)."""
    ballast = folder / "ballast.bin"
    with open(ballast, "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 4096)
        except OSError:
            pass
    os.truncate(ballast, max(0, ballast.stat().st_size - leave))
    return ballast


def test_full_disk_fails_shards_as_system_then_resume_completes(small_disk, tmp_path, local_ray, standin_model_dir,
                                                                body_model):
    from tamaththul3d.workflow.release.export import export_bundle
    from tamaththul3d.workflow.release.verify import verify_bundle

    config = synthetic_config(standin_model_dir, run={"workers": 2, "max_system_retries": 1})
    uris = synthetic_uris(4, frames=12)
    out = small_disk / "run"
    driver.plan_run(list(uris.values()), str(out), config=config.replace(run={"shard_size": 2}))
    ballast = _fill(small_disk, leave=48 << 10)
    summary = driver.resume(str(out), progress_stream=io.StringIO())
    assert not summary.ok and sorted(summary.system_failures) == ["shard-00000", "shard-00001"]
    assert all("No space left on device" in why for why in summary.system_failures.values()), summary.render()
    assert RunDir.open(str(out)).manifest().num_rows == 4  # the plan survived
    ballast.unlink()
    again = driver.resume(str(out), progress_stream=io.StringIO())
    assert again.ok and again.videos_done == 4, again.render()
    assert_every_frame_once(RunDir.open(str(out)), {v: frames_of(u) for v, u in uris.items()})
    bundle = tmp_path / "bundle"
    export_bundle(str(out), bundle, body_model=body_model)
    assert verify_bundle(bundle) == []
