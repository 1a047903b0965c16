"""The NOCS / HouseCat6D category-level pose protocol: result-file IO, mAP, tables, ``PoseMAP``.

Public entry points (docs/reference-behaviour.md#evaluation):

* :func:`gce.metrics.evaluate.evaluate_path` / :func:`~gce.metrics.evaluate.evaluate_results`
  score result pickles / in-memory results and return
  :class:`~gce.metrics.evaluate.EvaluationResult` objects;
* :func:`gce.metrics.results_io.write_result` writes one standard result pickle;
* :class:`gce.metrics.posemap.PoseMAP` is the torchmetrics ``Metric`` for validation / test
  (imported lazily here so that ``import gce.metrics`` does not import torch).
"""

from __future__ import annotations

from typing import Any

from gce.metrics.evaluate import EvaluationResult, evaluate_path, evaluate_results
from gce.metrics.protocols import PROTOCOLS, Protocol, get_protocol
from gce.metrics.results_io import ImageResult, load_results, write_result

__all__ = [
    "PROTOCOLS",
    "EvaluationResult",
    "ImageResult",
    "PoseMAP",
    "Protocol",
    "evaluate_path",
    "evaluate_results",
    "get_protocol",
    "load_results",
    "write_result",
]


def __getattr__(name: str) -> Any:
    if name == "PoseMAP":
        from gce.metrics.posemap import PoseMAP

        return PoseMAP
    raise AttributeError(f"module 'gce.metrics' has no attribute {name!r}")
