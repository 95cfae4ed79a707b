"""`preview --html`: one self-contained web page per video that plays the avatar next to the source video.

The page holds everything it needs, so it opens from disk, by e-mail or on a static host with no network and no
Python: the video's glTF avatar (workflow.release.glb_writer, base64), the source video when it is readable
(base64, played by the browser's own decoder), three.js and its GLTFLoader (vendored at build time from the npm
package `three`, see `three_dir`; the ES modules go in as data: URLs through an import map, their relative imports
rewritten to import-map names), and per frame the timestamp and the left/right hand source.

One timeline: a slider over the frames, and the video when there is one; moving either seeks the avatar to that
frame's timestamp (the glTF animation runs on the video's own timestamps). The 3D view looks from the video's
camera (the origin of the glTF frame) towards the signer, with the vertical field of view of the rows' focal
length. The legend shows the frame's hand sources in the colours of the mp4 preview (preview.SOURCE_BGR).

For tests and automation the page exposes `window.preview`: `ready` (the model is loaded), `frames`,
`seekFrame(i)` (returns a promise resolved once frame i is drawn) and `frame` (the frame shown).
"""
from __future__ import annotations

import base64
import json
import os
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tamaththul3d.workflow.release.export import smplx_parameters
from tamaththul3d.workflow.release.glb_writer import glb_bytes, glb_document
from tamaththul3d.workflow.release.rig import video_rig
from tamaththul3d.workflow.tools.preview import PreviewError, hand_sources, source_color
from tamaththul3d.workflow.tools.html_page import PAGE_TEMPLATE

if TYPE_CHECKING:
    from tamaththul3d.kinematics.body_model import BodyModelConfig

#: Where the npm package `three` is looked for: $TAMATHTHUL3D_THREE_DIR, else .vendor/node_modules/three in the
#: source tree (scripts/setup-animation.sh installs it there with npm).
ENV_THREE_DIR = "TAMATHTHUL3D_THREE_DIR"
THREE_VERSION = "0.187.0"
INSTALL_HINT = f"npm install --prefix .vendor three@{THREE_VERSION}  (or set ${ENV_THREE_DIR} to a `three` folder)"
#: The modules the page imports, by import-map name -> path inside the package.
ENTRY_MODULES = {"three": "build/three.module.js",
                 "three/addons/loaders/GLTFLoader.js": "examples/jsm/loaders/GLTFLoader.js"}
_IMPORT = re.compile(r"""(\bfrom\s*|\bimport\s*)(['"])([^'"]+)\2""")
_VIDEO_TYPES = {".mp4": "video/mp4", ".m4v": "video/mp4", ".webm": "video/webm", ".mov": "video/mp4",
                ".ogv": "video/ogg"}


def three_dir() -> Path:
    """The `three` npm package folder; PreviewError with the npm command when it is not there."""
    env = os.environ.get(ENV_THREE_DIR)
    folder = Path(env) if env else Path(__file__).resolve().parents[2] / ".vendor" / "node_modules" / "three"
    if not (folder / ENTRY_MODULES["three"]).is_file():
        raise PreviewError(f"preview --html needs three.js from the npm registry, not found at {folder}; install "
                           f"it with: {INSTALL_HINT}")
    return folder


def vendored_import_map(package: Path) -> dict[str, str]:
    """{import-map name: data: URL} of the entry modules and every module they import relatively (transitively).

    A module inside a data: URL has no base URL, so each relative specifier ("./three.core.js") is rewritten to
    the name of the module it resolves to ("three/build/three.core.js"), which the map then defines."""
    names = {path: name for name, path in ENTRY_MODULES.items()}
    todo, sources = list(ENTRY_MODULES.values()), {}
    while todo:
        path = todo.pop()
        if path in sources:
            continue
        text = (package / path).read_text(encoding="utf-8")

        def rewrite(match: re.Match, here: str = path) -> str:
            specifier = match[3]
            if not specifier.startswith("."):
                return match[0]
            target = os.path.normpath(os.path.join(os.path.dirname(here), specifier)).replace(os.sep, "/")
            names.setdefault(target, f"three/{target}")
            todo.append(target)
            return f"{match[1]}{match[2]}{names[target]}{match[2]}"

        sources[path] = _IMPORT.sub(rewrite, text)
    return {names[path]: "data:text/javascript;base64," + base64.b64encode(text.encode()).decode()
            for path, text in sources.items()}


def _page_data(table: Any, intrinsics: dict[str, float]) -> dict[str, Any]:
    left, right = hand_sources(table, "left"), hand_sources(table, "right")

    def css(value: str | None) -> str:
        b, g, r = source_color(value)
        return f"rgb({r},{g},{b})"

    return {"video_id": table.column("video_id")[0].as_py(), "frames": table.num_rows,
            "frame_index": table.column("frame_index").to_pylist(),
            "times": table.column("timestamp_s").to_numpy().astype(float).tolist(),
            "left_source": left, "right_source": right,
            "colors": {str(s): css(s) for s in sorted({str(v) for v in left + right})},
            "width": int(table.column("image_width")[0].as_py()), "height": int(table.column("image_height")[0].as_py()),
            "intrinsics": intrinsics}


def camera_intrinsics(table: Any, rig: Any, camera: str) -> dict[str, float]:
    """The pinhole the 3D view renders with, so the avatar lands where the video shows the signer: fx, fy, cx, cy
    (px) and the frame's width, height. camera: the run's `body.camera`. A perspective run's rows carry it
    (`camera_focal_px`, `camera_principal_px`, medians over the video). A weak-perspective row maps a point to
    u = s x + tx, which is the pinhole f = s z, principal point (tx, ty) at the pelvis depth z."""
    from tamaththul3d.workflow.release.projection import camera_arrays

    width, height = float(table.column("image_width")[0].as_py()), float(table.column("image_height")[0].as_py())
    cams = camera_arrays(table, camera)
    if camera == "perspective":
        focal, principal = cams["camera_focal_px"], cams["camera_principal_px"]
    else:
        weak = cams["camera_weak_perspective"]                   # (T, 3): s px/m, tx px, ty px
        pelvis_depth = -rig.root_positions[:, 2]                 # metres ahead of the camera (y-up frame: -z)
        focal = np.repeat((weak[:, 0] * pelvis_depth)[:, None], 2, axis=1)
        principal = weak[:, 1:]
    fx, fy = np.nanmedian(focal, axis=0)
    cx, cy = np.nanmedian(principal, axis=0)
    return {"fx": float(fx), "fy": float(fy), "cx": float(cx), "cy": float(cy), "width": width, "height": height}


def build_page(table: Any, body_model: Any, video_path: str | None = None, camera: str = "weak_perspective") -> str:
    """The HTML text of one video's page. table: its release / smoothed rows (one video, frame order);
    video_path: the source video to embed (left out when None or unreadable); camera: the run's `body.camera`."""
    rig = video_rig(body_model, table, smplx_parameters(table))
    glb = glb_bytes(*glb_document(rig, body_model))
    intrinsics = camera_intrinsics(table, rig, camera)
    video_tag = ""
    if video_path and Path(video_path).is_file():
        kind = _VIDEO_TYPES.get(Path(video_path).suffix.lower(), "video/mp4")
        data = base64.b64encode(Path(video_path).read_bytes()).decode()
        video_tag = f'<video id="video" muted playsinline src="data:{kind};base64,{data}"></video>'
    replacements = {
        "__IMPORT_MAP__": json.dumps({"imports": vendored_import_map(three_dir())}),
        "__PAGE_DATA__": json.dumps(_page_data(table, intrinsics)).replace("</", "<\\/"),
        "__GLB_BASE64__": base64.b64encode(glb).decode(),
        "__VIDEO__": video_tag or '<div id="video" class="novideo">no source video</div>',
        "__TITLE__": str(rig.video_id).replace("<", "&lt;"),
    }
    return re.sub("|".join(map(re.escape, replacements)), lambda m: replacements[m[0]], PAGE_TEMPLATE)


def html_preview(source: str | Path, video_id: str, out: str | Path, video_path: str | None = None, *,
                 body_model: Any = None, body_model_config: "BodyModelConfig | None" = None,
                 frames: Any = None, max_frames: int | None = None) -> Path:
    """Write the page of `video_id` from `source` (a run directory or bundle) to `out` (an .html file); returns
    it. video_path: the source video (default: the manifest's path); frames / max_frames as `preview.preview`."""
    from tamaththul3d.workflow.tools.preview import preview_rows, source_camera_model
    out = Path(out)
    if out.suffix.lower() not in (".html", ".htm"):
        raise PreviewError(f"--out {out}: preview --html writes one .html file; give a path ending in .html")
    table, manifest_path, body_model = preview_rows(source, video_id, frames, max_frames, body_model,
                                                    body_model_config)
    page = build_page(table, body_model, video_path or manifest_path, camera=source_camera_model(source))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(page, encoding="utf-8")
    return out
