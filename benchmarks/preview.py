"""Time of `tamaththul3d preview --mesh --side-by-side` on a 100-frame 320x240 clip (issue 14: under 20 s).

    python benchmarks/preview.py            # a short table
    python benchmarks/preview.py --json     # one JSON object
    python benchmarks/preview.py --frames 100 --width 320 --height 240 --repeats 1 --cli

The clip is a synthetic signing sequence (synthetic.motion, seed 0) in a finished run directory, with a real
source mp4 of the same size (noise frames) so decoding is in the figure; the body model is the generated stand-in
(10475 vertices, 20730 faces, the official SMPL-X vertex count). Figures:
- seconds / frames_per_s: wall time of the whole `preview()` call (rows read, smplx mesh forward, two z-buffer
  passes per frame (overlay and 3D view), shading, legend, mp4 encoding), best of `--repeats`;
- skeleton_seconds: the same call without --mesh (the skeleton overlay), for scale;
- with --cli, cli_seconds: `python -m tamaththul3d preview RUN --video vid000 --out X --mesh --side-by-side` end
  to end in a fresh process (interpreter start and imports included: torch, smplx and the config's imports cost
  several seconds on their own), and cli_one_frame_seconds: the same with --frames 0:1 (that fixed cost);
- rasterize_ms: median wall time of one z-buffer pass over the overlay of one frame; covered_px its coverage;
- load_average_1min: the machine's load when it ran (2 shared cores: figures scale with it).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
LIMIT_S = 20.0


def _fixtures():
    import importlib.util

    spec = importlib.util.spec_from_file_location("bundle_fixtures", ROOT / "tests" / "workflow" / "bundle_fixtures.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("bundle_fixtures", module)
    spec.loader.exec_module(module)
    return module


def run(frames: int = 100, width: int = 320, height: int = 240, repeats: int = 1,
        cli: bool = False) -> dict[str, object]:
    import cv2

    fx = _fixtures()
    fx.IMAGE_W, fx.IMAGE_H = width, height  # smoothed_table reads these module globals
    from tamaththul3d.kinematics.body_model import load_body_model
    from tamaththul3d.kinematics.standin import write_standin_model
    from tamaththul3d.workflow.release.export import mesh_vertices, smplx_parameters
    from tamaththul3d.workflow.release.projection import project_rows
    from tamaththul3d.workflow.tools import raster
    from tamaththul3d.workflow.tools.preview import load_video_rows, preview

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        write_standin_model(tmp / "model", seed=0)
        body_model = load_body_model(tmp / "model")
        run_dir = fx.make_run_dir(tmp / "run", videos=1, shard_size=1, frames=frames, failed=())
        video = tmp / "run" / "videos" / "vid000.mp4"
        video.parent.mkdir(parents=True, exist_ok=True)
        writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), fx.FPS, (width, height))
        rng = np.random.default_rng(0)
        for _ in range(frames):
            writer.write(rng.integers(0, 255, (height, width, 3), dtype=np.uint8))
        writer.release()

        def timed(**kw) -> float:
            best = float("inf")
            for _ in range(repeats):
                start = time.perf_counter()
                preview(run_dir.base, "vid000", tmp / "p.mp4", body_model=body_model, **kw)
                best = min(best, time.perf_counter() - start)
            return best

        mesh_s = timed(mesh=True, side_by_side=True)
        skeleton_s = timed(side_by_side=True)
        out = cv2.VideoCapture(str(tmp / "p.mp4"))
        written = int(out.get(cv2.CAP_PROP_FRAME_COUNT))
        out.release()

        cli_figures = {}
        if cli:
            import subprocess

            for key, extra in (("cli_seconds", []), ("cli_one_frame_seconds", ["--frames", "0:1"])):
                command = [sys.executable, "-m", "tamaththul3d", "preview", run_dir.base, "--video", "vid000",
                           "--out", str(tmp / "cli.mp4"), "--mesh", "--side-by-side", *extra,
                           "--set", f"body_model.path={tmp / 'model'}"]
                start = time.perf_counter()
                subprocess.run(command, check=True, capture_output=True)
                cli_figures[key] = round(time.perf_counter() - start, 3)
        table, _ = load_video_rows(run_dir.base, "vid000")
        sample = table.slice(0, 10)
        params = smplx_parameters(sample)
        uv, depth = project_rows(mesh_vertices(body_model, params), params)
        faces = np.asarray(body_model.faces)
        times, covered = [], []
        for i in range(sample.num_rows):
            start = time.perf_counter()
            r = raster.rasterize(uv[i], depth[i], faces, width, height)
            times.append(time.perf_counter() - start)
            covered.append(int(r.mask.sum()))
    return {
        "frames": frames, "width": width, "height": height, "frames_written": written,
        "vertices": int(body_model.num_vertices), "faces": int(len(faces)),
        "seconds": round(mesh_s, 3), "frames_per_s": round(frames / mesh_s, 2),
        "under_limit": mesh_s < LIMIT_S, "limit_s": LIMIT_S,
        "skeleton_seconds": round(skeleton_s, 3), **cli_figures,
        "rasterize_ms": round(1000 * statistics.median(times), 2), "covered_px": int(np.median(covered)),
        "load_average_1min": round(os.getloadavg()[0], 2), "cpus": os.cpu_count(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--cli", action="store_true", help="also time the command line end to end")
    args = parser.parse_args(argv)
    result = run(args.frames, args.width, args.height, args.repeats, args.cli)
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:>20}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
