"""benchmarks/decode_4k.py end to end at a small size: the clip it makes is HEVC 10-bit portrait, every frame
goes through the worker, and the figures it prints are there and consistent."""
from __future__ import annotations


import pytest

from benchmark_modules import load_benchmark
from shared_data import clip_path, realvideo_marks

SOURCE = clip_path("selfie_signing")

pytestmark = realvideo_marks(("selfie_signing",))


def test_decode_4k_benchmark_small(tmp_path):
    pytest.importorskip("imageio_ffmpeg", reason="pip install -e '.[dev]': its ffmpeg makes the clip")
    bench = load_benchmark("decode_4k")
    out = bench.main(["--width", "216", "--height", "288", "--loops", "1", "--out", str(tmp_path), "--json"])
    assert out["video"] == "216x288 hevc yuv420p10le, 58 frames" and out["frames"] == 58 and not out["failures"]
    assert out["processed_size"] == "216x288"  # smaller than frames.max_side: not resized
    assert out["decode_fps"] > 0 and out["end_to_end_fps"] > 0 and out["peak_rss_mb"] >= out["rss_after_setup_mb"]
