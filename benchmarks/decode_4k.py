"""A 4K portrait HEVC 10-bit phone recording through one shard worker: frames/s end to end and peak RSS.

    python benchmarks/decode_4k.py            # 2160x2880 HEVC 10-bit, 116 frames
    python benchmarks/decode_4k.py --json --estimators default

Makes the clip with the ffmpeg binary of the `imageio-ffmpeg` wheel (dev extra) from the shared portrait selfie
clip (../shared/data/videos/selfie_signing.mp4, 540x720), upscaled 4x with bicubic filtering, looped to
`--loops` passes, encoded with libx265 (yuv420p10le, tagged hvc1 in .mov, as phones write it). Then:
- decode: `FrameStream` alone (threaded decoding, one swscale pass to the processed size, rotation), frames/s;
- end to end: `ShardWorker.run_shard`, the code path of every local and Ray worker, on the clip: decoding, the
  image operators, the geometry operators, the stage tables and the ledger written. `--estimators synthetic`
  (default) uses the synthetic estimators, which ignore pixels, so the figure is the workflow's own (decode,
  resize, operators' bookkeeping, writing); `--estimators default` runs the embedded default estimators
  (MediaPipe) on the downscaled frames.
A thread samples the process's RSS every 0.1 s. Prints ONE JSON object: frames, decode_fps, end_to_end_fps,
peak_rss_mb (the whole worker process: models, decoder, batches), processed size and the 1-minute load average
(the machine's other load distorts the figures; compare on a quiet machine).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "../shared/data/videos/selfie_signing.mp4"

sys.path.insert(0, str(Path(__file__).resolve().parent))
from long_video import RssSampler  # noqa: E402  (one peak-RSS sampler for the benchmarks)


def make_clip(path: Path, width: int, height: int, loops: int) -> float:
    """Encode the 4K clip; returns the seconds it took."""
    import imageio_ffmpeg
    if not SOURCE.exists():
        raise SystemExit(f"the shared clip {SOURCE.resolve()} is absent (../shared/data next to the project root)")
    t0 = time.perf_counter()
    cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-nostdin", "-hide_banner", "-loglevel", "error", "-y",
           "-stream_loop", str(loops - 1), "-i", str(SOURCE), "-vf", f"scale={width}:{height}:flags=bicubic",
           "-c:v", "libx265", "-preset", "ultrafast", "-pix_fmt", "yuv420p10le", "-tag:v", "hvc1",
           "-x265-params", "log-level=error", "-an", str(path)]
    subprocess.run(cmd, check=True, timeout=1800)
    return time.perf_counter() - t0


def measure(video: Path, work: Path, estimators: str) -> dict:
    import psutil

    from tamaththul3d.kinematics.standin import write_standin_model
    from tamaththul3d.workflow.config import load_config
    from tamaththul3d.workflow.run.frames import iter_frame_batches
    from tamaththul3d.workflow.run.plan import expand_inputs, manifest_rows, plan_manifest
    from tamaththul3d.workflow.run.rundir import RunDir
    from tamaththul3d.workflow.run.runner import ShardWorker

    write_standin_model(work / "model")
    sampler = RssSampler(every_s=0.1)
    sampler.start()
    t0 = time.perf_counter()
    stream = iter_frame_batches(video, load_config())
    shape = None
    for batch in stream:
        shape = batch.images.shape[1:3]
    decode_s = time.perf_counter() - t0
    overrides: dict = {"body_model": {"path": str(work / "model"), "allow_standin": True}}
    if estimators == "synthetic":
        overrides.update({s: {"backend": "synthetic"} for s in ("keypoints", "detect", "body", "hand", "face")})
        # The synthetic estimators generate a ground truth as long as the clip (a real file declares no length).
        overrides["synthetic"] = {"min_frames": stream.decoded_frames, "max_frames": stream.decoded_frames}
    config = load_config(overrides=overrides)
    rundir = RunDir.create(str(work / "run"), plan_manifest(expand_inputs([str(video)]), 1),
                           {"config": config.to_dict(), "config_hash": config.hash(), "code_version": "benchmark",
                            "body_model": {}, "estimators": {}})
    worker = ShardWorker(config)
    worker.setup()
    rss_setup = psutil.Process().memory_info().rss
    (shard,) = rundir.shards()
    t0 = time.perf_counter()
    report = worker.run_shard(rundir, shard, manifest_rows(rundir.manifest(), shard))
    wall = time.perf_counter() - t0
    sampler.stop.set()
    sampler.join()
    peak = max(sampler.peak, psutil.Process().memory_info().rss)
    info = stream.info
    return {
        "video": f"{info.width}x{info.height} {info.codec} {info.pixel_format}, {stream.decoded_frames} frames",
        "estimators": estimators, "frames": report.frames, "videos_done": report.videos_done,
        "failures": report.failures, "processed_size": f"{shape[1]}x{shape[0]}" if shape else None,
        "decode_fps": round(stream.decoded_frames / decode_s, 2),
        "end_to_end_fps": round(report.frames / wall, 2), "end_to_end_seconds": round(wall, 2),
        "operator_seconds": {k: round(v, 2) for k, v in report.operator_seconds.items()},
        "rss_after_setup_mb": round(rss_setup / 2**20, 1), "peak_rss_mb": round(peak / 2**20, 1),
        "cpus": os.cpu_count(), "load_average_1min": round(os.getloadavg()[0], 2),
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--width", type=int, default=2160)
    ap.add_argument("--height", type=int, default=2880)
    ap.add_argument("--loops", type=int, default=2, help="passes over the 58-frame source clip")
    ap.add_argument("--estimators", choices=("synthetic", "default"), default="synthetic")
    ap.add_argument("--out", help="work folder (default: a temporary one)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    work = Path(args.out or tempfile.mkdtemp(prefix="t3d-4k-"))
    work.mkdir(parents=True, exist_ok=True)
    video = work / f"portrait_{args.width}x{args.height}_hevc10.mov"
    encode_s = make_clip(video, args.width, args.height, args.loops)
    result = {**measure(video, work, args.estimators), "encode_seconds": round(encode_s, 1), "work_dir": str(work)}
    print(json.dumps(result, indent=None if args.json else 2))
    return result


if __name__ == "__main__":
    sys.exit(0 if main()["videos_done"] == 1 else 1)
