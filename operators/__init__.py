"""The operators of the method, one module each, and their backends (operators/backends/).

Image operators, per frame batch of one video:  keypoints -> detect -> body, hand; keypoints -> face
Geometry operators, per shard:                   align -> depth, refine -> smooth

The order is not written anywhere: `pipeline()` reads it from each operator's declared `inputs` and `output`
(operators/graph.py). Adding an operator is one module and one line in `OPERATORS`.
"""
from __future__ import annotations

import functools
import importlib
from typing import TYPE_CHECKING, Any

from .graph import Graph, GraphError, build_graph

if TYPE_CHECKING:
    from .base import Operator

__all__ = ["OPERATORS", "Graph", "GraphError", "build_operators", "operator_class", "pipeline"]

#: Registration: operator name -> "module:Class". Imported lazily (operator modules import torch).
OPERATORS: dict[str, str] = {
    "keypoints": "tamaththul3d.operators.keypoints:KeypointsOperator",
    "detect": "tamaththul3d.operators.detect:DetectOperator",
    "body": "tamaththul3d.operators.body:BodyOperator",
    "hand": "tamaththul3d.operators.hand:HandOperator",
    "face": "tamaththul3d.operators.face:FaceOperator",
    "align": "tamaththul3d.operators.align:AlignOperator",
    "depth": "tamaththul3d.operators.depth:DepthOperator",
    "refine": "tamaththul3d.operators.refine:RefineOperator",
    "smooth": "tamaththul3d.operators.smooth:SmoothOperator",
}


def operator_class(name: str) -> type["Operator"]:
    if name not in OPERATORS:
        raise KeyError(f"no operator named {name!r}; operators: {', '.join(OPERATORS)}")
    module, cls = OPERATORS[name].split(":")
    return getattr(importlib.import_module(module), cls)


@functools.cache
def pipeline() -> Graph:
    """The registered operators, ordered from their declarations (computed once per process)."""
    return build_graph([operator_class(n) for n in OPERATORS])


def build_operators(run_config: Any, names: tuple[str, ...] | None = None) -> dict[str, "Operator"]:
    """Construct (cheaply, without loading models) the operators of a run, in pipeline order. `run_config` is
    the run's workflow.config.Config; each operator takes its own section of it plus the run context."""
    order = pipeline().names
    chosen = order if names is None else tuple(n for n in order if n in set(names))
    unknown = set(names or ()) - set(order)
    if unknown:
        raise KeyError(f"no operator named {sorted(unknown)}; operators: {', '.join(order)}")
    return {n: operator_class(n).from_run_config(run_config) for n in chosen}
