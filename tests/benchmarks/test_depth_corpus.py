"""benchmarks/depth_corpus.py: the depth table's ratio bias against a known truth, and one tiny seed end to end."""
from __future__ import annotations


import numpy as np
import pyarrow as pa

from benchmark_modules import load_benchmark

def _vec3(values: np.ndarray) -> pa.Array:
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1), pa.float32()), 3)


def test_ratio_bias_is_the_hand_over_head_ratio_against_the_truths():
    """Hands 2 % farther relative to the head than the truth on one video side, exact elsewhere."""
    from tamaththul3d.kinematics.skeleton import HEAD, L_WRIST, R_WRIST

    bench = load_benchmark("depth_corpus")
    rng = np.random.default_rng(0)
    n = 20
    joints = np.zeros((n, 55, 3))
    joints[..., 2] = rng.uniform(1.5, 2.5, (n, 55))
    head = joints[:, HEAD] * 1.1                               # the table's head: 10 % off, as is every hand
    left, right = joints[:, L_WRIST] * 1.1, joints[:, R_WRIST] * 1.1
    left[:10, 2] *= 1.02                                       # video "a", left side: +2 % against the head
    table = pa.table({"video_id": ["a"] * 10 + ["b"] * 10, "head_position_m": _vec3(head),
                      "left_hand_position_m": _vec3(left), "right_hand_position_m": _vec3(right)})
    out = bench.ratio_bias(table, joints)
    np.testing.assert_allclose(out["mean"], 2.0 / 4, atol=1e-4)        # one of four video sides
    np.testing.assert_allclose(out["mean_abs"], 2.0 / 4, atol=1e-4)
    np.testing.assert_allclose(out["per_frame_std"], 0.0, atol=1e-4)


def test_one_small_seed_end_to_end(body_model):
    bench = load_benchmark("depth_corpus")
    out = bench.seed_figures(body_model, 3, 1, 40, {"default": {}, "no_passes": {"depth": {"precision_passes": 0}}})
    assert out["videos_with_cuts"] in (0, 1)
    for label in ("default", "no_passes"):
        errors = out[label]["wrist_depth_error_mm"]
        assert set(errors) == {"refined", "smoothed"}
        assert all(np.isfinite(v) and v > 0 for stage in errors.values() for v in stage.values())
        assert len(out[label]["refined_focal_error_percent"]) == 1
