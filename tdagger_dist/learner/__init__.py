"""Torch training: behaviour cloning and mixed ID/correction fine-tuning from the store. No ray."""

from tdagger_dist.learner.train import TrainConfig, TrainProgress, TrainResult, fit_normalizer, train_policy

__all__ = ["TrainConfig", "TrainProgress", "TrainResult", "fit_normalizer", "train_policy"]
