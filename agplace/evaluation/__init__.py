"""Evaluation: retrieval (a faiss index built once and searched many times, with a torch fallback), recall
metrics."""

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
from .retrieval import DescriptorIndex, positives, search

__all__ = ["DescriptorIndex", "RecallResult", "RecallTable", "ThresholdRecall", "average_recall_over_pairs",
           "chance_recall", "positives", "recall_at_k", "recall_at_one_percent", "recall_result", "recall_table",
           "recall_table_from_index", "recall_table_from_scores", "search"]
