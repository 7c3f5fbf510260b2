"""The campaign logger: owns the one W&B run and the campaign-level dashboard metrics; the others feed it.

Every logged dict is also appended to ``run_dir/metrics.jsonl`` (the W&B-independent record). W&B's mode is the
config's, else ``$WANDB_MODE``, else ``online`` when ``$WANDB_API_KEY`` is set, else ``offline`` (files under
``run_dir/wandb``; ``wandb sync`` uploads them later); tests run with ``WANDB_MODE=disabled``. A rerun of the same
campaign resumes the same W&B run id.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
from typing import Any, Final

from tdagger_dist.actors.backend import ActorOptions
from tdagger_dist.actors.metrics import counter, gauge
from tdagger_dist.core.jsonl import append_jsonl
from tdagger_dist.storage.run_dir import RunDir

logger = logging.getLogger(__name__)

METRICS_NAME = RunDir.METRICS
#: A training's progress (``event: train``, logged by the driver from the learner's reports).
TRAIN_STEP: Final = "train/step"
TRAIN_LOSS: Final = "train/loss"
TRAIN_SAMPLES_PER_S: Final = "train/samples_per_s"


class CampaignLogger:
    """One W&B run per campaign (id = the campaign name + run-dir hash), plus ``metrics.jsonl`` and Ray gauges."""

    actor_options = ActorOptions()  # no CPU, no restart (it owns the W&B run)

    def __init__(
        self,
        run_dir: str | os.PathLike[str],
        *,
        name: str,
        config: dict[str, Any],
        project: str = "tdagger_dist",
        mode: str | None = None,
        entity: str | None = None,
    ) -> None:
        rd = RunDir(run_dir)
        self.run_dir = rd.root
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.path = rd.metrics
        self.mode = mode or os.environ.get("WANDB_MODE") or ("online" if os.environ.get("WANDB_API_KEY") else "offline")
        if self.mode not in ("online", "offline", "disabled"):
            raise ValueError(f"wandb mode={self.mode!r} must be one of online, offline, disabled")
        self._run: Any = None
        if self.mode != "disabled":
            import wandb

            run_id = f"{name}-{hashlib.sha1(str(self.run_dir.resolve()).encode()).hexdigest()[:8]}"
            try:
                self._run = wandb.init(
                    project=project,
                    entity=entity,
                    name=name,
                    id=run_id,
                    resume="allow",
                    dir=str(rd.wandb),
                    mode=self.mode,  # type: ignore[arg-type]
                    config=config,
                )
            except Exception as err:  # noqa: BLE001 - monitoring must not stop a campaign; metrics.jsonl has it all
                # e.g. wandb-core not answering within its 30 s on a saturated machine (measured: 2 cores, a bench
                # and a fleet run beside it)
                logger.warning("W&B did not start (%s: %s); continuing without it, every metric is in %s",
                               type(err).__name__, err, self.path)  # fmt: skip
                self._run = None
        self._gamma = gauge("tdagger_gamma", "current takeover threshold gamma", ("task",))
        self._budget = gauge("tdagger_budget_actions", "expert actions of the round's budget", ("round", "kind"))
        self._interventions = counter("tdagger_interventions", "expert takeovers", ("task",))
        self._episodes = counter("tdagger_episodes", "gated episodes finished", ("task",))
        self._experts = gauge("tdagger_experts", "the expert pool's figures of the round", ("round", "figure"))

    def log(self, metrics: dict[str, Any]) -> None:
        """Record one flat dict (JSON numbers/strings) in metrics.jsonl and W&B."""
        append_jsonl(self.path, metrics, fsync=False)
        if self._run is not None:
            self._run.log({k: v for k, v in metrics.items() if isinstance(v, int | float | bool)})

    def episode(self, task: str, round: int, gamma: float | None, takeover: bool, ledger: dict[str, Any]) -> None:
        """One finished gated episode: gamma, intervention count and the budget for the dashboard and W&B."""
        tags = {"task": task}
        self._episodes.inc(1.0, tags)
        if takeover:
            self._interventions.inc(1.0, tags)
        if gamma is not None and math.isfinite(gamma):
            self._gamma.set(gamma, tags)
        for kind in ("retained", "spent", "wasted"):
            self._budget.set(float(ledger.get(kind, 0)), {"round": str(round), "kind": kind})
        self.log(
            {
                "event": "episode",
                "round": round,
                "gamma": gamma,
                "takeover": takeover,
                **{f"budget/{k}": ledger.get(k, 0) for k in ("retained", "spent", "wasted")},
            }
        )

    def experts(self, round: int, figures: dict[str, float]) -> None:
        """The expert pool's figures of a round (wait, utilization, queue, interventions, ROHE) for the dashboard."""
        for key, value in figures.items():
            if isinstance(value, int | float) and math.isfinite(value):
                self._experts.set(float(value), {"round": str(round), "figure": key})
        self.log({"event": "experts", "round": round, **{f"experts/{k}": v for k, v in figures.items()}})

    def table(self, key: str, rows: list[dict[str, Any]], images: dict[str, str] | None = None) -> None:
        """A results table (one dict per row, the same keys) and figures (name -> PNG path) as W&B media."""
        if self._run is None or not rows:
            return
        import wandb

        columns = list(rows[0])
        media: dict[str, Any] = {key: wandb.Table(columns=columns, data=[[r.get(c) for c in columns] for r in rows])}
        media.update({name: wandb.Image(path) for name, path in (images or {}).items()})
        self._run.log(media)

    def summary(self, values: dict[str, Any]) -> None:
        """Values for the W&B run summary (e.g. the last round's success rates)."""
        if self._run is not None:
            self._run.summary.update(values)

    def finish(self) -> None:
        """Close the W&B run (files flushed)."""
        if self._run is not None:
            self._run.finish()
            self._run = None
