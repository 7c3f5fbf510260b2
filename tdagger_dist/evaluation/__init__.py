"""Evaluation: autonomous rollouts and success (AUPRC, TASR and baselines come next). No ray."""

from tdagger_dist.evaluation.rollout import EVAL_SEED_BASE, Rollout, SuccessSummary, evaluate_success, run_rollout

__all__ = ["EVAL_SEED_BASE", "Rollout", "SuccessSummary", "evaluate_success", "run_rollout"]
