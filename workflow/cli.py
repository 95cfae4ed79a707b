"""The `tamaththul3d` command line, the project's one entry point (also `python -m tamaththul3d`): a thin layer over
the workflow modules (each command imports what it needs)."""
from __future__ import annotations

import argparse
import json
import logging
import sys
import traceback
from pathlib import Path
from typing import Any


def _add_config(p: argparse.ArgumentParser, help_text: str | None = None) -> None:
    """The one `--config` / `--set` pair every command that takes a configuration shares."""
    p.add_argument("--config", help=help_text or "TOML config file (`tamaththul3d config` prints every key with "
                                                 "its default)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one config key, e.g. --set refine.iterations=20 or --set body_model.path=/m "
                        "(VALUE is read as TOML: 20, 0.5, true, \"text\"; bare words are strings); repeatable")


def parse_overrides(items: list[str]) -> dict[str, dict[str, Any]]:
    """`--set section.key=value` items -> {section: {key: value}}, values read as TOML (bare words: strings)."""
    import tomllib

    from tamaththul3d.workflow.config import ConfigError
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, text = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or not section or not name:
            raise ConfigError(f"--set {item!r}: expected SECTION.KEY=VALUE, e.g. --set refine.iterations=20")
        try:
            value = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()  # a bare word, e.g. --set keypoints.backend=pose_file
        out.setdefault(section, {})[name] = value
    return out


def _config_given(args: argparse.Namespace) -> bool:
    return bool(getattr(args, "config", None) or getattr(args, "set", None))


def _load_config(args: argparse.Namespace):
    from tamaththul3d.workflow.config import load_config
    return load_config(getattr(args, "config", None), parse_overrides(getattr(args, "set", None) or []))


def _body_model_override(args: argparse.Namespace):
    """The [body_model] the user gave (--config / --set), or None: then the run's or bundle's own is used."""
    return _load_config(args).body_model if _config_given(args) else None


def cmd_config(args: argparse.Namespace) -> int:
    from tamaththul3d.workflow.config import defaults_toml
    sys.stdout.write(defaults_toml())
    return 0


def cmd_make_standin_model(args: argparse.Namespace) -> int:
    from tamaththul3d.kinematics.standin import write_standin_model
    path = write_standin_model(Path(args.dir), seed=args.seed)
    print(f"wrote a stand-in SMPL-X model (official file format, not the licensed model) to {path}")
    return 0


def cmd_annotate(args: argparse.Namespace) -> int:
    from tamaththul3d.workflow.run.driver import annotate
    summary = annotate(args.inputs, args.out, config=_load_config(args), address=args.address,
                       shard_size=args.shard_size, workers=args.workers, new_run=args.new_run)
    return 0 if summary.ok else 1


def cmd_resume(args: argparse.Namespace) -> int:
    from tamaththul3d.workflow.run.driver import resume
    config = _load_config(args) if _config_given(args) else None
    summary = resume(args.run_dir, retry_failed=args.retry_failed, address=args.address, workers=args.workers,
                     config=config)
    return 0 if summary.ok else 1


def cmd_status(args: argparse.Namespace) -> int:
    from tamaththul3d.workflow.run.driver import run_status
    status = run_status(args.run_dir)
    if args.json:
        print(json.dumps(status.as_dict(), indent=2, default=str))
    else:
        print(status.render())
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from tamaththul3d.workflow.release.export import export_bundle
    from tamaththul3d.workflow.release.formats import DEFAULT_FORMATS
    formats = tuple(dict.fromkeys(args.format or DEFAULT_FORMATS))
    export_bundle(args.run_dir, args.out, split_by=args.split_by, config=_load_config(args), formats=formats,
                  body_model_config=_body_model_override(args))
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    from tamaththul3d.workflow.release.verify import verify_bundle
    problems = verify_bundle(args.bundle)
    if problems:
        print(f"verify: {len(problems)} problem(s) in {args.bundle}:")
        for p in problems:
            print(f"  - {p}")
        return 1
    print(f"verify: {args.bundle} is consistent (checksums, schemas, rows, MCAP, npz, pose, rrd, glb, bvh, fbx)")
    return 0


def cmd_preview(args: argparse.Namespace) -> int:
    if args.html:
        from tamaththul3d.workflow.tools.html_preview import html_preview
        out = html_preview(args.source, args.video, args.out, video_path=args.video_path, frames=args.frames,
                           max_frames=args.max_frames, body_model_config=_body_model_override(args))
        print(f"preview: wrote {out}")
        return 0
    from tamaththul3d.workflow.tools.preview import preview
    out = preview(args.source, args.video, args.out, video_path=args.video_path, mesh=args.mesh,
                  side_by_side=args.side_by_side, frames=args.frames, png=args.png, max_frames=args.max_frames,
                  body_model_config=_body_model_override(args))
    print(f"preview: wrote {out}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from tamaththul3d.workflow.tools.demo import run_demo
    ok = run_demo(args.out, num_videos=args.videos, seed=args.seed)
    return 0 if ok else 1


def cmd_evaluate(args: argparse.Namespace) -> int:
    from tamaththul3d.workflow.tools.evaluate import evaluate
    evaluate(args.pred, args.gt, out=args.out, mesh=not args.joints_only,
             body_model_config=_load_config(args).body_model)
    return 0


def cmd_op(args: argparse.Namespace) -> int:
    from tamaththul3d.workflow.tools.standalone import run_operator
    inputs = {}
    for item in args.input:
        if "=" not in item:
            raise SystemExit(f"--input expects KEY=PATH (e.g. body=body.parquet), got {item!r}")
        k, v = item.split("=", 1)
        inputs[k] = v
    run_operator(args.name, inputs, args.output, config=_load_config(args))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from tamaththul3d.workflow.release.formats import FORMATS
    ap = argparse.ArgumentParser(prog="tamaththul3d",
                                 description="Sign-language video -> SMPL-X annotations (Tamaththul3D method).")
    ap.add_argument("-v", "--verbose", action="store_true", help="log progress, and show the full traceback of an "
                                                                  "error (otherwise one line)")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("annotate", help="annotate videos into a run directory (local Ray, or --address a cluster)")
    p.add_argument("inputs", nargs="+", help="video files, folders (recursive) or a manifest (.csv/.parquet with "
                                              "video_id, path and optional signer, sentence, split)")
    p.add_argument("--out", required=True, help="run directory: a local path or a URI such as s3://bucket/run")
    _add_config(p)
    p.add_argument("--address", help="join this Ray cluster (default: start a local Ray)")
    p.add_argument("--shard-size", type=int, help="videos per shard (config run.shard_size)")
    p.add_argument("--workers", type=int, help="worker actors (config run.workers)")
    p.add_argument("--new-run", action="store_true", help="replace an existing run directory's plan")
    p.set_defaults(fn=cmd_annotate)

    p = sub.add_parser("resume", help="finish a run: only shards not complete (or failing their checksum)")
    p.add_argument("run_dir")
    p.add_argument("--retry-failed", action="store_true", help="also retry videos that failed on their own")
    _add_config(p, "TOML config: refused unless its annotation settings equal the run's (a changed config needs a "
                   "new run); its [run] section (workers, GPUs) is used")
    p.add_argument("--address", help="join this Ray cluster (default: start a local Ray)")
    p.add_argument("--workers", type=int, help="worker actors (config run.workers)")
    p.set_defaults(fn=cmd_resume)

    p = sub.add_parser("status", help="progress and failures of a run")
    p.add_argument("run_dir")
    p.add_argument("--json", action="store_true")
    p.set_defaults(fn=cmd_status)

    p = sub.add_parser("export", help="pack a run into a release bundle (parquet + MCAP + card + checksums)")
    p.add_argument("run_dir")
    p.add_argument("--out", required=True)
    p.add_argument("--split-by", help="manifest column to split files by (e.g. split)")
    p.add_argument("--format", action="extend", nargs="+", choices=FORMATS, metavar="FORMAT",
                   help=f"one or more of {', '.join(FORMATS)}: `--format npz pose` or `--format npz --format "
                        "pose` (default parquet and mcap; parquet is always written). pose: pose-format files of "
                        "the 2D and 3D joints; rrd: one Rerun recording per video (needs rerun-sdk: pip install -e "
                        "'.[viz]'; --set export.rrd_geometry=skeleton for the skeleton instead of the mesh); glb: "
                        "the skinned, animated avatar as binary glTF 2.0 (Blender, Unity, the browser); bvh: its "
                        "skeleton motion; fbx: the glTF avatar through Blender's FBX exporter (needs bpy: "
                        "scripts/setup.sh makes .venv-blender)")
    _add_config(p)
    p.set_defaults(fn=cmd_export)

    p = sub.add_parser("verify", help="check a bundle: checksums, schemas, rows, every frame once, MCAP")
    p.add_argument("bundle")
    p.set_defaults(fn=cmd_verify)

    p = sub.add_parser("preview", help="render a video's annotation (skeleton or shaded mesh) over its frames, "
                                       "with the hand-source legend and optionally a 3D view")
    p.add_argument("source", help="run directory or bundle")
    p.add_argument("--video", required=True, help="video_id")
    p.add_argument("--out", required=True, help="output .mp4 (with --png: a folder, or a .png for one frame; with "
                                                 "--html: an .html file)")
    p.add_argument("--video-path", help="the source video (default: the manifest's path)")
    p.add_argument("--mesh", action="store_true", help="the shaded, depth-ordered SMPL-X mesh (body, hands, face) "
                                                       "instead of the skeleton")
    p.add_argument("--side-by-side", action="store_true", help="the 3D view beside the overlay")
    p.add_argument("--frames", metavar="A:B", help="frame_index range, A included, B excluded (0:100, 10:, :50), "
                                                   "or one frame N")
    p.add_argument("--png", action="store_true", help="write single frames as PNG instead of an mp4")
    p.add_argument("--html", action="store_true", help="write one self-contained web page (--out X.html): the "
                                                       "animated glTF avatar next to the video on one timeline, "
                                                       "with the hand source per frame; opens offline in a browser")
    p.add_argument("--max-frames", type=int, help="render only the first N frames (of the range)")
    _add_config(p, "TOML config whose [body_model] to use (default: the run's or bundle's own)")
    p.set_defaults(fn=cmd_preview)

    p = sub.add_parser("demo", help="the whole workflow on a generated synthetic corpus, with its accuracy table")
    p.add_argument("--out", required=True)
    p.add_argument("--videos", type=int, default=12)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(fn=cmd_demo)

    p = sub.add_parser("evaluate", help="compare two smoothed-schema tables (prediction vs ground truth)")
    p.add_argument("--pred", required=True)
    p.add_argument("--gt", required=True)
    p.add_argument("--out", help="write the report as JSON")
    p.add_argument("--joints-only", action="store_true", help="skip the full-mesh PA-MPVPE (fast)")
    _add_config(p, "TOML config whose [body_model] to use")
    p.set_defaults(fn=cmd_evaluate)

    p = sub.add_parser("op", help="run one geometry operator over parquet files")
    p.add_argument("name", choices=["align", "refine", "smooth"])
    p.add_argument("--input", action="append", default=[], metavar="KEY=PATH")
    p.add_argument("--output", required=True)
    _add_config(p)
    p.set_defaults(fn=cmd_op)

    p = sub.add_parser("make-standin-model", help="write a generated stand-in SMPL-X model in the official format")
    p.add_argument("dir")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(fn=cmd_make_standin_model)

    p = sub.add_parser("config", help="print every config key with its default, as TOML")
    p.set_defaults(fn=cmd_config)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from tamaththul3d.workflow.config import ConfigError
    from tamaththul3d.workflow.run.lock import LockHeldError
    from tamaththul3d.workflow.run.rundir import RunDirError
    try:
        return args.fn(args)
    except (ConfigError, FileNotFoundError, ValueError, KeyError, RunDirError, LockHeldError) as e:
        # Expected user errors: one clear line; -v shows where it came from.
        if args.verbose:
            traceback.print_exc(file=sys.stderr)
        print(f"tamaththul3d {args.command}: error: {e}", file=sys.stderr)
        return 2
