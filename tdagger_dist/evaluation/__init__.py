"""Evaluation: the campaign and bench reports, failure-detection monitors and AUPRC, TASR, read from run directories.

No ray. Autonomous success over seed blocks is ``rollouts.evaluate_success`` (re-exported here).
"""

from tdagger_dist.rollouts.autonomous import EVAL_SEED_BASE, SuccessSummary, evaluate_success

__all__ = ["EVAL_SEED_BASE", "SuccessSummary", "evaluate_success"]
