"""[body] / [hand] backend = "python": run a user's own Python class, e.g. the original PyTorch SMPLer-X or WiLoR.

Set `plugin = "package.module:ClassName"` in the operator's config section (the package must be importable in
the worker's environment). The class implements the same small protocol as the built-in backends:

    class MyHandEstimator:
        hand_pose_convention = "flat"        # hand plugins only: "flat" | "mean_relative"
        left_hand_mirrored = "true"          # hand plugins only: "true" | "false"
        betas_std = 0.5                      # body plugins, optional: the shape's error per beta (shape-space
                                             #   std; the body table's betas_std, the arms' shape-step prior)

        def __init__(self, config, context): # its [body] / [hand] section and the run context (body model
            ...                              #   config: context.body_model_instance()); cheap and picklable
        def setup(self):                     # load weights once per worker (optional)
            ...
        def identity(self) -> dict:          # provenance: model name, checkpoint hash, versions (optional)
            ...
        def resources(self) -> dict:         # what a worker must reserve, e.g. {"CPU": 1, "GPU": 1} (optional)
            ...
        def predict(self, frames, inputs, stats):
            # frames: operators.base.FrameBatch (images (N, H, W, 3) uint8 RGB, frame_indices, timestamps_s,
            #   original_width/height, scale = processed / original: report pixels of the ORIGINAL frame);
            # inputs: {"keypoints": pa.Table, "detections": pa.Table} (hand) or the body operator's inputs, rows
            #   for these frames (operators.keypoints.rows_for_frames aligns them);
            # stats: wrap the network call in `with operators.base.ModelTimer(stats): ...`.
            # Return the columns of the output table ("hands" or "body", see schemas/) for these N frames as a
            # dict of numpy arrays (fixed-size fields as (N, *shape)), or a ready pa.Table (its columns are taken).
            ...

Hand plugins MUST declare the two conventions (the hands table requires them; `align` converts from them).
"""
from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any, Mapping

from tamaththul3d import schemas
from tamaththul3d.operators.base import OperatorContext

if TYPE_CHECKING:
    import pyarrow as pa

    from tamaththul3d.operators.base import FrameBatch, OperatorStats


class PluginError(ValueError):
    """The configured plugin cannot be loaded or does not implement the protocol."""


def load_plugin_class(spec: str | None, section: str) -> type:
    """Import "package.module:ClassName" and return the class; PluginError says what is wrong and how to fix it."""
    if not spec:
        raise PluginError(f"[{section}] backend = \"python\" needs [{section}] plugin = \"package.module:ClassName\" "
                          "(a class implementing the backend protocol, see operators/backends/python_plugin.py)")
    module_name, sep, class_name = spec.partition(":")
    if not sep or not module_name or not class_name or ":" in class_name:
        raise PluginError(f"[{section}] plugin = {spec!r} is not of the form \"package.module:ClassName\"")
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise PluginError(f"[{section}] plugin = {spec!r}: cannot import module {module_name!r} ({e}). Install the "
                          "package in the worker's environment or fix the module path") from e
    cls = getattr(module, class_name, None)
    if cls is None or not isinstance(cls, type):
        found = sorted(n for n, v in vars(module).items() if isinstance(v, type) and not n.startswith("_"))
        raise PluginError(f"[{section}] plugin = {spec!r}: module {module_name!r} has no class {class_name!r}; "
                          f"classes there: {found}")
    if not callable(getattr(cls, "predict", None)):
        raise PluginError(f"[{section}] plugin = {spec!r}: {class_name} has no predict(frames, inputs, stats) method")
    return cls


class _PythonBackend:
    section: str

    def __init__(self, config: Any, context: OperatorContext):
        self.plugin_spec = config.plugin
        cls = load_plugin_class(self.plugin_spec, self.section)
        try:
            self.plugin = cls(config, context)
        except Exception as e:
            raise PluginError(f"[{self.section}] plugin = {self.plugin_spec!r}: constructing {cls.__name__}(config, context) "
                              f"failed: {type(e).__name__}: {e}") from e

    def setup(self) -> None:
        setup = getattr(self.plugin, "setup", None)
        if callable(setup):
            setup()

    def identity(self) -> dict[str, Any]:
        ident = getattr(self.plugin, "identity", None)
        own = dict(ident()) if callable(ident) else {}
        return {"plugin": self.plugin_spec, **own}

    def resources(self) -> dict[str, float]:
        """The plugin's own `resources()` (e.g. {"CPU": 1, "GPU": 1} for a PyTorch model on CUDA), else one CPU."""
        wants = getattr(self.plugin, "resources", None)
        return dict(wants()) if callable(wants) else {"CPU": 1.0}

    def predict(self, frames: "FrameBatch", inputs: Mapping[str, "pa.Table"],
                stats: "OperatorStats") -> Mapping[str, Any]:
        import pyarrow as pa

        from tamaththul3d.operators.base import table_columns
        out = self.plugin.predict(frames, inputs, stats)
        if isinstance(out, pa.Table):  # a plugin may hand back a ready table: the one type backends return is columns
            self.check_table(out)
            return table_columns(out)
        return out

    def check_table(self, table: Any) -> None:
        """What a plugin's ready table must agree with (hands: its metadata and the declared conventions)."""
        return None


class PythonBodyBackend(_PythonBackend):
    """[body] backend = "python": delegates to [body] plugin, which may declare its shape uncertainty `betas_std`
    (the body table's column; operators/body.py)."""
    name = "python"
    section = "body"

    def __init__(self, config: Any, context: OperatorContext):
        super().__init__(config, context)
        declared = getattr(self.plugin, "betas_std", None)
        if declared is not None:
            if not (isinstance(declared, (int, float)) and declared > 0):
                raise PluginError(f"[body] plugin = {self.plugin_spec!r}: betas_std = {declared!r} must be a number "
                                  f"> 0 (shape-space standard deviations per beta), or left undeclared")
            self.betas_std = float(declared)


class PythonHandBackend(_PythonBackend):
    """[hand] backend = "python": delegates to [hand] plugin, which declares the hand conventions."""
    name = "python"
    section = "hand"

    def __init__(self, config: Any, context: OperatorContext):
        super().__init__(config, context)
        for key, allowed in schemas.REQUIRED_METADATA["hands"].items():
            value = getattr(self.plugin, key, None)
            if value not in allowed:
                raise PluginError(f"[hand] plugin = {self.plugin_spec!r}: the class must declare {key} as one of "
                                  f"{allowed} (a class attribute), got {value!r}")

    @property
    def hand_pose_convention(self) -> str:
        return self.plugin.hand_pose_convention

    @property
    def left_hand_mirrored(self) -> str:
        return self.plugin.left_hand_mirrored

    def check_table(self, table: Any) -> None:
        """A hand plugin's table may carry the conventions in its metadata: they must be the declared ones."""
        declared = {k: getattr(self.plugin, k) for k in schemas.REQUIRED_METADATA["hands"]}
        meta = {k: (table.schema.metadata or {}).get(k.encode(), b"").decode() for k in declared}
        clash = {k: v for k, v in meta.items() if v and v != "unset" and v != declared[k]}
        if clash:
            raise ValueError(f"hand backend 'python' returned a table whose metadata {clash} contradicts its "
                             f"declared conventions {declared}")
