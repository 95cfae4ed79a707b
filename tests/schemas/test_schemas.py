"""The declared tables: registry, metadata, validation errors, key checks, numpy round trips."""
from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from tamaththul3d import schemas
from tamaththul3d.schemas import SchemaError

PER_FRAME = ("detections", "keypoints", "body", "hands", "aligned", "refined", "smoothed", "release")
SMPLX_SIZES = {"global_orient": 3, "body_pose": 63, "left_hand_pose": 45, "right_hand_pose": 45, "jaw_pose": 3,
               "betas": 10, "expression": 10, "transl": 3}


def _rows(name: str, n: int, video_ids=None, frames=None) -> pa.Table:
    """A valid table of `name` with n rows of zeros (plus whatever the table's metadata requires)."""
    cols = {}
    for f in schemas.get(name):
        if pa.types.is_fixed_size_list(f.type):
            cols[f.name] = np.zeros((n, f.type.list_size))
        elif f.name == "video_id":
            cols[f.name] = video_ids or ["v"] * n
        elif f.name == "frame_index":
            cols[f.name] = frames if frames is not None else np.arange(n)
        elif pa.types.is_string(f.type):
            cols[f.name] = ["missing"] * n
        elif pa.types.is_timestamp(f.type):
            cols[f.name] = [None] * n
        else:
            cols[f.name] = np.zeros(n).astype(f.type.to_pandas_dtype())
    meta = {"hand_pose_convention": "flat", "left_hand_mirrored": "true"} if name == "hands" else None
    return schemas.build_table(name, cols, metadata=meta)


def test_registry_declares_every_table_with_name_and_version():
    reg = schemas.registry()
    for name in PER_FRAME + ("manifest", "ledger", "video_quality"):
        schema = reg[name]
        assert schema.metadata[schemas.TABLE_KEY] == name.encode()
        assert schema.metadata[schemas.VERSION_KEY] == schemas.SCHEMA_VERSION.encode()


@pytest.mark.parametrize("name", PER_FRAME)
def test_per_frame_tables_are_keyed_and_documented(name):
    schema = schemas.get(name)
    assert schema.names[:1] == ["video_id"]
    assert schema.field("frame_index").type == pa.int32() and schema.field("timestamp_s").type == pa.float64()
    for f in schema:
        if pa.types.is_fixed_size_list(f.type):
            meta = f.metadata or {}
            assert b"shape" in meta and b"unit" in meta, f"{name}.{f.name} lacks shape/unit metadata"
            shape = [int(s) for s in meta[b"shape"].decode().split(",")]
            assert int(np.prod(shape)) == f.type.list_size


@pytest.mark.parametrize("name", ("body", "aligned", "refined", "smoothed", "release"))
def test_smplx_parameters_in_the_smplx_packages_layout(name):
    schema = schemas.get(name)
    for field, size in SMPLX_SIZES.items():
        f = schema.field(field)
        assert f.type == pa.list_(pa.float32(), size), (name, field)
    if name in ("smoothed", "release"):
        for side in ("left", "right"):
            assert schema.field(f"{side}_hand_source").type == pa.string()
        assert b"hands_mean" in schema.field("left_hand_pose").metadata[b"convention"]


def test_validate_names_table_field_expected_and_actual():
    table = _rows("aligned", 3)
    bad = table.set_column(table.schema.get_field_index("transl"), "transl",
                           pa.array([[0.0, 0.0]] * 3, pa.list_(pa.float32(), 2)))
    with pytest.raises(SchemaError, match=r"'aligned'.*'transl'.*expected type fixed_size_list<item: float>\[3\]"):
        schemas.validate(bad, "aligned")
    with pytest.raises(SchemaError, match=r"missing field\(s\) \['betas'\]"):
        schemas.validate(table.drop_columns(["betas"]), "aligned")
    # A table an older schema wrote says so, and what to do.
    older = table.drop_columns(["betas_std"])
    older = older.replace_schema_metadata({**older.schema.metadata, schemas.VERSION_KEY: b"1.6.0"})
    with pytest.raises(SchemaError, match=r"\['betas_std'\].*written at schema 1\.6\.0, this code reads .*annotate the "
                                          r"video again"):
        schemas.validate(older, "aligned")
    with pytest.raises(SchemaError, match=r"unexpected field\(s\) \['extra'\]"):
        schemas.validate(table.append_column("extra", pa.array([1, 2, 3])), "aligned")


def test_validate_rejects_nulls_in_non_nullable_fields():
    table = _rows("body", 2)
    i = table.schema.get_field_index("body_score")
    bad = table.set_column(i, table.schema.field(i), pa.array([0.5, None], pa.float32()))
    with pytest.raises(SchemaError, match="null"):
        schemas.validate(bad, "body")


def test_hands_table_must_declare_its_conventions():
    table = _rows("hands", 2)
    meta = dict(table.schema.metadata)
    meta[b"hand_pose_convention"] = b"unset"
    with pytest.raises(SchemaError, match="hand_pose_convention"):
        schemas.validate(table.replace_schema_metadata(meta), "hands")


def test_frame_keys_unique_contiguous_and_ordered():
    schemas.validate(_rows("keypoints", 4, ["a", "a", "b", "b"], [0, 1, 0, 5]), "keypoints")
    with pytest.raises(SchemaError, match="not strictly increasing"):
        schemas.validate(_rows("keypoints", 3, ["a", "a", "a"], [0, 2, 2]), "keypoints")
    with pytest.raises(SchemaError, match="not contiguous"):
        schemas.validate(_rows("keypoints", 3, ["a", "b", "a"], [0, 0, 1]), "keypoints")


def test_numpy_round_trip_keeps_shape_and_nulls():
    rng = np.random.default_rng(0)
    values = rng.normal(size=(5, 21, 3)).astype(np.float32)
    field = schemas.get("aligned").field("body_pose")
    col = schemas.numpy_to_column(values, field)
    table = pa.table({"body_pose": col})
    table = table.cast(pa.schema([field]))
    back = schemas.column_to_numpy(table, "body_pose")
    np.testing.assert_array_equal(back, values)
    valid = np.array([True, False, True, True, False])
    focal_field = schemas.get("body").field("camera_focal_px")  # nullable: null where no perspective camera
    t = pa.table({"camera_focal_px": schemas.numpy_to_column(np.ones((5, 2)), focal_field, valid)}).cast(
        pa.schema([focal_field]))
    arr = schemas.column_to_numpy(t, "camera_focal_px")
    assert np.isnan(arr[~valid]).all() and (arr[valid] == 1).all()
    with pytest.raises(SchemaError, match="expected 63 values per row"):
        schemas.numpy_to_column(np.zeros((2, 62)), field)


def test_provenance_is_merged_into_the_schema_metadata():
    table = schemas.with_provenance(_rows("smoothed", 1), {"config_hash": "abc"})
    table = schemas.with_provenance(table, {"body_model": "standin"})
    assert schemas.provenance(table) == {"config_hash": "abc", "body_model": "standin"}
    assert schemas.provenance(schemas.validate(table, "smoothed"))["config_hash"] == "abc"


def test_unknown_table_lists_the_declared_ones():
    with pytest.raises(KeyError, match="declared tables: aligned, body"):
        schemas.get("nope")
