"""The multi-round campaign driver: TimelyDAgger's Algorithm 1 on Ray actors, resumable phase by phase.

A run directory holds everything::

    run_dir/
      config.yaml            the resolved config tree (a rerun must match it)
      phases.jsonl           one line per completed phase (the resume points), fsynced
      incarnations.jsonl     one line per collector start or restart (episode ids never collide)
      threshold_log.jsonl    the threshold server's log (gamma per task, every FTA update)
      store/                 the episode store: D_ID demos and every round's corrections, budget ledgers
      gates/round_<r>.npz    the round's fitted and calibrated Bridge-PCA
      checkpoints/v<k>/      policy version k (after k rounds)
      metrics.jsonl, wandb/  what the logger recorded
      report.md, plots/      the campaign report

Phases: ``demos`` and ``base`` (+ its ``evaluate``) once, then per round ``gate`` -> ``collect`` -> ``finetune``
-> ``evaluate``. Rerunning on the same run dir skips every phase recorded in ``phases.jsonl``; an interrupted
collection continues where the store and the threshold log stand (the store never retains past the budget; the
server restores gamma from its log), an interrupted training or evaluation is redone from its start.

The driver needs a connected Ray (``ray.init`` by the caller); it never prints: progress goes to a
:class:`Progress` the caller passes.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import ray

from tdagger_dist.actors.factory import (
    collector_actor,
    learner_actor,
    logger_actor,
    server_name,
    store_writer_actor,
    threshold_server_actor,
)
from tdagger_dist.actors.threshold_server import read_log
from tdagger_dist.campaign.collect import collect_distributed, restart_collector
from tdagger_dist.campaign.config import CampaignConfig, config_to_yaml, save_config
from tdagger_dist.campaign.sequential import CALIBRATION_SEED_BASE
from tdagger_dist.core import BridgePCA
from tdagger_dist.core.episode import EpisodeId
from tdagger_dist.core.jsonl import append_jsonl
from tdagger_dist.evaluation.report import read_phases
from tdagger_dist.evaluation.rollout import EVAL_SEED_BASE
from tdagger_dist.sim.demos import DEMO_SEED_BASE

logger = logging.getLogger(__name__)

PHASES_NAME = "phases.jsonl"
INCARNATIONS_NAME = "incarnations.jsonl"
STORE_NAME = "store"


class Progress:
    """Where the driver reports progress; the default does nothing (the CLI draws bars and prints summaries)."""

    @contextmanager
    def phase(self, name: str, round: int | None, total: int | None) -> Iterator[Callable[..., None]]:
        """A running phase; the yielded ``advance(n=1, **fields)`` marks work done."""
        yield lambda n=1, **fields: None

    def skipped(self, name: str, round: int | None, record: dict[str, Any]) -> None:
        """A phase already recorded in the run dir (resume)."""

    def round_done(self, summary: dict[str, Any]) -> None:
        """One round finished (its summary: gamma, budget, success)."""


class PhaseLog:
    """``phases.jsonl``: the completed phases of a campaign, in order (a torn last line is ignored)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.entries = read_phases(path)

    def get(self, phase: str, round: int | None) -> dict[str, Any] | None:
        """The record of a completed phase, or None."""
        for e in self.entries:
            if e["phase"] == phase and e["round"] == round:
                return e
        return None

    def record(self, phase: str, round: int | None, payload: dict[str, Any]) -> dict[str, Any]:
        """Mark a phase completed (durably) with its results."""
        entry = {"phase": phase, "round": round, **payload, "at": datetime.now(UTC).isoformat(timespec="seconds")}
        append_jsonl(self.path, entry)
        self.entries.append(entry)
        return entry


class Campaign:
    """One campaign in one run directory; :meth:`run` does every remaining phase of every round."""

    def __init__(self, config: CampaignConfig, run_dir: str | os.PathLike[str], *, progress: Progress | None = None):
        self.config = config
        self.run_dir = Path(run_dir).resolve()
        self.progress = progress or Progress()
        self.store_path = self.run_dir / STORE_NAME
        self.phases = PhaseLog(self.run_dir / PHASES_NAME)
        self._actors_up = False

    # -- the campaign ----------------------------------------------------------------------------------
    def run(self) -> list[dict[str, Any]]:
        """Run (or resume) the whole campaign; returns every phase record. Needs ``ray.init`` first."""
        if not ray.is_initialized():
            raise RuntimeError("Campaign.run needs a connected Ray: call ray.init(...) first")
        save_config(self.config, self.run_dir)
        self.phases = PhaseLog(self.run_dir / PHASES_NAME)  # after save_config accepted the run dir
        self._start_actors()
        try:
            self.collect_demos()
            self.train_base()
            for r in range(self.config.rounds):
                self.run_round(r)
            self.logger.summary.remote(self.final_summary())
        finally:
            self._stop_actors()
        return self.phases.entries

    def run_round(self, r: int) -> dict[str, Any]:
        """Algorithm 1, round ``r``: gate construction, threshold reset, collection, policy update, evaluation, log."""
        self.publish(version=r)  # pi_r on every collector
        gamma_b = self.construct_gate(r)  # Bridge-PCA on bridge features of D_ID; gamma_B on successful ID rollouts
        self.collect(r, gamma_b)  # gated episodes, FTA updates on the server, until B retained expert actions
        self.finetune(r)  # pi_{r+1} on D_ID and the corrections of rounds <= r, fixed ratio per batch
        self.evaluate(r, version=r + 1)  # ID/OOD success of pi_{r+1} without assistance
        summary = self.round_summary(r)
        self.logger.log.remote({"event": "round", **_flat(summary)})
        self.progress.round_done(summary)
        return summary

    # -- phases ----------------------------------------------------------------------------------------
    def collect_demos(self) -> dict[str, Any]:
        """D_ID: ``demos.episodes`` successful oracle demonstrations, in parallel on the collectors."""
        done = self.phases.get("demos", None)
        if done is not None:
            self.progress.skipped("demos", None, done)
            return done
        n, start = self.config.demos.episodes, time.perf_counter()
        kept: dict[int, Any] = {}
        offset = 0
        with self.progress.phase("demos", None, n) as advance:
            while len(kept) < n:
                if offset > 2 * n + 10:
                    raise RuntimeError(f"the oracle failed too often on {self.config.task}: {len(kept)} of {offset}")
                batch = range(offset, offset + n - len(kept))
                calls = [("demo", (DEMO_SEED_BASE + k, self._demo_id(k)), {}) for k in batch]
                for k, episode in zip(batch, self._map(calls, lambda _: advance()), strict=True):
                    if episode is not None:
                        kept[k] = episode
                offset = batch.stop
            episodes = [kept[k] for k in sorted(kept)][:n]
            ray.get(self.writer.commit.remote(episodes))  # idempotent: a rerun reports duplicates
        return self.phases.record(
            "demos",
            None,
            {"episodes": n, "steps": int(sum(e.length for e in episodes)), "seconds": time.perf_counter() - start},
        )

    def _demo_id(self, k: int) -> EpisodeId:
        """Demo ``k``'s id: its own campaign-id namespace, never equal to a collector episode's id."""
        return EpisodeId(f"{self.config.name}.demos", 0, 0, 0, k)

    def train_base(self) -> None:
        """pi_0: behaviour cloning on D_ID, then its autonomous ID/OOD success."""
        done = self.phases.get("base", None)
        if done is None:
            with self.progress.phase("train", None, None):
                result = ray.get(
                    self.learner.train.remote(0, self.config.base.model_dump(mode="json"), seed=self.config.seed)
                )
            self._log_phase(self.phases.record("base", None, result))
        else:
            self.progress.skipped("base", None, done)
        self.evaluate(None, version=0)

    def construct_gate(self, r: int) -> float:
        """Fit Bridge-PCA on pi_r's bridge features of D_ID and calibrate gamma_B on successful ID rollouts."""
        path = self.run_dir / "gates" / f"round_{r}.npz"
        done = self.phases.get("gate", r)
        if done is not None:
            self.progress.skipped("gate", r, done)
            state = dict(np.load(path))
            state.update(rank=int(state["rank"]), threshold=float(state["threshold"]))
            gate = BridgePCA.from_state_dict(state)
        else:
            cfg = self.config.gate
            gate = BridgePCA.from_state_dict(ray.get(self.learner.fit_gate.remote(cfg.rank)))
            seeds = [CALIBRATION_SEED_BASE + 1000 * r + i for i in range(cfg.calibration_rollouts)]
            with self.progress.phase("calibrate", r, len(seeds)) as advance:
                rollouts = self._map(
                    [("rollout", ("id", s), {"with_bridge": True}) for s in seeds], lambda out: advance(1)
                )
            features = [o["bridge"] for o in rollouts if o["success"]]
            if not features:
                raise RuntimeError(
                    f"round {r}: none of {len(seeds)} ID calibration rollouts succeeded, so gamma_B is undefined "
                    "(the policy fails in distribution; train the base policy longer or on more demos)"
                )
            gamma_b = gate.calibrate(features, alpha=cfg.alpha)
            path.parent.mkdir(parents=True, exist_ok=True)
            state = gate.state_dict()
            tmp = path.with_name(path.stem + ".tmp.npz")
            np.savez(tmp, **state)
            tmp.replace(path)
            done = self.phases.record(
                "gate",
                r,
                {
                    "gamma_B": gamma_b,
                    "calibration_successes": len(features),
                    "calibration_rollouts": len(seeds),
                    "rank": cfg.rank,
                    "alpha": cfg.alpha,
                },
            )
            self._log_phase(done)
        self._gate_state = gate.state_dict()
        ray.get([c.set_gate.remote(self._gate_state) for c in self.collectors])
        return float(done["gamma_B"])

    def collect(self, r: int, gamma_b: float) -> dict[str, Any]:
        """Gated collection of round ``r`` until the store has retained exactly B expert actions."""
        done = self.phases.get("collect", r)
        if done is not None:
            self.progress.skipped("collect", r, done)
            return done
        task, cfg = self.config.task, self.config.collection
        log = ray.get(self.server.log.remote())
        if not any(e["kind"] == "reset" and e["task"] == task and e["round"] == r for e in log):
            ray.get(self.server.reset.remote(task, gamma_b, round=r))
        ray.get(self.writer.set_round_budget.remote(r, cfg.budget, cfg.budget_policy))
        start_seq = self._next_seqs(r, log)
        ledger0 = ray.get(self.writer.ledger.remote(r))
        start = time.perf_counter()
        with self.progress.phase("collect", r, cfg.budget) as advance:
            advance(ledger0["retained"])
            retained = [ledger0["retained"]]

            def on_result(result: Any, ledger: dict[str, Any]) -> None:
                ep = result.episode
                self.logger.episode.remote(task, r, ep.threshold, ep.takeover_step is not None, ledger)
                advance(ledger["retained"] - retained[0], gamma=ep.threshold)
                retained[0] = ledger["retained"]

            stats = collect_distributed(
                self.collectors,
                self.writer,
                round=r,
                max_in_flight=cfg.max_in_flight,
                max_episodes=cfg.max_episodes,
                start_seq=start_seq,
                on_result=on_result,
                on_restart=self._reinstall,
                on_full=lambda: ray.get(self.server.close_round.remote(task, r)),
            )
        record = self.phases.record(
            "collect",
            r,
            {
                "ledger": ray.get(self.writer.ledger.remote(r)),
                "episodes": stats.episodes,
                "takeovers": stats.takeovers,
                "env_steps": stats.env_steps,
                "lost": stats.lost,
                "skipped": stats.skipped,
                "seconds": time.perf_counter() - start,
                "gamma_final": float(ray.get(self.server.get.remote(task))[0]),
                "resumed_from_retained": ledger0["retained"],
            },
        )
        self._log_phase(record)
        return record

    def finetune(self, r: int) -> dict[str, Any]:
        """pi_{r+1}: fine-tune pi_r on D_ID and the corrections of rounds 0..r at the configured ratio."""
        done = self.phases.get("finetune", r)
        if done is not None:
            self.progress.skipped("finetune", r, done)
            return done
        with self.progress.phase("finetune", r, None):
            result = ray.get(
                self.learner.train.remote(
                    r + 1,
                    self.config.finetune.model_dump(mode="json"),
                    seed=self.config.seed + r + 1,
                    rounds=list(range(r + 1)),
                )
            )
        record = self.phases.record("finetune", r, result)
        self._log_phase(record)
        return record

    def evaluate(self, r: int | None, *, version: int) -> dict[str, Any]:
        """Autonomous success of policy ``version`` on the held-out seeds of every evaluation condition."""
        done = self.phases.get("evaluate", r)
        if done is not None:
            self.progress.skipped("evaluate", r, done)
            return done
        self.publish(version)
        cfg = self.config.evaluation
        calls = [("rollout", (c, EVAL_SEED_BASE + i), {}) for c in cfg.conditions for i in range(cfg.episodes)]
        with self.progress.phase("evaluate", r, len(calls)) as advance:
            outs = self._map(calls, lambda _: advance())
        success = {
            c: float(np.mean([o["success"] for o in outs[k * cfg.episodes : (k + 1) * cfg.episodes]]))
            for k, c in enumerate(cfg.conditions)
        }
        if any(o["version"] != version for o in outs):
            raise RuntimeError(f"evaluation of version {version} ran on another policy version")
        record = self.phases.record(
            "evaluate", r, {"policy_version": version, "success": success, "episodes": cfg.episodes}
        )
        self._log_phase(record)
        return record

    # -- summaries -------------------------------------------------------------------------------------
    def round_summary(self, r: int) -> dict[str, Any]:
        """Round ``r`` in one dict: gamma_B, final gamma, episodes, takeovers, budget and success after it."""
        gate, coll, ev = self.phases.get("gate", r), self.phases.get("collect", r), self.phases.get("evaluate", r)
        base = self.phases.get("evaluate", None)
        return {
            "round": r,
            "gamma_B": gate["gamma_B"] if gate else None,
            "gamma_final": coll["gamma_final"] if coll else None,
            "episodes": coll["episodes"] if coll else None,
            "takeovers": coll["takeovers"] if coll else None,
            "retained": coll["ledger"]["retained"] if coll else None,
            "budget": coll["ledger"]["budget"] if coll else None,
            "wasted": coll["ledger"]["wasted"] if coll else None,
            "success": ev["success"] if ev else None,
            "base_success": base["success"] if base else None,
        }

    def final_summary(self) -> dict[str, Any]:
        """Success of the base policy and of the last round's policy (the W&B run summary)."""
        out: dict[str, Any] = {}
        for label, r in (("base", None), ("final", self.config.rounds - 1)):
            ev = self.phases.get("evaluate", r)
            if ev is not None:
                out.update({f"{label}/{c}_success": v for c, v in ev["success"].items()})
        return out

    # -- actors ----------------------------------------------------------------------------------------
    def publish(self, version: int) -> None:
        """Make policy ``version`` current on the learner (loading its checkpoint) and on every collector."""
        if getattr(self, "_published", None) == version:
            return
        ray.get(self.learner.load.remote(version))
        message = self.learner.policy_message.remote()  # one object-store value shared by every collector
        installed = ray.get([c.set_policy_message.remote(message) for c in self.collectors])
        if installed != [version] * len(self.collectors):
            raise RuntimeError(f"collectors installed versions {installed}, expected {version}")
        self._published = version
        self._message = message

    def _reinstall(self, i: int) -> None:
        """State of restarted collector ``i``: a new incarnation, the published policy, the round's gate."""
        c = self.collectors[i]
        calls = [c.set_incarnation.remote(self._new_incarnation(i))]
        if getattr(self, "_message", None) is not None:
            calls.append(c.set_policy_message.remote(self._message))
        if getattr(self, "_gate_state", None) is not None:
            calls.append(c.set_gate.remote(self._gate_state))
        ray.get(calls)

    def _new_incarnation(self, actor_id: int) -> int:
        path = self.run_dir / INCARNATIONS_NAME
        n = sum(1 for e in read_log(path) if e["actor_id"] == actor_id)
        append_jsonl(path, {"actor_id": actor_id, "incarnation": n})
        return n

    def _start_actors(self) -> None:
        cfg, run_dir = self.config, str(self.run_dir)
        self.server = threshold_server_actor(run_dir, beta=cfg.fta.beta)
        self.collectors = [
            collector_actor(
                server_name(run_dir),
                max_restarts=cfg.resources.collector_max_restarts,
                num_cpus=cfg.resources.collector_cpus,
                task=cfg.task,
                condition=cfg.collection.condition,
                actor_id=i,
                incarnation=self._new_incarnation(i),
                campaign_id=cfg.name,
                campaign_seed=cfg.seed,
                fta_block_length=cfg.fta.block_length,
                use_fta=cfg.fta.enabled,
            )
            for i in range(cfg.resources.collectors)
        ]
        dims = None if (self.store_path / "zarr.json").is_file() else ray.get(self.collectors[0].dims.remote())
        self.writer = store_writer_actor(str(self.store_path), dims=dims)
        self.learner = learner_actor(
            run_dir,
            str(self.store_path),
            cfg.task,
            num_cpus=cfg.resources.learner_cpus,
            threads=cfg.resources.learner_threads,
        )
        self.logger = logger_actor(
            run_dir,
            name=cfg.name,
            config={**cfg.model_dump(mode="json"), "config_yaml": config_to_yaml(cfg)},
            project=cfg.wandb.project,
            mode=cfg.wandb.mode,
            entity=cfg.wandb.entity,
        )
        self._published = None
        self._actors_up = True

    def _stop_actors(self) -> None:
        if not self._actors_up:
            return
        self._actors_up = False
        for call in (self.writer.close, self.logger.finish):
            try:
                ray.get(call.remote())
            except ray.exceptions.RayError as err:  # keep the original error, if any, in front
                logger.warning("shutting down an actor failed: %s", err)
        for handle in (*self.collectors, self.learner, self.writer, self.logger, self.server):
            ray.kill(handle)

    def _next_seqs(self, r: int, log: list[dict[str, Any]]) -> list[int]:
        """First unused episode_seq per collector in round ``r`` (after the store's records and the server's log)."""
        last = {int(k): v for k, v in ray.get(self.writer.last_seqs.remote(r)).items()}
        for e in log:
            if e["kind"] == "feedback" and e["round"] == r:
                eid = EpisodeId.parse(e["episode_id"])
                last[eid.actor_id] = max(last.get(eid.actor_id, -1), eid.episode_seq)
        return [last.get(i, -1) + 1 for i in range(len(self.collectors))]

    def _map(self, calls: list[tuple[str, tuple[Any, ...], dict[str, Any]]], on_done: Callable[[Any], None]) -> list:
        """Run ``(method, args, kwargs)`` calls over the collectors (<= 2 in flight each), results in call order."""
        results: list[Any] = [None] * len(calls)
        pending = list(enumerate(calls))[::-1]
        in_flight: dict[Any, tuple[int, int]] = {}
        max_in_flight = self.config.collection.max_in_flight

        def submit(ci: int) -> None:
            k, (method, args, kwargs) = pending.pop()
            in_flight[getattr(self.collectors[ci], method).remote(*args, **kwargs)] = (k, ci)

        for ci in range(len(self.collectors)):
            for _ in range(max_in_flight):
                if pending:
                    submit(ci)
        while in_flight:
            [ref], _ = ray.wait(list(in_flight), num_returns=1)
            k, ci = in_flight.pop(ref)
            try:
                results[k] = ray.get(ref)
            except ray.exceptions.RayActorError as err:
                if not restart_collector(self.collectors[ci], ci, self._reinstall, err):
                    raise RuntimeError(f"collector {ci} died and could not be restarted: {err}") from err
                pending.append((k, calls[k]))  # the same call again, on the restarted collector
            else:
                on_done(results[k])
            if pending:
                submit(ci)
        return results

    def _log_phase(self, record: dict[str, Any]) -> None:
        self.logger.log.remote({"event": "phase", **_flat(record)})


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}/"))
        else:
            out[f"{prefix}{k}"] = v
    return out
