"""Torch policies: the default VLA-style flow policy, bridge-feature taps, normalisation, checkpoints. No ray."""

from tdagger_dist.policy.checkpoint import (
    load_checkpoint,
    load_runner,
    load_weights_bytes,
    load_weights_numpy,
    policy_message,
    save_checkpoint,
    weights_to_bytes,
    weights_to_numpy,
)
from tdagger_dist.policy.config import POLICIES, PolicyConfig, make_policy, policy_names, register_policy
from tdagger_dist.policy.instruction import embed_instruction, embed_instructions
from tdagger_dist.policy.model import Bridge, FlowActionExpert, PolicyRunner, VLAFlowPolicy, image_kwargs
from tdagger_dist.policy.normalize import ACTION_STD_FLOOR, OBS_STD_FLOOR, Normalizer
from tdagger_dist.policy.taps import BridgeTap, MethodTap

__all__ = [
    "ACTION_STD_FLOOR",
    "OBS_STD_FLOOR",
    "POLICIES",
    "Bridge",
    "BridgeTap",
    "FlowActionExpert",
    "MethodTap",
    "Normalizer",
    "PolicyConfig",
    "PolicyRunner",
    "VLAFlowPolicy",
    "embed_instruction",
    "embed_instructions",
    "image_kwargs",
    "load_checkpoint",
    "load_runner",
    "load_weights_bytes",
    "load_weights_numpy",
    "make_policy",
    "policy_names",
    "register_policy",
    "save_checkpoint",
    "weights_to_bytes",
    "policy_message",
    "weights_to_numpy",
]
