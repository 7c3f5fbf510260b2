"""The Ray-free episode loops that every layer above shares. No ray.

Autonomous rollouts, gated episodes, acquisition rules, and gate construction (fit, gamma_B, FTA's agreement
tolerance); collectors (``actors``) run them under either backend.
"""

from tdagger_dist.rollouts.acquisition import (
    AcquisitionRule,
    Query,
    RuleContext,
    RuleSpec,
    acquisition_names,
    get_acquisition,
    make_rule,
    make_scorer,
    register_acquisition,
)
from tdagger_dist.rollouts.autonomous import EVAL_SEED_BASE, Rollout, SuccessSummary, evaluate_success, run_rollout
from tdagger_dist.rollouts.gated import GatedEpisode, run_gated_episode, to_episode

__all__ = [
    "EVAL_SEED_BASE",
    "AcquisitionRule",
    "GatedEpisode",
    "Query",
    "Rollout",
    "RuleContext",
    "RuleSpec",
    "SuccessSummary",
    "acquisition_names",
    "evaluate_success",
    "get_acquisition",
    "make_rule",
    "make_scorer",
    "register_acquisition",
    "run_gated_episode",
    "run_rollout",
    "to_episode",
]
