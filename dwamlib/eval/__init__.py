"""Evaluation that mirrors the paper's tables (DESIGN section 8).

``evaluate`` runs N trials per task of saved policies on fixed seeds disjoint from training,
in parallel and resumable; ``summarise`` gives successes / trials, the success rate with its
Wilson 95 % interval and the manipulation score, per level and per task, and the failure taxonomy.
"""

from dwamlib.eval.rollout import (
    EVAL_SEED_OFFSET,
    EvalConfig,
    evaluate,
    markdown_table,
    run_trial,
    summarise,
)

__all__ = ["EVAL_SEED_OFFSET", "EvalConfig", "evaluate", "markdown_table", "run_trial", "summarise"]
