"""Declared Arrow schemas of every table the workflow reads or writes.

One module per table, each exporting `SCHEMA` (a `pa.Schema` with field metadata for unit, frame and convention,
and schema metadata naming the table and its version). `validate(table, name)` is called at every operator and
storage boundary; it never infers anything from the data.
"""
from __future__ import annotations

import json
from typing import Any, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

#: 1.1.0 (one release, four changes): hand sources gain `interpolated` and video_quality
#: left/right_interpolated_frames; the faces table, and eye poses, face source / fit quality and non-manual features
#: in aligned and after; video_quality gains the per-side image-agreement fields; lower_body_observed and the
#: camera fields of the perspective camera.
#: 1.2.0: video_quality gains frame_rate_fps and irregular_frame_steps.
#: 1.3.0: the ledger gains what decoding found (declared_frames, presented_frames, edit_list, video_codec).
#:        video_quality gains the per-side surface contact fields (face / hand contact frames, hand-head and
#:        hand-hand surface distances, penetration) and scores the wrist against the hand estimator's wrist landmark.
#:        the hand_depth table; release gains left_hand_contact / right_hand_contact.
#: 1.4.0: aligned gains the face fit's weak camera (face_fit_head_orient, face_fit_scale, face_fit_transl_px), which
#:        the depth operator starts the head's perspective fit from; refined, smoothed and the release do not carry it.
#: 1.5.0: the head's global rotation (aligned and after) and aligned's face_fit_head_orient are in the camera frame:
#:        the weak face fit's rotation turned onto the face's viewing ray (it was the rotation relative to that ray).
#: 1.6.0: aligned gains signer_segment (the cuts of a video; one body shape per segment for the face fit and the
#:        depth operator's hand and face models, where a video that changes signer had one shape for both).
#: 1.7.0: body gains betas_std (the body estimator's own uncertainty of its betas), which aligned carries for the
#:        arms' shape step: its prior's width per video.
SCHEMA_VERSION = "1.7.0"
TABLE_KEY = b"tamaththul3d.table"
VERSION_KEY = b"tamaththul3d.schema_version"
PROVENANCE_KEY = b"tamaththul3d.provenance"


class SchemaError(ValueError):
    """A table does not match its declared schema; the message names the table, the field, expected and actual."""


def declare(name: str, fields: list[pa.Field], extra_metadata: Mapping[str, str] | None = None) -> pa.Schema:
    meta = {TABLE_KEY: name.encode(), VERSION_KEY: SCHEMA_VERSION.encode()}
    for k, v in (extra_metadata or {}).items():
        meta[k.encode()] = v.encode()
    return pa.schema(fields, metadata=meta)


def registry() -> dict[str, pa.Schema]:
    """All declared tables by name."""
    from . import (aligned, body, detections, faces, hand_depth, hands, keypoints, ledger, manifest, refined, release,
                   smoothed, video_quality)
    mods = (detections, keypoints, body, hands, faces, aligned, hand_depth, refined, smoothed, release, manifest,
            ledger, video_quality)
    return {m.NAME: m.SCHEMA for m in mods}


def get(name: str) -> pa.Schema:
    reg = registry()
    if name not in reg:
        raise KeyError(f"no table named {name!r}; declared tables: {', '.join(sorted(reg))}")
    return reg[name]


#: Schema-metadata keys a table must carry with one of the allowed values (set by the producer, e.g. a backend).
REQUIRED_METADATA: dict[str, dict[str, tuple[str, ...]]] = {
    "hands": {
        "hand_pose_convention": ("flat", "mean_relative"),
        "left_hand_mirrored": ("true", "false"),
    },
}


def validate(table: pa.Table, name: str, *, check_keys: bool = True) -> pa.Table:
    """Check `table` against the declared schema `name` and return it with the declared schema attached.

    Field order may differ; types, nullability and the set of fields must match exactly. The table's own schema
    metadata (provenance, conventions) is kept. Raises SchemaError naming the table, field, expected and actual.
    """
    schema = get(name)
    actual = {f.name: f for f in table.schema}
    missing = [f.name for f in schema if f.name not in actual]
    if missing:
        written = (table.schema.metadata or {}).get(VERSION_KEY, b"").decode()
        hint = (f" (the table was written at schema {written}, this code reads {SCHEMA_VERSION}: annotate the video "
                f"again, or read the table with the code that wrote it)" if written and written != SCHEMA_VERSION
                else "")
        raise SchemaError(f"table {name!r}: missing field(s) {missing}; expected fields {schema.names}{hint}")
    extra = [n for n in actual if schema.get_field_index(n) < 0]
    if extra:
        raise SchemaError(f"table {name!r}: unexpected field(s) {extra}; declared fields are {schema.names}")
    for f in schema:
        a = actual[f.name]
        if not a.type.equals(f.type):
            raise SchemaError(f"table {name!r}, field {f.name!r}: expected type {f.type}, got {a.type}")
        if not f.nullable and table.column(f.name).null_count:
            raise SchemaError(f"table {name!r}, field {f.name!r}: {table.column(f.name).null_count} null value(s) "
                              "in a non-nullable field")
    table_meta = dict(table.schema.metadata or {})
    for key, allowed in REQUIRED_METADATA.get(name, {}).items():
        value = table_meta.get(key.encode(), schema.metadata.get(key.encode(), b"")).decode()
        if value not in allowed:
            raise SchemaError(f"table {name!r}: schema metadata {key!r} must be one of {allowed}, got {value!r}; "
                              "the producing backend must declare it")
    out = table.select(schema.names)
    meta = dict(schema.metadata)
    meta.update({k: v for k, v in table_meta.items() if k not in (TABLE_KEY, VERSION_KEY)})
    out = out.cast(schema.with_metadata(meta)) if not out.schema.equals(schema) else out.replace_schema_metadata(meta)
    if check_keys and "frame_index" in schema.names:
        check_frame_keys(out, name)
    return out


def check_frame_keys(table: pa.Table, name: str = "table") -> None:
    """Rows of a video are contiguous and strictly increasing in frame_index (so every frame appears once)."""
    if table.num_rows == 0:
        return
    vids = table.column("video_id").to_numpy(zero_copy_only=False)
    frames = table.column("frame_index").to_numpy()
    starts = np.r_[True, vids[1:] != vids[:-1]]
    run_ids = vids[starts]
    if len(set(run_ids.tolist())) != len(run_ids):
        raise SchemaError(f"table {name!r}: rows of a video are not contiguous (video ids {sorted(set(run_ids))[:5]}...)")
    same = ~starts[1:]
    bad = np.flatnonzero(same & (np.diff(frames) <= 0))
    if bad.size:
        i = bad[0] + 1
        raise SchemaError(f"table {name!r}: frame_index not strictly increasing within video {vids[i]!r} at row {i} "
                          f"({frames[i - 1]} then {frames[i]}); duplicated or unordered frames")


def with_provenance(table: pa.Table, provenance: Mapping[str, Any]) -> pa.Table:
    """Attach provenance (config hash, code version, body model, estimator identities) as schema metadata."""
    meta = dict(table.schema.metadata or {})
    old = json.loads(meta.get(PROVENANCE_KEY, b"{}"))
    old.update(provenance)
    meta[PROVENANCE_KEY] = json.dumps(old, sort_keys=True).encode()
    return table.replace_schema_metadata(meta)


def provenance(table_or_schema: pa.Table | pa.Schema) -> dict[str, Any]:
    schema = table_or_schema.schema if isinstance(table_or_schema, pa.Table) else table_or_schema
    return json.loads((schema.metadata or {}).get(PROVENANCE_KEY, b"{}"))


def empty(name: str) -> pa.Table:
    return get(name).empty_table()


# ---- numpy <-> fixed-size-list columns -------------------------------------------------------------------------

def column_to_numpy(table: pa.Table, name: str, dtype: np.dtype | type = np.float32) -> np.ndarray:
    """A fixed-size-list column as an (N, *shape) array (shape from the field metadata); null rows become NaN."""
    field = table.schema.field(name)
    col = table.column(name)
    if not pa.types.is_fixed_size_list(field.type):
        arr = col.to_numpy(zero_copy_only=False)
        return arr.astype(dtype) if np.dtype(dtype).kind == "f" and arr.dtype.kind in "fiu" else arr
    size = field.type.list_size
    shape_s = (field.metadata or {}).get(b"shape", str(size).encode()).decode()
    shape = tuple(int(s) for s in shape_s.split(","))
    col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if col.null_count:
        out = np.full((len(col), size), np.nan, dtype=dtype)
        valid = col.is_valid().to_numpy(zero_copy_only=False)
        out[valid] = col.filter(pc.is_valid(col)).flatten().to_numpy(zero_copy_only=False).reshape(-1, size)
    else:
        flat = col.flatten().to_numpy(zero_copy_only=False)
        out = np.asarray(flat, dtype=dtype).reshape(len(col), size)
    return out.reshape((len(col),) + shape)


_NUMPY_DTYPES = {"float": "float32", "double": "float64", "halffloat": "float16", "int32": "int32", "int64": "int64",
                 "int16": "int16", "int8": "int8", "uint8": "uint8", "bool": "bool"}


def numpy_to_column(values: np.ndarray, field: pa.Field, valid: np.ndarray | None = None) -> pa.Array:
    """(N, ...) array -> the fixed-size-list array of `field`; rows where `valid` is False become null."""
    values = np.asarray(values)
    n = values.shape[0]
    size = field.type.list_size
    # The numpy dtype of the list items, without DataType.to_pandas_dtype (which imports pandas: ~0.5 s per worker).
    flat = np.ascontiguousarray(values.reshape(n, -1), dtype=_NUMPY_DTYPES[str(field.type.value_type)])
    if flat.shape[1] != size:
        raise SchemaError(f"field {field.name!r}: expected {size} values per row, got {flat.shape[1]}")
    mask = None if valid is None else pa.array(~np.asarray(valid, bool))
    return pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)), size, mask=mask)


def build_table(name: str, columns: Mapping[str, Any], metadata: Mapping[str, str] | None = None) -> pa.Table:
    """Build a table of the declared schema `name` from numpy arrays / lists, then validate it."""
    schema = get(name)
    arrays = []
    for f in schema:
        if f.name not in columns:
            raise SchemaError(f"table {name!r}: no values given for field {f.name!r}")
        v = columns[f.name]
        if isinstance(v, (pa.Array, pa.ChunkedArray)):
            arrays.append(v)
        elif pa.types.is_fixed_size_list(f.type):
            arrays.append(numpy_to_column(v, f))
        else:
            arrays.append(pa.array(v, type=f.type))
    table = pa.Table.from_arrays(arrays, schema=schema)
    if metadata:
        meta = dict(table.schema.metadata)
        meta.update({k.encode(): str(v).encode() for k, v in metadata.items()})
        table = table.replace_schema_metadata(meta)
    return validate(table, name)
