"""Phone video as it comes: the codec matrix of `phone_clips` through the decoder, then through one annotate run,
export and verify. Each clip is done with the frame count ffmpeg (a player) shows, or failed with its reason and
a message that says what to do; no other video of the run is lost."""
from __future__ import annotations

import io

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from phone_clips import expected_presented_frames, ffmpeg_exe, make_matrix
from run_fixtures import ledger_by_video, local_ray as local_ray_session, stage_table, synthetic_config
from tamaththul3d.workflow.run import driver
from tamaththul3d.workflow.run.frames import FramesConfig, VideoError, iter_frame_batches, probe_video
from tamaththul3d.workflow.run.rundir import RunDir

pytestmark = pytest.mark.realdata

#: What each failing clip's message must tell the user (the problem and the fix).
FAILURE_WORDS = {"cut": ("cut short", "fetch it again"), "cut_faststart": ("cut short", "fetch it again"),
                 "audio_only": ("no video stream", "give the video file"),
                 "still": ("still image", "give the recording")}


@pytest.fixture(scope="module")
def matrix(tmp_path_factory):
    exe = ffmpeg_exe()
    clips = make_matrix(exe, tmp_path_factory.mktemp("phone") / "videos")
    presented = {vid: expected_presented_frames(exe, c.path) for vid, c in clips.items() if c.expect == "done"}
    return clips, presented


def test_decoder_presents_what_ffmpeg_presents(matrix):
    clips, presented = matrix
    for vid, clip in clips.items():
        stream = iter_frame_batches(clip.path, FramesConfig(batch_size=8), on_truncated="error")
        if clip.expect != "done":
            with pytest.raises(VideoError) as error:
                list(stream)
            assert error.value.reason == clip.expect, (vid, str(error.value))
            assert all(w in str(error.value) for w in FAILURE_WORDS[vid]), (vid, str(error.value))
            continue
        batches = list(stream)
        indices = np.concatenate([b.frame_indices for b in batches])
        times = np.concatenate([b.timestamps_s for b in batches])
        assert stream.decoded_frames == presented[vid] and stream.issue is None, (vid, stream.decoded_frames)
        np.testing.assert_array_equal(indices, np.arange(presented[vid]))
        assert times[0] == pytest.approx(0.0, abs=1e-3) and np.all(np.diff(times) > 0), vid
        findings = stream.findings
        assert findings.presented_frames == presented[vid] and findings.edit_list == clip.edit_list, (vid, findings)
        if clip.edit_list:  # the header counts the stored frames, more than are shown
            assert findings.declared_frames > presented[vid] and findings.discarded_frames > 0, (vid, findings)
        info = probe_video(clip.path)
        assert info.rotation == clip.rotation, vid
        upright = (240, 320) if clip.rotation in (90, 270) else (320, 240)
        assert (info.width, info.height) == upright == (batches[0].original_width, batches[0].original_height)
        assert batches[0].images.shape[1:3] == upright[::-1], vid


def test_timestamps_keep_a_variable_frame_rate_and_60_fps(matrix):
    clips, presented = matrix
    steps = np.diff(np.concatenate([b.timestamps_s for b in iter_frame_batches(clips["vfr"].path, FramesConfig())]))
    # Every fifth source frame was dropped: the step doubles there and nowhere else.
    assert steps.max() == pytest.approx(2 * np.median(steps), rel=0.05)
    assert 0 < np.sum(steps > 1.5 * np.median(steps)) < len(steps) // 3
    steps60 = np.diff(np.concatenate([b.timestamps_s for b in iter_frame_batches(clips["fps60"].path,
                                                                                FramesConfig())]))
    np.testing.assert_allclose(steps60, 1 / 60, atol=2e-3)
    assert presented["fps60"] == 60


@pytest.fixture(scope="module")
def local_ray():
    with local_ray_session("t3d-codec-"):
        yield


@pytest.mark.ray
@pytest.mark.slow
def test_one_run_annotates_exports_and_verifies_the_matrix(tmp_path, matrix, local_ray, standin_model_dir,
                                                           body_model):
    from tamaththul3d.workflow.release.export import export_bundle
    from tamaththul3d.workflow.release.verify import verify_bundle

    clips, presented = matrix
    # Synthetic estimators (pixels decoded for real, estimates generated): the decoder is what is tested here.
    config = synthetic_config(standin_model_dir, synthetic={"min_frames": 200, "max_frames": 200},
                              run={"workers": 2})
    folder = next(iter(clips.values())).path.parent
    summary = driver.annotate([str(folder)], str(tmp_path / "run"), config=config, shard_size=8,
                              progress_stream=io.StringIO())
    failed = {vid for vid, c in clips.items() if c.expect != "done"}
    assert (summary.videos_done, summary.videos_failed) == (len(clips) - len(failed), len(failed)), summary.render()
    assert not summary.system_failures
    rundir = RunDir.open(str(tmp_path / "run"))
    ledger = ledger_by_video(rundir)
    for vid, clip in clips.items():
        row = ledger[vid]
        if clip.expect == "done":
            assert row["state"] == "done" and row["frames"] == presented[vid], (vid, row)
            assert row["presented_frames"] == presented[vid] and row["edit_list"] == clip.edit_list, (vid, row)
        else:
            assert row["state"] == "failed" and row["error"].startswith(f"[{clip.expect}]"), (vid, row)
            assert row["error_kind"] == "video"
    assert ledger["hevc10_trimmed"]["video_codec"] == "hevc/yuv420p10le"
    assert ledger["h264_trimmed"]["declared_frames"] > ledger["h264_trimmed"]["presented_frames"]
    # Trimmed at both ends: fewer frames again, every one of them a presented frame.
    assert presented["h264_trimmed_both_ends"] < presented["h264_trimmed"]
    assert ledger["cut_faststart"]["presented_frames"] > 0  # it decoded part of the way, and says so
    keypoints = stage_table(rundir, "keypoints")
    sizes = {v: (w, h) for v, w, h in zip(*(keypoints.column(c).to_pylist()
                                            for c in ("video_id", "image_width", "image_height")))}
    assert sizes["rot90ccw"] == sizes["rot270ccw"] == (240, 320) and sizes["rot180ccw"] == (320, 240)
    status = driver.run_status(rundir)
    assert status.edit_list_videos == sum(c.edit_list for c in clips.values()) == 3
    assert "with an edit list" in status.render()

    bundle = tmp_path / "bundle"
    export_bundle(str(tmp_path / "run"), bundle, body_model=body_model)
    assert verify_bundle(bundle) == []
    release = pa.concat_tables([pq.read_table(p) for p in sorted((bundle / "data").glob("*.parquet"))])
    vids = release.column("video_id").to_pylist()
    assert {v: vids.count(v) for v in set(vids)} == presented
