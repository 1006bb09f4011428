"""Evaluation that mirrors the paper's tables (the paper's Sections 4-5 and appendix "Evaluation
Details").

``evaluate`` runs N trials per task of saved policies on fixed seeds disjoint from training,
in parallel and resumable; ``summarise`` gives successes / trials, the success rate with its
Wilson 95 % interval and the manipulation score, per level and per task, and the failure taxonomy;
``success_table`` formats it. The experiments are a registry (``dwamlib.eval.experiments``), each
run under a ``Protocol``; ``dwamlib.eval.reproduce`` chains them.
"""

from dwamlib.eval.protocol import PAPER_LATENCY, Protocol
from dwamlib.eval.tables import success_table
from dwamlib.rollout import EVAL_SEED_OFFSET, EvalConfig, evaluate, run_trial, summarise

__all__ = [
    "EVAL_SEED_OFFSET",
    "PAPER_LATENCY",
    "EvalConfig",
    "Protocol",
    "evaluate",
    "run_trial",
    "success_table",
    "summarise",
]
