"""The run's configuration: the sections of the parts that own them, composed, loaded from TOML, validated, hashed.

Each section's dataclass (every key, its default and what it means) lives with what it configures:

    [body_model] kinematics/body_model.py   [keypoints] operators/keypoints.py   [align]  operators/align.py
    [frames]     workflow/frames.py          [detect]    operators/detect.py      [refine] operators/refine.py
    [synthetic]  synthetic/motion.py         [body]      operators/body.py        [smooth] operators/smooth.py
    [run], [export]  here                    [hand]      operators/hand.py        [face]   operators/face.py
                                                                                  [depth]  operators/depth.py

`tamaththul3d config` prints them all as TOML. `load_config()` validates a TOML file: an unknown section or key,
a wrong type, or a value outside what is allowed raises ConfigError naming the key, the bad value and what is
allowed.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping

from tamaththul3d.kinematics.body_model import BodyModelConfig
from tamaththul3d.operators.align import AlignConfig
from tamaththul3d.operators.body import BodyConfig
from tamaththul3d.operators.depth import DepthConfig
from tamaththul3d.operators.detect import DetectConfig
from tamaththul3d.operators.face import FaceConfig
from tamaththul3d.operators.hand import HandConfig
from tamaththul3d.operators.keypoints import KeypointsConfig
from tamaththul3d.operators.refine import RefineConfig
from tamaththul3d.operators.smooth import SmoothConfig
from tamaththul3d.synthetic.motion import SyntheticConfig

from tamaththul3d.settings import ConfigError, opt

from tamaththul3d.workflow.run.frames import FramesConfig

__all__ = [
    "AlignConfig", "BodyConfig", "BodyModelConfig", "Config", "ConfigError", "DepthConfig", "DetectConfig",
    "ExportConfig", "FaceConfig",
    "FramesConfig", "HandConfig", "KeypointsConfig", "RefineConfig", "RunConfig", "SmoothConfig", "SyntheticConfig",
    "defaults_toml", "from_dict", "load_config", "opt",
]


@dataclass(frozen=True)
class RunConfig:
    shard_size: int = opt(64, "videos per shard", min=1)
    spread_small_runs: bool = opt(True, "a run of fewer than shard_size x worker slots videos gets smaller shards, so "
                                        "that every slot has one (slots: run.workers, else local CPUs / "
                                        "num_cpus_per_worker); an explicit --shard-size is kept as given")
    workers: int = opt(0, "worker actors (0: one per available GPU, else one per 2 CPUs)", min=0)
    num_gpus_per_worker: float = opt(0.0, "GPUs per worker actor (fractional allowed); 0: what the operators declare "
                                               "(one GPU when an onnx backend names a GPU provider, else none)", min=0)
    num_cpus_per_worker: float = opt(1.0, "CPUs per worker actor", min=0)
    max_system_retries: int = opt(3, "retries of a shard lost to a worker or node failure", min=0)
    heartbeat_timeout_s: float = opt(120.0, "a run lock whose heartbeat is older than this is stale", min=1)


@dataclass(frozen=True)
class ExportConfig:
    rows_per_shard: int = opt(500_000, "release parquet rows per file (one video never spans files)", min=1)
    videos_per_mcap: int = opt(200, "videos per MCAP file", min=1)
    include_mesh: bool = opt(False, "write the skinned mesh into the MCAP scene (large)")
    rrd_geometry: str = opt("mesh", "what a Rerun recording (--format rrd) shows in 3D per frame: mesh (the "
                                    "skinned SMPL-X mesh, ~250 kB/frame) or skeleton")


@dataclass(frozen=True)
class Config:
    body_model: BodyModelConfig = field(default_factory=BodyModelConfig)
    frames: FramesConfig = field(default_factory=FramesConfig)
    keypoints: KeypointsConfig = field(default_factory=KeypointsConfig)
    detect: DetectConfig = field(default_factory=DetectConfig)
    body: BodyConfig = field(default_factory=BodyConfig)
    hand: HandConfig = field(default_factory=HandConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    smooth: SmoothConfig = field(default_factory=SmoothConfig)
    face: FaceConfig = field(default_factory=FaceConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    run: RunConfig = field(default_factory=RunConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def hash(self) -> str:
        """sha256 of the settings that change annotations (run/export scheduling settings excluded)."""
        d = self.to_dict()
        for k in ("run", "export"):
            d.pop(k)
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]

    def replace(self, **sections: Mapping[str, Any]) -> "Config":
        """A copy with some keys changed, validated like a file: replace(refine={"iterations": 10})."""
        d = self.to_dict()
        for sec, values in sections.items():
            if sec not in d:
                raise ConfigError(f"unknown config section [{sec}]; sections: {', '.join(d)}")
            d[sec] = {**d[sec], **values}
        return from_dict(d)


def _check_value(where: str, value: Any, tp: Any, meta: Mapping[str, Any]) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        tp = next(a for a in args if a is not type(None))
        origin = typing.get_origin(tp)
    if origin is Literal:
        allowed = typing.get_args(tp)
        if value not in allowed:
            raise ConfigError(f"{where} = {value!r} is not allowed; choose one of {', '.join(map(repr, allowed))}")
        return value
    if origin is list:
        (item,) = typing.get_args(tp)
        if not isinstance(value, list) or not all(isinstance(v, item) for v in value):
            raise ConfigError(f"{where} = {value!r}: expected a list of {item.__name__}")
        return list(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} = {value!r}: expected true or false")
        return value
    if tp in (int, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and (tp is float or isinstance(value, int))
        if not ok:
            raise ConfigError(f"{where} = {value!r}: expected {'an integer' if tp is int else 'a number'}")
        lo, hi = meta.get("min"), meta.get("max")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise ConfigError(f"{where} = {value!r} is out of range; allowed: "
                              f"{'-inf' if lo is None else lo} .. {'inf' if hi is None else hi}")
        return tp(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} = {value!r}: expected a string")
        return value
    raise ConfigError(f"{where}: unsupported type {tp}")  # pragma: no cover - a declaration bug


#: Keys that were renamed or removed, with what to write instead (a clear error rather than "unknown key").
RENAMED_KEYS: dict[tuple[str, str], str] = {
    ("align", "method"): "it is now `align.forearm`. Its old value `position_preserving` is `swing_twist`; the old "
                         "`paper` (the elbow of Eq. 4 alone, which moved the wrist) is gone, and `forearm = \"paper\"` "
                         "now means the paper's complete Eq. 4-6 (twist by axis-angle projection)",
    ("smooth", "missing_weight"): "frames without evidence now have data weight 0 (no placeholder values); remove "
                                  "the key. A gap longer than `smooth.max_gap_s` cuts the segment",
}


def from_dict(data: Mapping[str, Any]) -> Config:
    sections = {}
    hints = typing.get_type_hints(Config)
    for sec, values in data.items():
        if sec not in hints:
            raise ConfigError(f"unknown config section [{sec}]; sections: {', '.join(hints)}")
        if not isinstance(values, Mapping):
            raise ConfigError(f"[{sec}] must be a table of keys, got {values!r}")
        cls = hints[sec]
        fhints = typing.get_type_hints(cls, include_extras=False)
        fields = {f.name: f for f in dataclasses.fields(cls)}
        kwargs = {}
        for key, value in values.items():
            if (sec, key) in RENAMED_KEYS:
                raise ConfigError(f"{sec}.{key} is no longer a key: {RENAMED_KEYS[sec, key]}")
            if key not in fields:
                raise ConfigError(f"unknown key {sec}.{key}; keys of [{sec}]: {', '.join(fields)}")
            kwargs[key] = _check_value(f"{sec}.{key}", value, fhints[key], fields[key].metadata)
        sections[sec] = cls(**kwargs)
    return Config(**sections)


def load_config(path: str | Path | None = None, overrides: Mapping[str, Mapping[str, Any]] | None = None) -> Config:
    """Defaults, then the TOML file (if given), then `overrides` ({section: {key: value}})."""
    data: dict[str, dict[str, Any]] = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {p} does not exist; `tamaththul3d config > {p.name}` writes the defaults")
        try:
            data = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"config file {p} is not valid TOML: {e}") from None
    for sec, values in (overrides or {}).items():
        data.setdefault(sec, {}).update(values)
    return from_dict(data)


def defaults_toml() -> str:
    """Every key with its default and its documentation, as a TOML file a user can edit."""
    lines = ["# tamaththul3d configuration: every key with its default.", ""]
    for sec in dataclasses.fields(Config):
        cls = typing.get_type_hints(Config)[sec.name]
        lines.append(f"[{sec.name}]")
        for f in dataclasses.fields(cls):
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            lines.append(f"# {f.metadata['doc']}")
            if default is None:
                lines.append(f"# {f.name} = ")
            else:
                lines.append(f"{f.name} = {json.dumps(default)}")
        lines.append("")
    return "\n".join(lines)
