"""The learner: trains the base policy, fine-tunes it between rounds, publishes versioned weights.

Version k is the policy after k rounds (0: behaviour cloning on D_ID). Every version is a checkpoint in
``run_dir/checkpoints/v<k>`` written before it is published, so a resumed campaign reloads it instead of training
again. :meth:`policy_message` is what collectors install (plain arrays, so it travels through Ray's object store
once per version and is shared by every collector).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from tdagger_dist.campaign.sequential import fit_gate
from tdagger_dist.learner.train import TrainConfig, train_policy
from tdagger_dist.policy import (
    PolicyConfig,
    PolicyRunner,
    load_checkpoint,
    save_checkpoint,
    weights_to_numpy,
)
from tdagger_dist.sim import get_task
from tdagger_dist.storage import EpisodeStore


def checkpoint_dir(run_dir: str | os.PathLike[str], version: int) -> Path:
    """Where policy version ``version`` of a campaign lives."""
    return Path(run_dir) / "checkpoints" / f"v{version}"


class Learner:
    """Owns the current policy; reads the store (read-only snapshots) to train and to fit the gate."""

    def __init__(
        self, run_dir: str | os.PathLike[str], store_path: str | os.PathLike[str], task: str, *, threads: int = 0
    ) -> None:
        import torch

        # Ray sets OMP_NUM_THREADS=1 in workers without CPUs: train on the node's cores unless told otherwise.
        torch.set_num_threads(threads if threads > 0 else os.cpu_count() or 1)
        self.run_dir, self.store_path = Path(run_dir), Path(store_path)
        self.spec = get_task(task)
        self.version = -1
        self.policy: Any = None
        self.config: PolicyConfig | None = None
        self.normalizer: Any = None

    # -- training ------------------------------------------------------------------------------------
    def train(
        self, version: int, train: dict[str, Any], *, seed: int, rounds: list[int] | None = None
    ) -> dict[str, Any]:
        """Train version ``version``: from scratch on D_ID (0) or from version ``version - 1`` on D_ID + corrections.

        ``rounds`` restricts the corrections to those rounds (None: all). Returns the training summary.
        """
        cfg = TrainConfig(
            steps=train["steps"],
            batch_size=train["batch_size"],
            lr=train["lr"],
            ratio=tuple(train["ratio"]),
            seed=seed,
        )
        with EpisodeStore.open(self.store_path) as store:
            if version == 0:
                config = PolicyConfig(obs_dim=store.dims["obs_dim"], act_dim=store.dims["act_dim"])
                result = train_policy(store, config, cfg, ratio=(1, 0))
            else:
                self.load(version - 1)
                assert self.config is not None
                config = self.config
                result = train_policy(
                    store,
                    config,
                    cfg,
                    init_weights=self.policy.state_dict(),
                    normalizer=self.normalizer,
                    rounds=rounds,
                )
        save_checkpoint(
            checkpoint_dir(self.run_dir, version),
            result.policy,
            config,
            result.normalizer,
            version=version,
            extra={"task": self.spec.name, "train_steps": cfg.steps, "final_loss": result.losses[-1]},
        )
        self.policy, self.config, self.normalizer, self.version = result.policy, config, result.normalizer, version
        return {
            "policy_version": version,
            "train_steps": cfg.steps,
            "final_loss": float(result.losses[-1]),
            "seconds": result.seconds,
            "samples_per_s": result.samples_per_s,
        }

    def load(self, version: int) -> int:
        """Make the stored checkpoint of ``version`` the current policy (resume); returns the version."""
        if version != self.version:
            path = checkpoint_dir(self.run_dir, version)
            self.policy, self.config, self.normalizer, meta = load_checkpoint(path)
            if meta["version"] != version:
                raise ValueError(f"checkpoint {path} holds version {meta['version']}, expected {version}")
            self.version = version
        return self.version

    def has_checkpoint(self, version: int) -> bool:
        """True if version ``version`` was trained and saved."""
        return (checkpoint_dir(self.run_dir, version) / "meta.json").is_file()

    # -- publication and gate ------------------------------------------------------------------------
    def policy_message(self) -> dict[str, Any]:
        """The current version as collectors install it: version, weights (numpy), config, normaliser state."""
        if self.policy is None or self.config is None:
            raise RuntimeError("the learner has no policy yet: train or load a version first")
        return {
            "version": self.version,
            "weights": weights_to_numpy(self.policy),
            "config": self.config.model_dump(mode="json"),
            "normalizer": self.normalizer.state_dict(),
        }

    def fit_gate(self, rank: int) -> dict[str, Any]:
        """Bridge-PCA fitted on the current policy's bridge features of every stored ID-demo observation."""
        if self.policy is None:
            raise RuntimeError("the learner has no policy yet: train or load a version first")
        runner = PolicyRunner(self.policy, self.normalizer, self.spec.instruction)
        with EpisodeStore.open(self.store_path) as store:
            return fit_gate(runner, store, rank).state_dict()
