"""The README.md dataset card of a release bundle, generated from the declared schemas and the export's figures.

The YAML header (`configs` / `data_files`) is what dataset hubs (Hugging Face) read to offer the parquet files as
named splits; the body documents every field with its unit, frame and convention (taken from the schema's field
metadata, so the card cannot drift from the data), how to load the data with pyarrow and the `smplx` package, the
body model used, the MCAP topics and the optional npz layout.
"""
from __future__ import annotations

import json
from typing import Any, Mapping, Sequence

import pyarrow as pa

from tamaththul3d.workflow.release import mcap_writer

NPZ_KEYS_DOC: tuple[tuple[str, str], ...] = (
    ("poses", "(T, 165) float32 rad: global_orient 3 | body_pose 63 | jaw 3 | left eye 3 | right eye 3 | left hand 45 | "
              "right hand 45 (AMASS SMPL-X order); hands ABSOLUTE axis-angle (stored + hands_mean), i.e. for "
              "smplx with flat_hand_mean=True; eyes = leye_pose | reye_pose (zero where no iris was seen)"),
    ("root_orient, pose_body, pose_jaw, pose_eye, pose_hand", "the same values split per part (AMASS SMPL-X keys; "
                                                             "pose_hand = left 45 | right 45)"),
    ("left_hand_pose, right_hand_pose", "(T, 45) float32 rad, as in the parquet: relative to hands_mean "
                                        "(flat_hand_mean=False)"),
    ("trans", "(T, 3) float32 m, camera frame (OpenCV axes)"),
    ("betas", "(10,) float32, per-video median of the per-frame betas; `betas_per_frame` (T, 10) keeps them all "
              "(one shape per signer segment unless the run set [align] shape = \"frame\")"),
    ("expression", "(T, 10) float32 SMPL-X expression coefficients (Motion-X `face_expr`)"),
    ("camera_weak_perspective", "(T, 3) float32 (s px/m, tx px, ty px)"),
    ("frame_index, timestamp_s", "(T,) int32 / float64: source-video frame and time of each row"),
    ("mocap_frame_rate, mocap_framerate", "float: 1 / median frame interval (s); both spellings (AMASS SMPL-X / SMPL-H)"),
    ("gender, surface_model_type, num_betas, flat_hand_mean", "'neutral', 'smplx', 10, True (the convention of `poses`)"),
    ("face_source, face_valid, face_fit_error", "(T,) str / bool / float32: where jaw, expression and eyes come "
                                                "from (face_operator | body_estimator | missing | poor_fit | "
                                                "disabled; neutral values unless face_operator or body_estimator), "
                                                "and the fit's error in face-box units (NaN without a fit)"),
    ("nmm_*", "(T,) or (T, 2) float32 model-independent non-manual features, as in the parquet (see 'Non-manual "
              "features'); NaN where no face was seen"),
    ("video_id, signer, sentence", "strings from the manifest"),
    ("left_hand_source, right_hand_source", "(T,) strings, as in the parquet: hand_estimator | interpolated | "
                                            "body_fallback | missing"),
)

NMM_DOC = """Model-independent features of the signer's face per frame, computed from the MediaPipe Face Mesh
landmarks alone (not from the SMPL-X fit), so that "brows up or down here?" has an answer in declared units:

- head frame: the landmarks' rigid points (nose, eye corners, contour tops) are registered onto MediaPipe's
  canonical face by a similarity transform; x towards the subject's left, y up, z forward out of the face;
- face size: the inter-ocular distance (IOD) between the outer eye corners; distances are in IOD units, so they
  compare across signers and camera distances (`nmm_face_size_px` is the IOD in pixels);
- `nmm_brow_raise_left/right`: mean brow height above the eye's corner line (larger = raised: yes/no questions,
  topics, conditionals); `nmm_brow_inner_gap`: distance between the inner brow ends (smaller = furrowed:
  WH-questions); `nmm_eye_aperture_left/right`: lid distance (blinks, squints); `nmm_gaze_left/right`: (yaw, pitch)
  rad of each eye from the iris offset (needs the 478-point mesh); `nmm_mouth_opening` / `nmm_mouth_width`: inner
  lips and mouth corners; `nmm_head_yaw/pitch/roll`: rad (shakes are yaw oscillations, nods pitch ones, tilts roll).
- Absolute values depend on the signer's face; compare a signer's values over time (e.g. against their median).
- The SMPL-X face (`jaw_pose`, `expression`, `leye_pose`, `reye_pose`) is fitted to the same landmarks through the
  body model's own landmark embedding; `face_source` says where it comes from and `face_fit_error` how well it
  reprojects. Where no face was seen, the fit was poor or the face operator was off, these are neutral (zero) and
  `face_valid` is false."""


ANIMATION_DOC = """## Animation files (glTF, BVH)

`glb/<split>/<video>.glb` (binary glTF 2.0): the SMPL-X mesh in the video's shape (the per-video median betas)
skinned to the 55 SMPL-X joints (named as SMPL-X names them; four weights per vertex, the model's largest,
renormalised), the 10 expression coefficients as morph targets `expression_00`..`expression_09`, and one animation
keyed on the video's own timestamps (`timestamp_s`, seconds): every joint's local rotation (quaternion), the pelvis
translation and the morph weights. `bvh/<split>/<video>.bvh`: the same skeleton (rest offsets of the video's
shape, metres, y up), six channels on `pelvis` and Zrotation Xrotation Yrotation on every other joint, one line
per row, `Frame Time` = 1 / the median frame interval.

Frame of both: y up, metres; the video's camera sits at the origin looking down -z (the release's OpenCV camera
frame turned 180 degrees about x), so the signer stands upright facing the viewer, where the video shows them.

- Blender: File > Import > glTF 2.0 (.glb) or Motion Capture (.bvh); import the BVH first with "Update Scene FPS"
  so the scene runs at the video's rate and the glTF keyframes fall on its frames.
- Unity, Unreal, Maya: `fbx/<split>/<video>.fbx` when exported (`--format fbx`: the .glb through Blender's FBX
  exporter); Unity also reads the .glb with a glTF package (glTFast or UniGLTF).
- Browser: three.js `GLTFLoader` or `<model-viewer>`; `tamaththul3d preview RUN --video ID --html --out x.html`
  writes a page that plays it next to the video.

What glTF skinning cannot carry, and so the file does not: SMPL-X's pose-corrective blend shapes (posedirs),
skinning weights beyond the four largest per vertex, a shape that changes per frame, and the expression's small
effect on the rest joints. Its vertices therefore differ from `smplx`'s for the same frame by up to a few
millimetres to a centimetre where joints bend most (measured by `benchmarks/animation_export.py`, which reruns the
measurement with `--model-dir` on the official model). BVH carries no mesh, no expression and one frame rate:
a video with dropped frames plays at its median rate there (the glTF animation keeps the real times).
"""


def _yaml_str(value: str) -> str:
    return json.dumps(value)  # a JSON string is a valid YAML double-quoted scalar


def _md(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def field_rows(schema: pa.Schema) -> list[dict[str, str]]:
    """One dict per field: name, type, shape, unit, frame, convention, doc (from the field metadata)."""
    rows = []
    for f in schema:
        meta = {k.decode(): v.decode() for k, v in (f.metadata or {}).items()}
        if pa.types.is_fixed_size_list(f.type):
            type_s = f"list<{f.type.value_type}>[{f.type.list_size}]"
        else:
            type_s = str(f.type)
        if f.nullable:
            type_s += ", nullable"
        rows.append(dict(name=f.name, type=type_s, shape=meta.get("shape", ""), unit=meta.get("unit", ""),
                         frame=meta.get("frame", ""), convention=meta.get("convention", ""), doc=meta.get("doc", "")))
    return rows


def fields_table(schema: pa.Schema) -> str:
    lines = ["| field | type | shape | unit | frame | convention | description |",
             "|---|---|---|---|---|---|---|"]
    for r in field_rows(schema):
        lines.append("| " + " | ".join(_md(r[k]) or "-" for k in
                                        ("name", "type", "shape", "unit", "frame", "convention", "doc")) + " |")
    return "\n".join(lines)


def _projection_text(camera: str) -> str:
    """How to project this release's joints and vertices into its images (the run's body.camera)."""
    if camera == "perspective":
        return ("This release's camera is a perspective pinhole (run config `body.camera = \"perspective\"`): a "
                "camera-frame point (x, y, z) lands at u = fx*x/z + cx, v = fy*y/z + cy pixels with "
                "`camera_focal_px` (fx, fy) and `camera_principal_px` (cx, cy); `camera_weak_perspective` (s, tx, "
                "ty) is that camera linearised at the pelvis depth (s = fx / transl_z).")
    return ("This release's camera is weak perspective (run config `body.camera = \"weak_perspective\"`, the "
            "paper's): a camera-frame point (x, y, z) lands at u = s*x + tx, v = s*y + ty pixels with "
            "`camera_weak_perspective` (s, tx, ty); `camera_focal_px` / `camera_principal_px` give the nominal "
            "pinhole behind it (s ~ fx / transl_z) and are not used to project.")


def _projection_code(camera: str) -> str:
    if camera == "perspective":
        return ("focal, principal = column(video, \"camera_focal_px\"), column(video, \"camera_principal_px\")\n"
                "pixels = focal[:, None] * joints[..., :2] / joints[..., 2:] + principal[:, None]   # (N, 55, 2) u, v")
    return ("cam = column(video, \"camera_weak_perspective\")    # (N, 3): s, tx, ty\n"
            "pixels = cam[:, None, :1] * joints[..., :2] + cam[:, None, 1:]   # (N, 55, 2) u, v")


def _card_header(data_files: Mapping[str, Sequence[str]]) -> list[str]:
    """The YAML header dataset hubs read: one named split per parquet file group."""
    header = ["---", "configs:", "- config_name: default", "  data_files:"]
    for split in sorted(data_files):
        header += [f"  - split: {split}", f"    path: {_yaml_str(f'data/{split}-*.parquet')}"]
    return header + ["tags:", "- sign-language", "- smpl-x", "- motion-capture", "- 3d-human-pose",
                     "license: other", "---", ""]


def _intro_section(name: str, stats: Mapping[str, Any], provenance: Mapping[str, Any]) -> str:
    split_lines = "\n".join(f"| {s} | {v} | {f} |" for s, (v, f) in sorted(stats.get("splits", {}).items()))
    failed = provenance.get("failed_videos", [])
    return f"""# {name}

SMPL-X annotations of sign-language videos made with the Tamaththul3D workflow (whole-body estimator + hand
estimator + closed-form integration: hand coordinate conversion, left-hand mirroring, geometric forearm alignment,
2D-supervised shoulder refinement and multi-order temporal smoothing). One row per annotated frame.

| split | videos | frames |
|---|---|---|
{split_lines}

{stats.get("videos", 0)} videos, {stats.get("frames", 0)} frames. {len(failed)} video(s) of the run failed and are
not included; `provenance.json` lists them with the reason.

"""


def _files_section(formats: Sequence[str]) -> str:
    return f"""## Files

- `data/<split>-NNNNN-of-NNNNN.parquet`: the release table (zstd). The rows of a video are contiguous and in frame
  order, and a video never spans two files. Provenance is also in each file's schema metadata
  (`tamaththul3d.provenance`).
- `manifest.parquet`: one row per video: split, signer, sentence, frame count and the files holding it.
- `quality/video_quality.parquet`: per-video quality figures (detection rates, fallback and interpolated frames,
  the frame rate and the timestamp steps off it (dropped frames, variable frame rate), reprojection error, jitter,
  and per side the image agreement of the avatar: its arm joints against the pose keypoints inside the frame in px
  and in shares of the signer box height, its hand joints against the hand estimator's 2D landmarks in px and in
  hand sizes, measured with the projection below).
- `mcap/<split>-NNNNN-of-NNNNN.mcap`{" (present)" if "mcap" in formats else " (not exported)"}: open in Foxglove
  to see the signer; see "MCAP" below.
- `npz/<split>/<video>.npz`{" (present)" if "npz" in formats else " (not exported; `--format npz`)"}: one SMPL-X
  file per video for motion-generation code; see "npz" below.
- `pose/<split>/<video>.pose` and `.3d.pose`{" (present)" if "pose" in formats else " (not exported; `--format pose`)"}:
  the avatar's joints in pose-format's layout (`pose_format.Pose.read`), 2D in image pixels (projected with the
  row's camera) and 3D in metres (camera frame); components BODY (SMPL-X joints 0-21), LEFT_HAND (wrist + 15
  finger joints), RIGHT_HAND, FACE (head, jaw, eyes); confidence 0 where the body or a hand is missing.
- `rrd/<split>/<video>.rrd`{" (present)" if "rrd" in formats else " (not exported; `--format rrd`)"}: one Rerun
  recording per video (`rerun <file>`; rerun-sdk 0.41): the mesh or skeleton per frame, the 2D joints and hand
  landmarks on the image plane and the per-frame quality figures, on the `video_time` timeline.
- `glb/<split>/<video>.glb`{" (present)" if "glb" in formats else " (not exported; `--format glb`)"}: the
  avatar as binary glTF 2.0, skinned and animated; `bvh/<split>/<video>.bvh`{" (present)" if "bvh" in formats
  else " (not exported; `--format bvh`)"}: its skeleton motion; `fbx/<split>/<video>.fbx`{" (present)" if "fbx"
  in formats else " (not exported; `--format fbx`)"}: the glTF avatar as FBX. See "Animation files" below.
- `provenance.json`: config and its hash, code version, estimators, body model, failed videos.
- `SHA256SUMS`: `sha256sum -c SHA256SUMS` checks every file; `tamaththul3d verify .` checks checksums, schemas,
  rows against the manifest, every frame exactly once, and the MCAP files against the parquet rows.

"""


def _conventions_section(provenance: Mapping[str, Any], camera: str) -> str:
    run = provenance.get("run", {})
    body_model = run.get("body_model")
    body_model_s = json.dumps(body_model, sort_keys=True) if not isinstance(body_model, str) else body_model
    estimators = run.get("estimators")
    return f"""## Conventions

- Camera frame: OpenCV axes (x right, y down, z forward), metres. Images: pixels, origin top-left.
- Rotations: axis-angle (rotation vector) radians in the SMPL-X layout (`global_orient` 3, `body_pose` 63 =
  joints 1..21, `jaw_pose` 3, `left_hand_pose` / `right_hand_pose` 45 = index1-3, middle1-3, pinky1-3, ring1-3,
  thumb1-3).
- Hand poses are in the SMPL-X convention `flat_hand_mean=False`: stored = axis_angle_flat - hands_mean. Pass them
  unchanged to `smplx.create(..., use_pca=False, flat_hand_mean=False)`.
- `transl` is added to every joint and vertex after posing. {_projection_text(camera)}
- Quaternions (MCAP transforms): (x, y, z, w).
- Where each hand comes from (`left_hand_source` / `right_hand_source`): `hand_estimator` (the hand estimator saw
  it); `interpolated` (a hole of at most `hand.max_gap_s` between two detections of that hand, filled by SO(3)
  geodesic interpolation of the finger rotations and the wrist's global rotation; hand score 0); `body_fallback`
  (the body estimator's own hand; the first and last `hand.fallback_blend_s` of a fallback run are blended from
  the neighbouring detection, so the hand does not pop); `missing` (no signer). The quality table counts
  fallback and interpolated frames per video.
- What each hand touches (`left_hand_contact` / `right_hand_contact`): `face`, `hand` (the other hand), `body` (the
  torso) or `none`. A hand touches a surface where one of its finger landmarks (a tip or a knuckle) is seen over it
  in the image AND that landmark's depth, from a perspective fit of the metric hand to its landmarks, is not
  clearly nearer the camera than the surface's (the face's from a fit of the face): within `depth.contact_z_score`
  standard deviations of both estimates plus a finger's radius, and only where the depths are certain enough to
  tell a touch from a hand `depth.resolved_gap_m` in front. A hand seen in front of the face but clearly nearer the
  camera is `none`. Null where the run computed no depth evidence. Filter on these columns to find (or leave out)
  signs made on the face or body.

## Body model

Parameters are for the SMPL-X model (neutral, 10 shape and 10 expression coefficients). Download
`SMPLX_NEUTRAL.npz` from the SMPL-X website (licence required) and place it as `MODEL_DIR/smplx/SMPLX_NEUTRAL.npz`.
Body model used for this release: `{_md(body_model_s or "unknown")}`. If it names a generated stand-in, the
annotations were made with the project's stand-in model (a test fixture, not the licensed SMPL-X model).

Estimators: `{_md(json.dumps(estimators, sort_keys=True) if estimators is not None else "unknown")}`.

"""


def _load_section(first_file: str, camera: str) -> str:
    return f"""## Load

```python
import numpy as np, pyarrow.compute as pc, pyarrow.parquet as pq, torch, smplx

table = pq.read_table("{first_file}")

def column(table, name):  # a fixed-size-list column as an (N, n) float32 array
    col = table.column(name).combine_chunks()
    return col.flatten().to_numpy().reshape(len(col), -1)

video = table.filter(pc.equal(table.column("video_id"), table.column("video_id")[0]))
model = smplx.create("MODEL_DIR", model_type="smplx", gender="neutral", use_pca=False, flat_hand_mean=False,
                     num_betas=10, num_expression_coeffs=10)
params = {{name: torch.from_numpy(column(video, name)) for name in
          ("global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "jaw_pose", "betas", "expression",
           "transl")}}
output = model(**params, return_verts=True)
joints = output.joints[:, :55].detach().numpy()   # (N, 55, 3) metres, camera frame
vertices = output.vertices.detach().numpy()       # (N, 10475, 3)
{_projection_code(camera)}
```

With the Hugging Face `datasets` library: `datasets.load_dataset("parquet", data_dir="data")` or load the bundle
folder directly; the YAML header above names the splits.

"""


def _fields_section(release_schema: pa.Schema, quality_schema: pa.Schema, manifest_schema: pa.Schema) -> str:
    return f"""## Fields of the release table

{fields_table(release_schema)}

## Non-manual features

{NMM_DOC}

## Fields of quality/video_quality.parquet

{fields_table(quality_schema)}

## Fields of manifest.parquet

{fields_table(manifest_schema)}

"""


def _tail_section(provenance: Mapping[str, Any]) -> str:
    run = provenance.get("run", {})
    return f"""## MCAP

Each file holds a group of videos one after another on one timeline (a video's frames are logged at
`log_time_offset_s + timestamp_s`, the next video starting {mcap_writer.VIDEO_GAP_S:g} s after the previous one ends;
each video has a `video` metadata record with its id, signer, sentence, frame count and log-time range). Channels
(protobuf, zstd chunks with CRCs):

- `{mcap_writer.SCENE_TOPIC}` `foxglove.SceneUpdate`: joints as spheres, bones as lines (frame `camera`){
    ", the mesh as triangles" if provenance.get("export", {}).get("include_mesh") else ""};
- `{mcap_writer.TF_TOPIC}` `foxglove.FrameTransforms`: `world` -> `camera` (world z up) and the kinematic tree, one
  transform per joint (local rotation, bone offset in the parent frame);
- `{mcap_writer.PARAMS_TOPIC}` `{mcap_writer.PARAMS_SCHEMA_NAME}`: the raw SMPL-X parameters of the frame, as in
  the parquet (schema embedded in the file);
- `{mcap_writer.FACE_TOPIC}` `{mcap_writer.FACE_SCHEMA_NAME}`: the frame's face source, fit error and non-manual
  features; plot them in a Plot panel (e.g. `{mcap_writer.FACE_TOPIC}.nmm_brow_raise_left`).

In Foxglove: open the file, add a 3D panel, set its display frame to `world`.

## npz

One file per video, keys in the layout AMASS / Motion-X-style motion-generation code reads:

| key | content |
|---|---|
{chr(10).join(f"| {_md(k)} | {_md(v)} |" for k, v in NPZ_KEYS_DOC)}

{ANIMATION_DOC}
## Provenance

Config hash `{run.get("config_hash", "unknown")}`, code version `{run.get("code_version", "unknown")}`,
exported {provenance.get("export", {}).get("exported_at", "")} by tamaththul3d
{provenance.get("export", {}).get("code_version", "")}. Full details in `provenance.json`.
"""


def render_card(*, name: str, data_files: Mapping[str, Sequence[str]], release_schema: pa.Schema,
                quality_schema: pa.Schema, manifest_schema: pa.Schema, provenance: Mapping[str, Any],
                stats: Mapping[str, Any], formats: Sequence[str]) -> str:
    """The dataset card text.

    data_files: split -> relative parquet paths; stats: {"videos", "frames", "splits": {split: (videos, frames)},
    "bytes": total bundle bytes (before the card)}; provenance: the content of provenance.json.
    """
    run = provenance.get("run", {})
    camera = ((run.get("config") or {}).get("body") or {}).get("camera") or "weak_perspective"
    first_file = next((files[0] for _, files in sorted(data_files.items()) if files), "data/train-00000-of-00001.parquet")
    body = "".join([_intro_section(name, stats, provenance), _files_section(formats),
                    _conventions_section(provenance, camera), _load_section(first_file, camera),
                    _fields_section(release_schema, quality_schema, manifest_schema), _tail_section(provenance)])
    return "\n".join(_card_header(data_files)) + body
