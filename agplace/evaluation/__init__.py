"""Evaluation: retrieval (faiss with a torch fallback), recall metrics."""

from .metrics import RecallResult, recall_at_k, recall_at_one_percent, recall_result
from .retrieval import positives, search

__all__ = ["RecallResult", "positives", "recall_at_k", "recall_at_one_percent", "recall_result", "search"]
