"""`tamaththul3d demo`: the whole workflow on a generated corpus, ending with an accuracy table against the truth."""
import io
import json

import pytest

from tamaththul3d.workflow.tools.demo import run_demo

pytestmark = [pytest.mark.ray, pytest.mark.slow]


def test_demo_annotates_exports_verifies_and_scores(tmp_path):
    out = io.StringIO()
    ok = run_demo(tmp_path / "demo", num_videos=3, seed=3, frames_per_video=(20, 30), stream=out)
    text = out.getvalue()
    assert ok, text
    for step in ("[1/5]", "[2/5]", "[3/5]", "[4/5]", "[5/5]"):
        assert step in text
    report = json.loads((tmp_path / "demo" / "accuracy.json").read_text())
    assert report["frames_pred_only"] == 0 and report["frames_gt_only"] == 0 and report["frames_matched"] > 0
    # The chain recovers the synthetic truth well: the hands come from the (accurate) hand estimator.
    pa_mpvpe = report["pa_mpvpe_mm"]
    assert pa_mpvpe["left_hand"] < 10 and pa_mpvpe["right_hand"] < 10, pa_mpvpe
    assert report["broken_wrist_rate"] == 0
    assert (tmp_path / "demo" / "bundle" / "SHA256SUMS").is_file()
    # The release carries each hand's contact class, joined from the run's hand_depth stage.
    import pyarrow.parquet as pq
    rows = pq.read_table(sorted((tmp_path / "demo" / "bundle" / "data").glob("*.parquet"))[0])
    for side in ("left", "right"):
        classes = rows.column(f"{side}_hand_contact")
        assert classes.null_count == 0 and set(classes.to_pylist()) <= {"none", "face", "hand", "body"}
