"""Time and size of the animation exports on a real clip, and the glTF mesh's distance to smplx.

    python benchmarks/animation_export.py                    # annotates ../shared/data/videos/asl_wrong_what.mp4
    python benchmarks/animation_export.py --run RUN --video asl_wrong_what --json
    python benchmarks/animation_export.py --run RUN --model-dir /path/to/models   # the official SMPLX_NEUTRAL.npz

Figures (floors: each command <= 10 s, GLB <= 20 MB for 100 frames):
- export_cli_s: `tamaththul3d export RUN --out X --format glb --format bvh` end to end in a fresh process
  (interpreter start and imports included); export_s: the same `export_bundle` call in this process;
  cli_import_s: a fresh interpreter importing the export module alone (torch, roma, pyarrow: the part of the
  command's time that the export does not control);
- preview_cli_s / preview_s: `tamaththul3d preview RUN --video ID --html --out X.html`, likewise;
- glb_bytes, glb_frames, glb_mb_per_100_frames (the synthetic fixture at exactly 100 frames), bvh_bytes,
  html_bytes; verify_problems: what `verify` finds in the bundle (0 expected);
- mesh_max_mm / mesh_p99_mm: over every frame, the largest and 99th-percentile vertex distance between the glTF
  (read with pygltflib and skinned independently, tests/workflow/animation_fixtures.py) and smplx's forward for
  the same frame, with the body model of --model-dir (default: the run's, here the generated stand-in);
  skin_max_mm: the same against smplx with its pose correctives switched off (what glTF skinning can express);
- annotate_s: the time to annotate the clip when --run is not given (not a floor);
- load_average_1min: the machine's load when it ran (2 shared cores: figures scale with it).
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

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CLIP = ROOT.parent / "shared" / "data" / "videos" / "asl_wrong_what.mp4"
LIMIT_S, LIMIT_MB_PER_100 = 10.0, 20.0


def _tests_module(name: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, ROOT / "tests" / "workflow" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(name, module)
    spec.loader.exec_module(module)
    return module


def _cli(*args: str) -> float:
    started = time.perf_counter()
    subprocess.run([sys.executable, "-m", "tamaththul3d", *args], check=True, capture_output=True, text=True,
                   env={**os.environ, "RAY_AUTH_MODE": "disabled"})
    return time.perf_counter() - started


def mesh_distances(glb: Path, rows, body_model) -> dict[str, float]:
    """Vertex distances (mm) between the glTF, skinned independently, and smplx for every frame."""
    import smplx
    import torch

    from tamaththul3d.workflow.release.export import smplx_parameters
    fixtures = _tests_module("animation_fixtures")
    params = {k: v for k, v in smplx_parameters(rows).items() if k != "camera_weak_perspective"}
    layer = smplx.SMPLX(str(body_model.path), use_pca=False, flat_hand_mean=False, num_betas=10,
                        num_expression_coeffs=10, batch_size=len(rows))
    tensors = {k: torch.from_numpy(np.array(v)) for k, v in params.items()}
    with torch.no_grad():
        full = layer(**tensors).vertices.numpy()
        layer.posedirs.zero_()
        skin_only = layer(**tensors).vertices.numpy()
    got = np.stack([fixtures.glb_posed_vertices(glb, i) for i in range(len(rows))])
    full_mm = np.linalg.norm(got - full, axis=-1) * 1000
    return {"mesh_max_mm": float(full_mm.max()), "mesh_p99_mm": float(np.percentile(full_mm, 99)),
            "skin_max_mm": float((np.linalg.norm(got - skin_only, axis=-1) * 1000).max())}


def synthetic_glb_mb_per_100_frames(tmp: Path, body_model) -> float:
    from tamaththul3d.workflow.release.export import export_bundle
    run = _tests_module("bundle_fixtures").make_run_dir(tmp / "synthetic", videos=1, shard_size=1, frames=100,
                                                        failed=())
    summary = export_bundle(run.base, tmp / "synthetic-bundle", formats=("parquet", "glb"), body_model=body_model)
    return next(v for k, v in summary.files.items() if k.endswith(".glb")) / 1e6


def run(run_dir: str | None, video: str, model_dir: str | None) -> dict[str, object]:
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from tamaththul3d.kinematics.body_model import BodyModelConfig, body_model_for
    from tamaththul3d.workflow.release.export import export_bundle
    from tamaththul3d.workflow.release.verify import verify_bundle
    from tamaththul3d.workflow.tools.html_preview import html_preview
    figures: dict[str, object] = {"video": video}
    sets = ["--set", f"body_model.path={model_dir}"] if model_dir else []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if run_dir is None:
            run_dir = str(tmp / "run")
            figures["annotate_s"] = _cli("annotate", str(CLIP), "--out", run_dir, "--workers", "1")
        started = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import tamaththul3d.workflow.release.export"], check=True)
        figures["cli_import_s"] = time.perf_counter() - started
        figures["export_cli_s"] = _cli("export", run_dir, "--out", str(tmp / "cli-bundle"), "--format", "glb",
                                       "--format", "bvh", *sets)
        figures["preview_cli_s"] = _cli("preview", run_dir, "--video", video, "--html", "--out",
                                        str(tmp / "cli.html"), *sets)
        body_model = body_model_for(BodyModelConfig(path=model_dir) if model_dir else None)
        started = time.perf_counter()
        summary = export_bundle(run_dir, tmp / "bundle", formats=("parquet", "glb", "bvh"), body_model=body_model)
        figures["export_s"] = time.perf_counter() - started
        started = time.perf_counter()
        page = html_preview(run_dir, video, tmp / "page.html", body_model=body_model)
        figures["preview_s"] = time.perf_counter() - started
        manifest = pq.read_table(tmp / "bundle" / "manifest.parquet").to_pylist()[0]
        rows = pq.read_table(tmp / "bundle" / manifest["data_file"])
        rows = rows.filter(pc.equal(rows.column("video_id"), manifest["video_id"]))
        figures.update(glb_bytes=summary.files[manifest["glb_file"]], glb_frames=rows.num_rows,
                       bvh_bytes=summary.files[manifest["bvh_file"]], html_bytes=page.stat().st_size,
                       glb_mb_per_100_frames=synthetic_glb_mb_per_100_frames(tmp, body_model),
                       verify_problems=len(verify_bundle(tmp / "bundle")), body_model=body_model.identity)
        figures.update(mesh_distances(tmp / "bundle" / manifest["glb_file"], rows, body_model))
    figures["load_average_1min"] = os.getloadavg()[0]
    figures["within_floors"] = bool(max(figures["export_cli_s"], figures["preview_cli_s"]) <= LIMIT_S
                                    and figures["glb_mb_per_100_frames"] <= LIMIT_MB_PER_100
                                    and figures["verify_problems"] == 0)
    return figures


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", help="a finished run directory (default: annotate the clip first)")
    ap.add_argument("--video", default="asl_wrong_what", help="its video id")
    ap.add_argument("--model-dir", help="SMPLX_NEUTRAL.npz or its folder (default: the run's body model)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.run is None and not CLIP.is_file():
        raise SystemExit(f"{CLIP} not found: pass --run RUN --video ID of a finished run")
    figures = run(args.run, args.video, args.model_dir)
    if args.json:
        print(json.dumps(figures, indent=1))
        return
    for key, value in figures.items():
        print(f"{key:>24}: {value:.3f}" if isinstance(value, float) else f"{key:>24}: {value}")


if __name__ == "__main__":
    main()
