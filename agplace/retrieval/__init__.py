"""Retrieval, the layer below training, diagnostics and evaluation alike: a faiss index built once and
searched many times (with a torch fallback), ground-truth positives within a radius, recall metrics, and
the learned whitening of descriptors. Nothing here imports the model, the data module or the evaluation.

Modules: :mod:`~agplace.retrieval.index` (search, positives), :mod:`~agplace.retrieval.metrics`
(R@K, R@1%, AR@1 over sequence pairs, chance), :mod:`~agplace.retrieval.whitening`."""

from .index import DescriptorIndex, positives, search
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

__all__ = [
    "DescriptorIndex",
    "RecallResult",
    "RecallTable",
    "ThresholdRecall",
    "average_recall_over_pairs",
    "chance_recall",
    "positives",
    "recall_at_k",
    "recall_at_one_percent",
    "recall_result",
    "recall_table",
    "recall_table_from_index",
    "recall_table_from_scores",
    "search",
]
