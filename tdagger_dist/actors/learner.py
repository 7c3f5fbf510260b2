"""The learner: trains the base policy, fine-tunes it between rounds, constructs each round's gate, publishes weights.

Version k is the policy after k rounds (0: behaviour cloning on D_ID). Every version is a checkpoint in the run
directory's ``checkpoints/v<k>`` written before it is published, so a resumed campaign reloads it instead of
training again. :meth:`policy_message` is what collectors install (plain arrays, so under Ray it travels through the
object store once per version and is shared by every collector).

While it trains, the learner appends a progress report (step, total, loss, samples/s: ``learner.train.TrainProgress``)
every ``DEFAULT_PROGRESS_EVERY`` steps to ``RunDir.train_progress``, which it empties at every training's
start; the driver reads it with :func:`read_train_progress` while the ``train`` call is in flight (a file, because
under Ray an actor cannot call back into the driver, and an actor's method does not run while it trains).
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
from collections.abc import Iterator
from dataclasses import asdict
from typing import Any

import numpy as np

from tdagger_dist.actors.backend import ActorOptions
from tdagger_dist.core.jsonl import append_jsonl, read_jsonl
from tdagger_dist.learner.train import TrainConfig, TrainProgress, train_policy
from tdagger_dist.policy import (
    PolicyConfig,
    PolicyRunner,
    load_checkpoint,
    policy_message,
    save_checkpoint,
)
from tdagger_dist.rollouts.gate import agreement_distances, calibrate_agreement_tolerance, demo_query_scores, fit_gate
from tdagger_dist.sim import get_task, register_variants
from tdagger_dist.sim.factory import object_position_columns
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.run_dir import RunDir

logger = logging.getLogger(__name__)


def read_train_progress(run_dir: str | os.PathLike[str], version: int) -> list[dict[str, Any]]:
    """The progress reports of the training of ``version`` so far (empty before its first one).

    Each is ``{"version", "step", "total", "loss", "samples_per_s"}``; a retried training starts the list again.
    """
    return [e for e in read_jsonl(RunDir(run_dir).train_progress) if e.get("version") == version]


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block on ``n`` torch threads, then restore the process's count.

    Set per call, not once: on the local backend the collectors share the process, and each env they make sets
    one thread (``sim.factory``). Results then depend on the thread count alone, not on what ran before: the
    gate's agreement distances differed in the last float32 bit between the local and the Ray learner (measured).
    """
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS reports one)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


class Learner:
    """Owns the current policy; reads the store (read-only snapshots) to train and to construct the gate.

    ``policy`` is the campaign's ``policy:`` section: ``name`` (a registered architecture) and the
    ``PolicyConfig`` shape fields; ``obs_dim``/``act_dim`` come from the store.
    """

    #: By default no CPU reserved (it trains while the collectors idle; ``resources.learner_cpus`` overrides). Ray
    #: restarts it after a crash and retries the call in flight: a fine-tune starts again from the previous
    #: version's checkpoint on disk (the new version is saved only when it ends).
    actor_options = ActorOptions(max_restarts=-1, retry_calls=True, kills=("kill_at_step",))

    def __init__(
        self,
        run_dir: str | os.PathLike[str],
        task: str,
        *,
        policy: dict[str, Any] | None = None,
        threads: int = 0,
        variants: list[dict[str, Any]] | None = None,
        kill_at_step: int | None = None,
    ) -> None:
        # Ray sets OMP_NUM_THREADS=1 in workers without CPUs: train on the cores this process may run on (all the
        # node's, unless it was pinned, e.g. `taskset -c 1`, which its Ray workers inherit) unless told otherwise.
        self.threads = threads if threads > 0 else _usable_cores()
        self.run_dir = RunDir(run_dir)
        register_variants(variants or [])  # a user's variants (the campaign config's), in this worker too
        self.spec = get_task(task)
        spec = dict(policy or {})
        self.policy_name = str(spec.pop("name", "vla_flow"))
        self.policy_shape = spec
        #: Injected fault (``faults.learner_kill_at_step``): SIGKILL at this step of each fine-tune, once per version.
        self.kill_at_step = kill_at_step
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
        with torch_threads(self.threads):
            return self._train(version, train, seed=seed, rounds=rounds)

    def _train(self, version: int, train: dict[str, Any], *, seed: int, rounds: list[int] | None) -> dict[str, Any]:
        cfg = TrainConfig(
            steps=train["steps"],
            batch_size=train["batch_size"],
            lr=train["lr"],
            ratio=tuple(train["ratio"]),
            seed=seed,
            image_shift=train.get("image_shift", 0),
            ema=train.get("ema", 0.0),
            aux_weight=train.get("aux_weight", 0.0),
        )
        progress_path = self.run_dir.train_progress
        progress_path.write_text("")  # this training's reports only

        def report(p: TrainProgress) -> None:
            append_jsonl(progress_path, {"version": version, **asdict(p)}, fsync=False)

        with EpisodeStore.open(self.run_dir.store) as store:
            if version == 0:
                dims = {"obs_dim": store.dims["obs_dim"], "act_dim": store.dims["act_dim"]}
                if store.image_size is not None:  # a camera store: the policy takes its frames
                    dims["image_size"] = store.image_size[0]
                aux_columns = object_position_columns(self.spec.name) if cfg.aux_weight > 0 else None
                if aux_columns:  # the keypoints' auxiliary head: one output per object coordinate
                    dims["aux_dim"] = len(aux_columns)
                config = PolicyConfig(**dims, **self.policy_shape)
                result = train_policy(
                    store, config, cfg, ratio=(1, 0), policy_name=self.policy_name, on_progress=report,
                    aux_columns=aux_columns,
                )  # fmt: skip
            else:
                self.load(version - 1)
                if self.config is None:
                    raise RuntimeError(f"version {version - 1} loaded without a config")
                config = self.config
                aux_columns = None
                if cfg.aux_weight > 0:  # the base's auxiliary head goes on learning on the fine-tune's batches
                    if not config.aux_dim:
                        raise ValueError(
                            f"finetune.aux_weight={cfg.aux_weight} needs a policy with an auxiliary head (a keypoint "
                            "camera pi_0 trained with base.aux_weight > 0); this one has none"
                        )
                    aux_columns = object_position_columns(self.spec.name)
                result = train_policy(
                    store,
                    config,
                    cfg,
                    aux_columns=aux_columns,
                    init_weights=self.policy.state_dict(),
                    normalizer=self.normalizer,
                    rounds=rounds,
                    policy_name=self.policy_name,
                    on_step=self._maybe_kill if self.kill_at_step is not None else None,
                    on_progress=report,
                )
        save_checkpoint(
            self.run_dir.checkpoint(version),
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

    def _maybe_kill(self, step: int, loss: float) -> None:
        marker = self.run_dir.root / f"fault_learner_v{self.version + 1}_step_{self.kill_at_step}.done"
        if step == self.kill_at_step and not marker.exists():  # once per version: the retried fine-tune goes on
            marker.touch()
            logger.warning("learner: injected kill at fine-tune step %d", step)
            os.kill(os.getpid(), signal.SIGKILL)

    def load(self, version: int) -> int:
        """Make the stored checkpoint of ``version`` the current policy (resume); returns the version."""
        if version != self.version:
            path = self.run_dir.checkpoint(version)
            self.policy, self.config, self.normalizer, meta = load_checkpoint(path)
            if meta["version"] != version:
                raise ValueError(f"checkpoint {path} holds version {meta['version']}, expected {version}")
            self.version = version
        return self.version

    def has_checkpoint(self, version: int) -> bool:
        """True if version ``version`` was trained and saved."""
        return (self.run_dir.checkpoint(version) / "meta.json").is_file()

    # -- publication and gate ------------------------------------------------------------------------
    def policy_message(self) -> dict[str, Any]:
        """The current version as collectors install it: version, name, weights (numpy), config, normaliser."""
        if self.policy is None or self.config is None:
            raise RuntimeError("the learner has no policy yet: train or load a version first")
        return policy_message(self.policy, self.policy_name, self.config, self.normalizer, self.version)

    def construct_gate(self, rank: int, tolerance_quantile: float | None = None) -> dict[str, Any]:
        """The current policy's Bridge-PCA on D_ID and, with ``tolerance_quantile``, FTA's calibrated tolerance.

        Returns ``{"gate": state_dict, "agreement": {...}, "demo_scores": [...]}``; ``agreement`` holds the
        quantiles of the ID-demo block distances and ``tolerance`` (None when not calibrated); ``demo_scores`` the
        gate's score at each ID demo's query rows (a time-indexed threshold's reference, ``demo_query_scores``).
        """
        if self.policy is None or self.config is None:
            raise RuntimeError("the learner has no policy yet: train or load a version first")
        runner = PolicyRunner(self.policy, self.normalizer, self.spec.instruction)
        with torch_threads(self.threads), EpisodeStore.open(self.run_dir.store) as store:
            gate = fit_gate(runner, store, rank)
            distances = agreement_distances(runner, store, self.config.execute)
            scores = demo_query_scores(runner, store, gate, self.config.execute)
        agreement = {
            "blocks": int(distances.size),
            "median": float(np.median(distances)),
            "q90": float(np.quantile(distances, 0.9, method="higher")),
            "below_0.05": float(np.mean(distances <= 0.05)),
            "tolerance": None,
        }
        if tolerance_quantile is not None:
            agreement["tolerance"] = calibrate_agreement_tolerance(distances, tolerance_quantile)
        return {"gate": gate.state_dict(), "agreement": agreement, "demo_scores": scores}
