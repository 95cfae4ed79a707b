"""The operator protocol, the backend protocol and its loader: thin declarations plus one method each.

An operator is constructed from ITS config section plus the run context (how to get the body model; the synthetic
corpus settings), cheap and picklable, so it can be shipped to a Ray worker; `setup()` loads heavy state (models,
graphs, sessions) once per worker; `process()` turns input tables into one output table. The base class owns what
every operator needs: schema checks of inputs and outputs, lazy setup, timing, and provenance (its `identity()`,
computed once after setup). Operators never write files, ledgers or markers: the shard runner does.

Each operator declares the tables it reads (`inputs`) and the one it writes (`output`), by table name
(schemas/); the runner orders the operators from these declarations (operators/graph.py), so adding an operator
is one module and one registration line in operators/__init__.py.

Two kinds:
- image operators (`kind = "image"`) see decoded frames, one `FrameBatch` of one video at a time, plus the tables of
  upstream operators restricted to those frames; their work is done by a backend (`Backend`, below);
- geometry operators (`kind = "geometry"`) see only tables, batched over a whole shard (`GeometryOperator`).
"""
from __future__ import annotations

import importlib
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Literal, Mapping, Protocol

import numpy as np
import pyarrow as pa

from tamaththul3d import schemas
from tamaththul3d.kinematics.body_model import BodyModelConfig
from tamaththul3d.media import FrameBatch
from tamaththul3d.synthetic.motion import SyntheticConfig

from .fit.camera import DEFAULT_CAMERA, DEFAULT_FOV_DEG

if TYPE_CHECKING:
    from tamaththul3d.kinematics.body_model import BodyModel

__all__ = ["Backend", "FrameBatch", "GeometryOperator", "ImageOperator", "ModelTimer", "Operator", "OperatorContext",
           "OperatorStats", "load_backend", "table_columns"]


@dataclass(frozen=True)
class OperatorContext:
    """What an operator or backend may know of the run besides its own section.

    body_model: how to get the run's body model (`kinematics.body_model.body_model_for`);
    synthetic: the synthetic corpus settings, read only by the synthetic backends (they regenerate a video's
    ground truth from it and the video id);
    camera, fov_deg: the run's camera model and field of view ([body] camera, fov_deg; operators/fit/camera.py), for
    backends that fit to the image under the camera the rest of the workflow projects with (the embedded hands).
    The defaults are [body]'s."""
    body_model: BodyModelConfig = field(default_factory=BodyModelConfig)
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)
    camera: str = DEFAULT_CAMERA
    fov_deg: float = DEFAULT_FOV_DEG

    @classmethod
    def of(cls, run_config: Any) -> "OperatorContext":
        return cls(body_model=run_config.body_model, synthetic=run_config.synthetic,
                   camera=run_config.body.camera, fov_deg=run_config.body.fov_deg)

    def body_model_instance(self) -> "BodyModel":
        """The run's body model, loaded once per process and shared by every operator of the worker."""
        from tamaththul3d.kinematics.body_model import body_model_for
        return body_model_for(self.body_model)


@dataclass
class OperatorStats:
    calls: int = 0
    rows: int = 0
    seconds: float = 0.0
    setup_seconds: float = 0.0
    model_seconds: float = 0.0  # time inside estimator inference (a subset of `seconds`)

    def as_dict(self) -> dict[str, float]:
        return dict(calls=self.calls, rows=self.rows, seconds=self.seconds, setup_seconds=self.setup_seconds,
                    model_seconds=self.model_seconds)


@dataclass
class ModelTimer:
    """Accumulates time spent inside estimator inference, for the `model_seconds_share` figure."""
    stats: OperatorStats
    _t0: float = field(default=0.0)

    def __enter__(self) -> "ModelTimer":
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stats.model_seconds += time.perf_counter() - self._t0


class Operator:
    """Base of the operators. Subclasses declare `name`, `kind`, `inputs`, `output`, `config_section` and implement
    `process`."""

    name: ClassVar[str]
    kind: ClassVar[Literal["image", "geometry"]]
    inputs: ClassVar[tuple[str, ...]]      # table names read (the dict keys of `process`' inputs)
    optional_inputs: ClassVar[tuple[str, ...]] = ()  # tables read when the pipeline has them (validated the same)
    output: ClassVar[str]                  # table name written
    config_section: ClassVar[str]          # the [section] of the run config this operator takes

    def __init__(self, config: Any, context: OperatorContext | None = None):
        self.config = config               # this operator's own section (a frozen dataclass)
        self.context = context if context is not None else OperatorContext()
        self.stats = OperatorStats()
        self._ready = False
        self._identity: dict[str, Any] | None = None

    @classmethod
    def from_run_config(cls, run_config: Any) -> "Operator":
        """The operator of a run: its own section of `run_config` plus the run context."""
        return cls(getattr(run_config, cls.config_section), OperatorContext.of(run_config))

    # -- hooks ----------------------------------------------------------------------------------------------------
    def setup(self) -> None:
        """Load heavy state. Called once per worker, lazily before the first `process`."""

    def identity(self) -> dict[str, Any]:
        """What produced the output (backend, model file and hash, versions): goes into provenance. Called once,
        after setup (it may hash model files)."""
        return {"operator": self.name}

    def resources(self) -> dict[str, float]:
        """What one instance needs of a worker, in Ray's resource names ({"CPU": 1}, {"GPU": 1}); the driver
        sizes its worker actors from the operators' needs (workflow/driver.py)."""
        return {"CPU": 1.0}

    def process(self, inputs: dict[str, pa.Table], frames: FrameBatch | None = None) -> pa.Table:
        raise NotImplementedError

    # -- what callers use -----------------------------------------------------------------------------------------
    def ensure_setup(self) -> None:
        if not self._ready:
            t0 = time.perf_counter()
            self.setup()
            self._identity = self.identity()
            self.stats.setup_seconds += time.perf_counter() - t0
            self._ready = True

    def provenance(self) -> dict[str, Any]:
        """`identity()` as computed once after setup (sets the operator up if needed)."""
        self.ensure_setup()
        assert self._identity is not None
        return self._identity

    def __call__(self, inputs: Mapping[str, pa.Table], frames: FrameBatch | None = None) -> pa.Table:
        missing = [n for n in self.inputs if n not in inputs]
        if missing:
            raise ValueError(f"operator {self.name!r} needs input table(s) {missing}; got {sorted(inputs)}")
        if self.kind == "image" and frames is None:
            raise ValueError(f"operator {self.name!r} is an image operator and needs a FrameBatch")
        checked = {n: schemas.validate(inputs[n], n) for n in self.inputs + self.optional_inputs if n in inputs}
        self.ensure_setup()
        t0 = time.perf_counter()
        out = self.process(checked, frames)
        self.stats.seconds += time.perf_counter() - t0
        self.stats.calls += 1
        self.stats.rows += out.num_rows
        out = schemas.validate(out, self.output)
        return schemas.with_provenance(out, {self.name: self._identity})

    def __getstate__(self) -> dict[str, Any]:
        # Heavy state is never pickled: a worker that receives an operator sets it up again.
        state = {k: v for k, v in self.__dict__.items() if not k.startswith("_heavy")}  # subclasses keep models in `_heavy_*`
        state["_ready"] = False
        state["_identity"] = None
        return state


# ---- backends of the image operators ---------------------------------------------------------------------------

class Backend(Protocol):
    """What an image operator delegates to (operators/backends/). Constructed cheaply from the operator's section
    and the run context; `setup()` loads the model once per worker; `predict` returns the columns of the operator's
    output table for those frames (field name -> numpy array / list; the operator builds and validates the table),
    or, for the synthetic backends and plugins, a ready table of that schema. Optional imports (mediapipe, onnxruntime, a user's package) live inside the backend module."""

    name: str

    def __init__(self, config: Any, context: OperatorContext) -> None: ...

    def setup(self) -> None: ...

    def identity(self) -> dict[str, Any]: ...

    def predict(self, frames: FrameBatch, inputs: Mapping[str, pa.Table],
                stats: OperatorStats) -> Mapping[str, Any]: ...


def load_backend(registry: Mapping[str, str], name: str, config: Any, context: OperatorContext,
                 operator: str) -> Backend:
    """Construct backend `name` of `operator` from its "module:Class" entry in `registry`."""
    if name not in registry:
        raise ValueError(f"[{operator}] backend = {name!r} is not available; choose one of {', '.join(registry)}")
    module, cls = registry[name].split(":")
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        raise ImportError(f"the {operator} backend {name!r} needs a package that is not installed ({e.name}): "
                          f"{e}. Install it, or choose another backend in [{operator}] backend") from e
    return getattr(mod, cls)(config, context)


class ImageOperator(Operator):
    """An image operator that delegates the work to the backend named in its config section.

    Subclasses set `name`, `inputs`, `output`, `config_section` and `BACKENDS` (backend name -> "module:Class"),
    and may override `postprocess(columns, frames, inputs)` to do conversions common to all backends.
    """

    kind = "image"
    BACKENDS: ClassVar[Mapping[str, str]] = {}
    #: Schema metadata stamped on every output table (e.g. how detect chooses the signer), recorded with the data.
    table_metadata: ClassVar[Mapping[str, str]] = {}

    def __init__(self, config: Any, context: OperatorContext | None = None):
        super().__init__(config, context)
        self.backend_name = config.backend
        self.backend = load_backend(self.BACKENDS, self.backend_name, config, self.context, self.config_section)

    def setup(self) -> None:
        self.backend.setup()

    def identity(self) -> dict[str, Any]:
        return {"operator": self.name, "backend": self.backend_name, **self.backend.identity()}

    def resources(self) -> dict[str, float]:
        wants = getattr(self.backend, "resources", None)
        return dict(wants()) if callable(wants) else {"CPU": 1.0}

    def process(self, inputs: dict[str, pa.Table], frames: FrameBatch | None = None) -> pa.Table:
        assert frames is not None
        columns = self.backend.predict(frames, inputs, self.stats)
        if isinstance(columns, pa.Table):
            raise TypeError(f"{self.name} backend {self.backend_name!r} returned a table; backends return the "
                            "columns (table_columns() turns a table into them)")
        out = self.postprocess(columns, frames, inputs)  # an operator's own postprocess may build the table itself
        table = out if isinstance(out, pa.Table) else schemas.build_table(self.output, out)
        if self.table_metadata:
            meta = dict(table.schema.metadata or {})
            meta.update({k.encode(): v.encode() for k, v in self.table_metadata.items()})
            table = table.replace_schema_metadata(meta)
        return table

    def postprocess(self, out: Mapping[str, Any], frames: FrameBatch, inputs: Mapping[str, pa.Table]) -> Any:
        """The output table's columns from the backend's (conversions every backend needs)."""
        return out


def table_columns(table: pa.Table) -> dict[str, Any]:
    """A table of an operator's schema as backend columns (the one type backends return): fixed-size lists as
    (N, *shape) numpy arrays and primitives as numpy arrays; strings as lists; nullable columns as they are (their
    nulls kept, not turned into NaN)."""
    out: dict[str, Any] = {}
    for f in table.schema:
        col = table.column(f.name)
        if f.nullable:
            out[f.name] = col
        elif pa.types.is_fixed_size_list(f.type):
            out[f.name] = schemas.column_to_numpy(table, f.name, np.float64 if pa.types.is_float64(f.type.value_type)
                                                  else np.float32)
        elif pa.types.is_string(f.type) or pa.types.is_large_string(f.type):
            out[f.name] = col.to_pylist()
        else:
            out[f.name] = col.to_numpy()
    return out


class GeometryOperator(Operator):
    """align / refine / smooth: tables of a whole shard in, one table out, on the run's shared body model.

    The base checks that every input table has the same (video_id, frame_index) rows as the first, turns an empty
    shard into an empty table, loads the body model in setup, and builds the output table from the columns that
    `compute` returns."""

    kind = "geometry"

    def setup(self) -> None:
        self._heavy_body_model = self.context.body_model_instance()

    def compute(self, inputs: dict[str, pa.Table]) -> Mapping[str, Any]:
        """The columns of the output table for non-empty, row-matched inputs."""
        raise NotImplementedError

    def process(self, inputs: dict[str, pa.Table], frames: Any = None) -> pa.Table:
        from .tables import check_same_keys

        first = self.inputs[0]
        for other in self.inputs[1:]:
            check_same_keys(inputs[first], inputs[other], first, other)
        if inputs[first].num_rows == 0:
            return schemas.empty(self.output)
        return schemas.build_table(self.output, self.compute(inputs))
