"""Evaluation: retrieval (a faiss index built once and searched many times, with a torch fallback), recall
metrics, and whole evaluations as a library call (:func:`evaluate` of an :class:`EvalRequest`, what
eval.py runs)."""

from .metrics import (
    RecallResult,
    RecallTable,
    ThresholdRecall,
    average_recall_over_pairs,
    chance_recall,
    recall_at_k,
    recall_at_one_percent,
    recall_result,
    recall_table,
    recall_table_from_index,
    recall_table_from_scores,
)
from .request import EvalError, EvalRequest
from .retrieval import DescriptorIndex, positives, search

__all__ = [
    "DescriptorIndex",
    "EvalError",
    "EvalRequest",
    "EvalResult",
    "RecallResult",
    "RecallTable",
    "ThresholdRecall",
    "average_recall_over_pairs",
    "chance_recall",
    "evaluate",
    "positives",
    "recall_at_k",
    "recall_at_one_percent",
    "recall_result",
    "recall_table",
    "recall_table_from_index",
    "recall_table_from_scores",
    "search",
]


def __getattr__(name: str):
    # the orchestration imports the model and data modules, which import this package: loaded on first use
    if name in ("evaluate", "EvalResult"):
        from . import run

        return getattr(run, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
