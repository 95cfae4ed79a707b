"""Preview a video's annotation: the source frames under the shaded SMPL-X mesh (or the skeleton), as mp4 or PNGs.

`preview(source, video_id, out)` reads the video's rows from a run directory (its `smoothed` stage) or from a
release bundle and renders, per row:
- the overlay: the original frame (decoded from `video_path`, default the manifest's path, when the file is
  readable; otherwise a blank canvas of the frame's size) with, by default, the skeleton of the project's forward
  kinematics, or with `mesh=True` the full SMPL-X mesh (body, hands and face; smplx forward) shaded and
  depth-ordered by a CPU z-buffer (workflow.tools.raster). Both are projected with the row's own release camera
  through `workflow.release.projection.project_rows`, the one projection the release documents, so what you see
  is what the numbers say;
- with `side_by_side=True`, a square 3D panel beside it: the same skeleton or mesh from a fixed viewpoint
  (orthographic, turned `VIEW_YAW_DEG` about the camera's vertical axis, centred and scaled once per video);
- a legend: the frame, the left/right hand source of the frame (`left_hand_source` / `right_hand_source`: hand
  estimator, interpolated, body fallback, ... any value the table holds), and a key with one colour per distinct
  source value of the video. In mesh mode each hand is tinted with its frame's source colour.
Written with cv2.VideoWriter (mp4v) at the video's frame rate (1 / median frame interval), or one PNG per frame.

Speed (benchmarks/preview.py): the mesh forward runs batched once per video; a frame costs two z-buffer passes
over the ~21k triangles (overlay and 3D panel) and the shading.
"""
from __future__ import annotations

import hashlib
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from tamaththul3d.kinematics.skeleton import (HEAD, JAW, L_EYE, L_WRIST, LEFT_HAND_JOINTS, R_EYE, R_WRIST,
                                              RIGHT_HAND_JOINTS, SMPLX_PARENTS)

from tamaththul3d.workflow.release.export import FINAL_TABLE, MANIFEST_NAME, forward_joints, smplx_parameters
from tamaththul3d.workflow.release.projection import camera_arrays, project_rows
from tamaththul3d.workflow.release.projection import project_weak_perspective  # noqa: F401 (public name, kept)
from tamaththul3d.workflow.tools import raster

if TYPE_CHECKING:
    from tamaththul3d.kinematics.body_model import BodyModelConfig

log = logging.getLogger(__name__)

VIEW_YAW_DEG = 35.0
BACKGROUND_BGR = (40, 40, 40)
PANEL_BGR = (25, 25, 25)
LEFT_BGR = (60, 180, 255)    # the subject's left side (orange)
RIGHT_BGR = (255, 160, 60)   # the subject's right side (blue)
CENTRE_BGR = (120, 230, 120)
MESH_BGR = (200, 200, 200)
#: Mesh colours per region (BGR, 0..1): body, face/head. Hands take their frame's hand-source colour.
BODY_COLOR = (0.78, 0.74, 0.70)
FACE_COLOR = (0.62, 0.72, 0.90)
#: Colours (BGR) of the hand-source values the pipeline writes; any other value gets a stable colour of its own.
SOURCE_BGR = {
    "hand_estimator": (90, 200, 90),     # green: the hand estimator saw the hand
    "interpolated": (40, 210, 230),      # yellow: filled in between estimator frames
    "body_fallback": (60, 90, 240),      # red: the body estimator's own hand (paper's fallback)
    "missing": (150, 150, 150),          # grey: neither (rest pose)
}
#: Opacity of the mesh over the video frame.
MESH_ALPHA = 0.8
_FOURCC = "mp4v"


class PreviewError(ValueError):
    """The video cannot be previewed (unknown video id, no rows, an empty frame range, an unwritable output)."""


def source_color(value: str | None) -> tuple[int, int, int]:
    """BGR colour of a hand-source value: SOURCE_BGR's, else a stable colour derived from the name."""
    if value in SOURCE_BGR:
        return SOURCE_BGR[value]
    digest = hashlib.sha1(str(value).encode()).digest()
    return tuple(int(60 + d % 170) for d in digest[:3])  # type: ignore[return-value]


def _side_colors(parents: Sequence[int] = SMPLX_PARENTS) -> list[tuple[int, int, int]]:
    from tamaththul3d.kinematics.skeleton import SMPLX_JOINT_NAMES
    return [LEFT_BGR if n.startswith("left") else RIGHT_BGR if n.startswith("right") else CENTRE_BGR
            for n in SMPLX_JOINT_NAMES[:len(parents)]]


def view_transform(points: np.ndarray, pelvis: np.ndarray, size: int,
                   yaw_deg: float = VIEW_YAW_DEG) -> tuple[np.ndarray, np.ndarray, float]:
    """The 3D panel's fixed orthographic view of a video: (centre (3,) m, rotation (3, 3), scale px/m).

    points: (T, N, 3) metres, camera frame (what must fit: joints, or mesh vertices); pelvis: (T, 3) metres.
    A panel point is p' = R (p - centre); its pixel is p'[:2] * scale + size / 2 and p'[2] its depth. R turns
    `yaw_deg` about the camera's y axis (down), so "up" stays up; the centre is the video's mean pelvis and the
    scale fits the whole video into 90% of the panel.
    """
    yaw = np.deg2rad(yaw_deg)
    rot = np.array([[np.cos(yaw), 0.0, np.sin(yaw)], [0.0, 1.0, 0.0], [-np.sin(yaw), 0.0, np.cos(yaw)]])
    centre = np.asarray(pelvis, np.float64).reshape(-1, 3).mean(axis=0)
    turned = (np.asarray(points, np.float64) - centre) @ rot.T
    finite = turned[np.isfinite(turned).all(-1)]
    extent = np.abs(finite[:, :2]).max() if finite.size else 1.0
    return centre, rot, 0.45 * size / max(extent, 1e-3)


def view_points(joints: np.ndarray, size: int, yaw_deg: float = VIEW_YAW_DEG) -> np.ndarray:
    """Pixels of the 3D panel for every frame (see `view_transform`, fitted to the joints).

    joints: (T, J, 3) metres, camera frame. Returns (T, J, 2) pixels of the panel (x right, y down).
    """
    centre, rot, scale = view_transform(joints, joints[:, 0], size, yaw_deg)
    return ((np.asarray(joints, np.float64) - centre) @ rot.T)[..., :2] * scale + size / 2.0


def draw_skeleton(image: np.ndarray, pixels: np.ndarray, parents: Sequence[int] = SMPLX_PARENTS,
                  radius: int = 2, thickness: int = 2) -> np.ndarray:
    """Draw bones (lines parent -> child) then joints (filled circles) in place. image: (H, W, 3) uint8 BGR;
    pixels: (J, 2) float pixel coordinates; non-finite joints are skipped. Returns `image`."""
    import cv2

    colors = _side_colors(parents)
    pts = np.round(np.nan_to_num(pixels, nan=-1e6)).astype(np.int64).clip(-32768, 32767)
    ok = np.isfinite(pixels).all(-1)
    for j, p in enumerate(parents):
        if p >= 0 and ok[j] and ok[p]:
            cv2.line(image, tuple(int(v) for v in pts[p]), tuple(int(v) for v in pts[j]), colors[j], thickness,
                     cv2.LINE_AA)
    for j in range(len(parents)):
        if ok[j]:
            cv2.circle(image, tuple(int(v) for v in pts[j]), radius, colors[j], -1, cv2.LINE_AA)
    return image


# ---- the shaded mesh -------------------------------------------------------------------------------------------

def vertex_regions(lbs_weights: np.ndarray) -> np.ndarray:
    """Region of each vertex by its dominant skinning joint: 0 body, 1 face/head, 2 left hand, 3 right hand.

    lbs_weights: (V, 55) the body model's skinning weights. The wrist joints count as hand (they carry the palm).
    """
    dominant = np.asarray(lbs_weights).argmax(axis=1)
    region = np.zeros(len(dominant), np.int64)
    region[np.isin(dominant, [HEAD, JAW, L_EYE, R_EYE])] = 1
    region[np.isin(dominant, [L_WRIST, *LEFT_HAND_JOINTS])] = 2
    region[np.isin(dominant, [R_WRIST, *RIGHT_HAND_JOINTS])] = 3
    return region


def mesh_colors(regions: np.ndarray, left_source: str | None, right_source: str | None) -> np.ndarray:
    """(V, 3) BGR colours in [0, 1] of one frame: body and face fixed, each hand its frame's source colour."""
    palette = np.array([BODY_COLOR, FACE_COLOR, np.array(source_color(left_source)) / 255.0,
                        np.array(source_color(right_source)) / 255.0])
    return palette[regions]


def render_mesh(screen: np.ndarray, depth: np.ndarray, normals: np.ndarray, faces: np.ndarray,
                colors: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Shade one mesh into a `height` x `width` image.

    screen: (V, 2) pixels; depth: (V,) larger = farther; normals: (V, 3) unit vertex normals in the frame the
    depth is taken in (`raster.vertex_normals` of the camera-frame vertices; turned with the view for the 3D
    panel); faces: (F, 3); colors: (V, 3) in [0, 1]. Returns (image (H, W, 3) float in [0, 1], mask (H, W) bool).
    """
    r = raster.rasterize(screen, depth, faces, width, height)
    return raster.shade(r, faces, normals, colors), r.mask


def composite(frame_bgr: np.ndarray, shaded: np.ndarray, mask: np.ndarray, alpha: float = MESH_ALPHA) -> np.ndarray:
    """frame (H, W, 3) uint8 with the shaded mesh (H, W, 3) in [0, 1] blended in where `mask`; a new array."""
    out = frame_bgr.astype(np.float32)
    a = (mask.astype(np.float32) * alpha)[..., None]
    out = out * (1.0 - a) + shaded.astype(np.float32) * 255.0 * a
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


# ---- the legend ------------------------------------------------------------------------------------------------

def draw_legend(image: np.ndarray, label: str, left_source: str | None, right_source: str | None,
                sources: Sequence[str]) -> np.ndarray:
    """In place: the frame label and this frame's hand sources at the top left, and the key of every source
    value of the video (`sources`, one colour swatch each) at the bottom left. Returns `image`."""
    import cv2

    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.38
    white = (235, 235, 235)

    def text(s: str, x: int, y: int, color=white) -> None:
        cv2.putText(image, s, (x, y), font, scale, (0, 0, 0), 3, cv2.LINE_AA)  # dark halo: legible on any frame
        cv2.putText(image, s, (x, y), font, scale, color, 1, cv2.LINE_AA)

    def swatch(x: int, y: int, color) -> None:
        cv2.rectangle(image, (x, y - 8), (x + 9, y + 1), color, -1)
        cv2.rectangle(image, (x, y - 8), (x + 9, y + 1), (0, 0, 0), 1)

    text(label, 6, 14)
    for row, (side, value) in enumerate((("L hand", left_source), ("R hand", right_source))):
        y = 30 + 14 * row
        swatch(6, y, source_color(value))
        text(f"{side}: {value}", 20, y)
    h = image.shape[0]
    for row, value in enumerate(reversed(list(sources))):
        y = h - 6 - 14 * row
        swatch(6, y, source_color(value))
        text(value, 20, y)
    return image


def render_frame(frame_bgr: np.ndarray | None, width: int, height: int, pixels: np.ndarray, view: np.ndarray | None,
                 label: str, vertices_px: np.ndarray | None = None, *, mesh_overlay: tuple | None = None,
                 mesh_view: tuple | None = None, left_source: str | None = None, right_source: str | None = None,
                 sources: Sequence[str] = ()) -> np.ndarray:
    """One preview frame, (height, width, 3) uint8 BGR, or (height, width + height, 3) with the 3D panel.

    frame_bgr: (height, width, 3) source frame or None (blank canvas); pixels: (J, 2) reprojected joints;
    view: (J, 2) joints in the panel's pixels (`view_points`), or None for no panel; vertices_px: optional (V, 2)
    reprojected vertices drawn as dots (a cheap look at the mesh); mesh_overlay / mesh_view: (shaded, mask) from
    `render_mesh` for the overlay and the panel: when given, the shaded mesh replaces the skeleton.
    left_source / right_source / sources: the legend (see `draw_legend`); no legend when `sources` is empty.
    """
    import cv2

    if frame_bgr is None:
        left = np.full((height, width, 3), BACKGROUND_BGR, np.uint8)
    else:
        left = frame_bgr if frame_bgr.shape[:2] == (height, width) else cv2.resize(frame_bgr, (width, height))
        left = np.ascontiguousarray(left, dtype=np.uint8).copy()
    if mesh_overlay is not None:
        left = composite(left, *mesh_overlay)
    else:
        if vertices_px is not None:
            v = np.round(vertices_px[np.isfinite(vertices_px).all(-1)]).astype(np.int64)
            v = v[(v[:, 0] >= 0) & (v[:, 0] < width) & (v[:, 1] >= 0) & (v[:, 1] < height)]
            left[v[:, 1], v[:, 0]] = MESH_BGR
        draw_skeleton(left, pixels)
    if sources:
        draw_legend(left, label, left_source, right_source, sources)
    if view is None and mesh_view is None:
        return left
    right = np.full((height, height, 3), PANEL_BGR, np.uint8)
    if mesh_view is not None:
        right = composite(right, *mesh_view, alpha=1.0)
    else:
        draw_skeleton(right, view)
    cv2.putText(right, "3D view" if sources else label, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (220, 220, 220), 1,
                cv2.LINE_AA)
    return np.concatenate([left, right], axis=1)


# ---- reading the rows and frames -------------------------------------------------------------------------------

def load_video_rows(source: str | Path, video_id: str) -> tuple[pa.Table, str | None]:
    """The rows of `video_id` (smoothed or release schema) and the manifest's video path (None for a bundle).

    source: a release bundle folder (has manifest.parquet with data_file) or a run directory (local or URI).
    """
    src = Path(str(source))
    if (src / MANIFEST_NAME).is_file() and (src / "data").is_dir():
        index = pq.read_table(src / MANIFEST_NAME)
        rows = index.filter(pc.equal(index.column("video_id"), video_id))
        if rows.num_rows == 0:
            raise PreviewError(f"video {video_id!r} is not in bundle {src}; its videos are listed in "
                               f"{src / MANIFEST_NAME}")
        table = pq.read_table(src / rows.column("data_file")[0].as_py(), filters=[("video_id", "=", video_id)])
        return table, None
    from tamaththul3d.workflow.run.rundir import RunDir

    rd = RunDir.open(str(source))
    manifest = rd.manifest()
    rows = manifest.filter(pc.equal(manifest.column("video_id"), video_id))
    if rows.num_rows == 0:
        raise PreviewError(f"video {video_id!r} is not in the manifest of {rd.uri}")
    stage = rd.read_stage(FINAL_TABLE, rows.column("shard")[0].as_py())
    table = stage.filter(pc.equal(stage.column("video_id"), video_id))
    return table, rows.column("path")[0].as_py()


def _read_frames(video_path: str | None, frame_indices: np.ndarray) -> Iterator[np.ndarray | None]:
    """Yield the decoded BGR frame (or None) for each of the sorted `frame_indices`, reading sequentially."""
    import cv2

    cap = None
    if video_path is not None and Path(video_path).is_file():
        cap = cv2.VideoCapture(str(video_path))
        if not cap.isOpened():
            log.warning("cannot decode %s; previewing on a blank canvas", video_path)
            cap = None
    elif video_path is not None:
        log.warning("source video %s not found; previewing on a blank canvas", video_path)
    position, frame = -1, None
    for index in frame_indices.tolist():
        while cap is not None and position < index:
            ok, frame = cap.read()
            if not ok:
                cap.release()
                cap, frame = None, None
                break
            position += 1
        yield frame if position == index else None
    if cap is not None:
        cap.release()


def _source_config(source: str | Path) -> dict[str, Any]:
    """The run config a run directory (run.json) or a bundle (provenance.json) was annotated with ({} if none)."""
    import json

    src = Path(str(source))
    try:
        if (src / "provenance.json").is_file():
            return json.loads((src / "provenance.json").read_text()).get("run", {}).get("config") or {}
        from tamaththul3d.workflow.run.rundir import RunDir
        if RunDir.is_run(str(source)):
            return RunDir.open(str(source)).run_info().get("config") or {}
    except (OSError, ValueError):
        pass
    return {}


def source_camera_model(source: str | Path) -> str:
    """The camera model ([body] camera) the rows of a run or bundle were made with; the paper's weak perspective
    when the source records none (an older run)."""
    return (_source_config(source).get("body") or {}).get("camera") or "weak_perspective"


def source_body_model_config(source: str | Path) -> "BodyModelConfig":
    """The [body_model] section a run directory (run.json) or a bundle (provenance.json) was annotated with;
    the defaults when neither records one."""
    from tamaththul3d.kinematics.body_model import BodyModelConfig

    section = _source_config(source).get("body_model") or {}
    return BodyModelConfig(**{k: v for k, v in section.items() if k in BodyModelConfig.__dataclass_fields__})


def parse_frame_range(text: str | None) -> tuple[int | None, int | None]:
    """`A:B` -> (A, B): frame_index A included, B excluded, either side may be empty (`10:`, `:50`); a single
    number `N` is the one frame N. None -> (None, None)."""
    if text is None or not str(text).strip():
        return None, None
    text = str(text).strip()
    try:
        if ":" not in text:
            n = int(text)
            return n, n + 1
        a, b = text.split(":", 1)
        return (int(a) if a.strip() else None), (int(b) if b.strip() else None)
    except ValueError:
        raise PreviewError(f"--frames {text!r}: expected A:B (frame_index A included, B excluded; e.g. 0:100, "
                           "10:, :50) or a single frame index") from None


def select_rows(table: pa.Table, frames: str | tuple[int | None, int | None] | None,
                max_frames: int | None = None) -> pa.Table:
    """The rows whose frame_index lies in `frames` (see `parse_frame_range`), then at most `max_frames` of them."""
    lo, hi = parse_frame_range(frames) if not isinstance(frames, tuple) else frames
    if lo is not None or hi is not None:
        idx = table.column("frame_index").to_numpy()
        keep = np.ones(len(idx), bool)
        if lo is not None:
            keep &= idx >= lo
        if hi is not None:
            keep &= idx < hi
        if not keep.any():
            raise PreviewError(f"no rows with frame_index in [{lo}, {hi}); the video has frames "
                               f"{int(idx.min())}..{int(idx.max())}" if len(idx) else "the video has no rows")
        table = table.filter(pa.array(keep))
    if max_frames:
        table = table.slice(0, max_frames)
    return table


def hand_sources(table: pa.Table, side: str) -> list[str | None]:
    """The `<side>_hand_source` value of every row (None per row when the table has no such column)."""
    name = f"{side}_hand_source"
    return table.column(name).to_pylist() if name in table.schema.names else [None] * table.num_rows


# ---- rendering -------------------------------------------------------------------------------------------------

def render_video_frames(table: pa.Table, body_model: Any, *, video_path: str | None = None, mesh: bool = False,
                        side_by_side: bool = False, label: str = "",
                        camera: str = "weak_perspective") -> Iterator[tuple[int, np.ndarray]]:
    """Yield (frame_index, image BGR uint8) for every row of one video's `table` (smoothed / release schema)."""
    params = smplx_parameters(table)
    joints, _glob = forward_joints(body_model, params)
    cameras = camera_arrays(table, camera)  # the run's camera model: what the release documents
    pixels, _ = project_rows(joints, cameras)
    width = int(table.column("image_width")[0].as_py())
    height = int(table.column("image_height")[0].as_py())
    left_src, right_src = hand_sources(table, "left"), hand_sources(table, "right")
    sources = sorted({s for s in left_src + right_src if s is not None})
    frames = table.column("frame_index").to_numpy()
    view = None
    if mesh:
        from tamaththul3d.workflow.release.export import mesh_vertices
        vertices = mesh_vertices(body_model, params)                 # (T, V, 3) metres, camera frame
        screen, depth = project_rows(vertices, cameras)               # (T, V, 2) px, (T, V) m
        faces = np.asarray(body_model.faces, np.int64)
        regions = vertex_regions(body_model.lbs_weights)
        if side_by_side:
            centre, rot, scale = view_transform(vertices, joints[:, 0], height)
    elif side_by_side:
        view = view_points(joints, height)
    for i, frame in enumerate(_read_frames(video_path, frames)):
        text = f"{label} frame {frames[i]}".strip()
        overlay = mesh_view = None
        if mesh:
            colors = mesh_colors(regions, left_src[i], right_src[i])
            normals = raster.vertex_normals(vertices[i], faces)
            overlay = render_mesh(screen[i], depth[i], normals, faces, colors, width, height)
            if side_by_side:
                turned = (vertices[i] - centre) @ rot.T
                mesh_view = render_mesh(turned[:, :2] * scale + height / 2.0, turned[:, 2], normals @ rot.T, faces,
                                        colors, height, height)
        yield int(frames[i]), render_frame(
            frame, width, height, pixels[i], None if view is None else view[i], text, mesh_overlay=overlay,
            mesh_view=mesh_view, left_source=left_src[i], right_source=right_src[i], sources=sources or ["(none)"])



def preview_rows(source: str | Path, video_id: str, frames: str | None, max_frames: int | None, body_model: Any,
                 body_model_config: Any) -> tuple[pa.Table, str | None, Any]:
    """(the video's selected release rows, the video path its manifest names, the body model) for a preview of
    `video_id` in a run or bundle: the model given, else the one the source was made with."""
    table, manifest_path = load_video_rows(source, video_id)
    if table.num_rows == 0:
        raise PreviewError(f"video {video_id!r} has no rows in {source} (failed or not annotated yet)")
    table = select_rows(table, frames, max_frames)
    if body_model is None:
        from tamaththul3d.kinematics.body_model import body_model_for
        body_model = body_model_for(body_model_config or source_body_model_config(source))
    return table, manifest_path, body_model

def preview(source: str | Path, video_id: str, out: str | Path, video_path: str | None = None, *,
            body_model: Any = None, body_model_config: "BodyModelConfig | None" = None, mesh: bool = False,
            side_by_side: bool = False, frames: str | tuple[int | None, int | None] | None = None,
            png: bool = False, max_frames: int | None = None) -> Path:
    """Render the preview of `video_id` from `source` (run directory or bundle); returns what was written.

    out: an .mp4 file; with `png=True` a folder that receives `<video>_<frame_index:06d>.png` per frame (or, when
    exactly one frame is selected and `out` ends in .png, that file). video_path: the source video (default: the
    run manifest's path; a bundle has none: blank canvas). body_model: a loaded BodyModel (default:
    `body_model_config`, else the run's or bundle's own [body_model], through `kinematics.body_model.body_model_for`).
    mesh: the shaded SMPL-X mesh instead of the skeleton. side_by_side: the 3D panel beside the overlay.
    frames: "A:B" (frame_index A included, B excluded) or (A, B); max_frames: at most the first N of those rows.
    `source` may be a URI: a run directory is read in place, a bundle through a temporary local copy.
    """
    import cv2

    from tamaththul3d.workflow.release.remote import is_remote, readable_bundle
    from tamaththul3d.workflow.run.rundir import RunDir
    if is_remote(source) and not RunDir.is_run(str(source)):
        with readable_bundle(source) as local:
            return preview(local, video_id, out, video_path, body_model=body_model,
                           body_model_config=body_model_config, mesh=mesh, side_by_side=side_by_side,
                           frames=frames, png=png, max_frames=max_frames)
    table, manifest_path, body_model = preview_rows(source, video_id, frames, max_frames, body_model,
                                                    body_model_config)
    images = render_video_frames(table, body_model, video_path=video_path or manifest_path, mesh=mesh,
                                 side_by_side=side_by_side, label=video_id, camera=source_camera_model(source))
    out = Path(out)
    if png:
        single = table.num_rows == 1 and out.suffix.lower() == ".png"
        folder = out.parent if single else out
        folder.mkdir(parents=True, exist_ok=True)
        from tamaththul3d.workflow.release.export import safe_file_stem
        stem = safe_file_stem(video_id)
        for frame_index, image in images:
            path = out if single else folder / f"{stem}_{frame_index:06d}.png"
            if not cv2.imwrite(str(path), image):
                raise PreviewError(f"OpenCV cannot write {path}; choose a writable folder")
        return out
    if out.suffix.lower() == ".png":
        raise PreviewError(f"--out {out} is a PNG path: add --png (single frames), or give an .mp4 path")
    ts = table.column("timestamp_s").to_numpy()
    fps = float(1.0 / np.median(np.diff(ts))) if len(ts) > 1 else 30.0
    width = int(table.column("image_width")[0].as_py())
    height = int(table.column("image_height")[0].as_py())
    out.parent.mkdir(parents=True, exist_ok=True)
    size = (width + height if side_by_side else width, height)
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*_FOURCC), fps, size)
    if not writer.isOpened():
        raise PreviewError(f"OpenCV cannot write {out} with codec {_FOURCC}; choose a .mp4 path in a writable folder")
    try:
        for _frame_index, image in images:
            writer.write(image)
    finally:
        writer.release()
    return out
