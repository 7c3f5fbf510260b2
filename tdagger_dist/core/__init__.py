"""The method's numpy-only core: Bridge-PCA gate, FTA threshold adaptation. No ray, torch or mani_skill."""

from tdagger_dist.core.bridge_pca import DEFAULT_ALPHA, BridgePCA
from tdagger_dist.core.fta import FeedbackGuidedThresholdAdaptation, TimingFeedback, TimingFeedbackRule, timing_cue

__all__ = [
    "DEFAULT_ALPHA",
    "BridgePCA",
    "FeedbackGuidedThresholdAdaptation",
    "TimingFeedback",
    "TimingFeedbackRule",
    "timing_cue",
]
