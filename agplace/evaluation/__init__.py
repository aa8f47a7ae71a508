"""Evaluation, the layer above the model, the data module and retrieval: whole evaluations as a library
call (:func:`evaluate` of an :class:`EvalRequest`, what ``agplace-eval`` runs), with checkpoint loading,
descriptor extraction, the geometric baseline's rows, re-ranking and the report. The search and the
metrics it uses are :mod:`agplace.retrieval`."""

from .request import EvalError, EvalRequest
from .run import EvalResult, evaluate

__all__ = ["EvalError", "EvalRequest", "EvalResult", "evaluate"]
