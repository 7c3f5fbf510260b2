"""The multi-round campaign driver: TimelyDAgger's Algorithm 1, resumable phase by phase, on either backend.

The run directory (:class:`~tdagger_dist.storage.run_dir.RunDir`) holds everything. Phases: ``demos`` and ``base``
(+ its ``evaluate``) once, then per round ``gate`` -> ``collect`` -> ``finetune`` -> ``evaluate``. Rerunning on the
same run dir skips every phase recorded in ``phases.jsonl``; an interrupted collection continues where the store
and the threshold log stand (the store never retains past the budget; the server restores gamma from its log), an
interrupted training or evaluation is redone from its start.

The actors run where ``resources.backend`` says (``actors.backend``): ``local`` in this process, ``ray`` as Ray
actors (the caller may connect Ray first; otherwise the backend starts an embedded instance). The driver never
prints: progress goes to a :class:`Progress` the caller passes.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from tdagger_dist.actors.backend import ActorOptions, Backend, Handle, make_backend
from tdagger_dist.actors.collector import Collector, CollectorSpec
from tdagger_dist.actors.learner import Learner, read_train_progress
from tdagger_dist.actors.logger import TRAIN_LOSS, TRAIN_SAMPLES_PER_S, TRAIN_STEP, CampaignLogger
from tdagger_dist.actors.store_writer import StoreWriter
from tdagger_dist.actors.threshold_server import ThresholdServer
from tdagger_dist.campaign.collect import collect_round
from tdagger_dist.campaign.config import CampaignConfig, config_to_yaml, save_config
from tdagger_dist.campaign.driver_kill import DriverKill
from tdagger_dist.campaign.scheduler import Request, Scheduler
from tdagger_dist.core import BridgePCA
from tdagger_dist.core.episode import EpisodeId
from tdagger_dist.core.seeds import seed_block
from tdagger_dist.core.time_threshold import TimeIndexedThreshold
from tdagger_dist.experts import ExpertPool
from tdagger_dist.policy.checkpoint import META_FILE, WEIGHTS_FILE, load_checkpoint
from tdagger_dist.rollouts.acquisition import get_acquisition
from tdagger_dist.rollouts.autonomous import EVAL_SEED_BASE
from tdagger_dist.rollouts.gate import calibration_seeds
from tdagger_dist.rollouts.recorded import RecordedRollout
from tdagger_dist.sim import get_task, register_variants
from tdagger_dist.sim.demos import DEMO_SEED_BASE
from tdagger_dist.sim.factory import check_render_device
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.run_dir import GateFile, Phase, RunDir

logger = logging.getLogger(__name__)


@contextmanager
def _every(interval_s: float, fn: Callable[[], None]) -> Iterator[None]:
    """Call ``fn`` every ``interval_s`` seconds on a thread while the block runs (not after it)."""
    stop = threading.Event()

    def loop() -> None:
        while not stop.wait(interval_s):
            fn()

    thread = threading.Thread(target=loop, name="train-progress", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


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

    def note(self, text: str) -> None:
        """A one-line result of work outside the phases (a bench's detection of one setting)."""


class Campaign:
    """One campaign in one run directory; :meth:`run` does every remaining phase of every round."""

    def __init__(
        self,
        config: CampaignConfig,
        run_dir: str | os.PathLike[str],
        *,
        progress: Progress | None = None,
        backend: Backend | None = None,
    ) -> None:
        self.config = config
        self.run_dir = RunDir(run_dir)
        self.progress = progress or Progress()
        self.backend = backend
        self._actors_up = False
        faults = config.faults
        self._kill = DriverKill(self.run_dir.root, p=faults.driver_kill_p, at=faults.driver_kill_at, seed=faults.seed)
        self._point, self._finished = "-", 0  # the running phase's kill-point prefix, its finished requests
        self.pool: Handle | None = None  # the expert pool (experts.kind != none)
        self.teleop: Any = None  # the people's page (experts.kind human / mixed)

    # -- the campaign ----------------------------------------------------------------------------------
    def run(self) -> list[dict[str, Any]]:
        """Run (or resume) the whole campaign; returns every phase record."""

        def body() -> None:
            self.collect_demos()
            self.train_base()
            for r in range(self.config.rounds):
                self.run_round(r)
            self.logger.tell("summary", self.final_summary())

        return self._with_actors(body)

    def prepare(self, *, evaluate: bool = True, gate: bool = True) -> list[dict[str, Any]]:
        """Only what precedes round 0's collection: D_ID, pi_0, its evaluation and round 0's gate.

        ``evaluate=False`` skips pi_0's evaluation, ``gate=False`` the gate.

        A benchmark prepares once and lets many one-round campaigns adopt the result (``campaign.bench``).
        """

        def body() -> None:
            self.collect_demos()
            self.train_base(evaluate=evaluate)
            if gate:
                self.publish(version=0)
                self.construct_gate(0)

        return self._with_actors(body)

    def preflight(self) -> None:
        """Check what can be checked before a backend starts; raises, and writes nothing but the lock file.

        The run dir must be a writable directory no other campaign holds, its saved config this campaign's and its
        store intact and of this task, and this machine must have a Vulkan device for the simulator.
        """
        self.run_dir.make()
        with self.run_dir.lock():
            save_config(self.config, self.run_dir.root, check_only=True)
            register_variants(self.config.variants)
            self._check_store()
            self._check_base_checkpoint()
        check_render_device()  # every phase simulates: no Vulkan device, no campaign (the message says what to do)

    def _with_actors(self, body: Callable[[], None]) -> list[dict[str, Any]]:
        with self.run_dir.lock():  # a second campaign on this run dir stops here, before it touches anything
            return self._locked(body)

    def _locked(self, body: Callable[[], None]) -> list[dict[str, Any]]:
        save_config(self.config, self.run_dir.root)
        register_variants(self.config.variants)
        self.run_dir.reload()  # after save_config accepted the run dir
        self._check_store()
        self._check_base_checkpoint()
        owns_backend = self.backend is None
        if self.backend is None:
            self.backend = make_backend(self.config.resources.backend)
        try:
            self._start_actors()
            try:
                body()
            finally:
                self._stop_actors()
        finally:
            if owns_backend:
                self.backend.shutdown()
        return self.run_dir.phases

    def _check_store(self) -> None:
        """A store already in the run dir must be intact and of this campaign's task: checked before any actor."""
        if not self.run_dir.has_store:
            return
        with EpisodeStore.open(self.run_dir.store, mode="r") as store:
            store.check_task(self.config.task, get_task(self.config.task).family)

    def run_round(self, r: int) -> dict[str, Any]:
        """Algorithm 1, round ``r``: gate construction, threshold reset, collection, policy update, evaluation, log."""
        self.publish(version=r)  # pi_r on every collector
        gamma_b = self.construct_gate(r)  # Bridge-PCA on bridge features of D_ID; gamma_B on successful ID rollouts
        self.collect(r, gamma_b)  # gated episodes, FTA updates on the server, until B retained expert actions
        self.finetune(r)  # pi_{r+1} on D_ID and the corrections (all rounds <= r, or round r), fixed ratio
        self.evaluate(r, version=r + 1)  # ID/OOD success of pi_{r+1} without assistance
        summary = self.round_summary(r)
        self.logger.tell("log", {"event": "round", **_flat(summary)})
        self.progress.round_done(summary)
        return summary

    def _once(self, phase: Phase, round: int | None, body: Callable[[], dict[str, Any]]) -> dict[str, Any]:
        """The record of ``(phase, round)``: the recorded one on resume, else ``body()``'s, recorded and logged."""
        done = self.run_dir.done(phase, round)
        if done is not None:
            self.progress.skipped(phase.value, round, done)
            return done
        self._point = f"{phase.value}/{'-' if round is None else round}"
        self._finished = 0
        self._kill.point(f"{self._point}/start")
        record = self.run_dir.record(phase, round, body())
        self.logger.tell("log", {"event": "phase", **_flat(record)})
        self._kill.point(f"{self._point}/end")
        return record

    def _request_finished(self) -> None:
        """A collector request of the current phase finished: a kill point of ``faults.driver_kill_*``."""
        self._finished += 1
        self._kill.point(f"{self._point}/{self._finished}")

    # -- phases ----------------------------------------------------------------------------------------
    def collect_demos(self) -> dict[str, Any]:
        """D_ID: ``demos.episodes`` successful oracle demonstrations, in parallel on the collectors."""
        return self._once(Phase.DEMOS, None, self._demos)

    def _demos(self) -> dict[str, Any]:
        n, start = self.config.demos.episodes, time.perf_counter()
        kept: dict[int, Any] = {}
        offset = 0
        with self.progress.phase("demos", None, n) as advance:
            while len(kept) < n:
                if offset > 2 * n + 10:
                    raise RuntimeError(f"the oracle failed too often on {self.config.task}: {len(kept)} of {offset}")
                batch = range(offset, offset + n - len(kept))
                calls = [
                    Request("demo", (seed_block(DEMO_SEED_BASE, self.config.seed) + k, self._demo_id(k))) for k in batch
                ]
                for k, episode in zip(batch, self.scheduler.map(calls, lambda _: advance()), strict=True):
                    if episode is not None:
                        kept[k] = episode
                offset = batch.stop
            episodes = [kept[k] for k in sorted(kept)][:n]
            self.writer.call("commit", episodes)  # idempotent: a rerun reports duplicates
        steps = int(sum(e.length for e in episodes))
        return {"episodes": n, "steps": steps, "seconds": time.perf_counter() - start}

    def _demo_id(self, k: int) -> EpisodeId:
        """Demo ``k``'s id: its own campaign-id namespace, never equal to a collector episode's id."""
        return EpisodeId(f"{self.config.name}.demos", 0, 0, 0, k)

    def train_base(self, *, evaluate: bool = True) -> None:
        """pi_0: behaviour cloning on D_ID, then (``evaluate``) its autonomous ID/OOD success."""

        def train() -> dict[str, Any]:
            if self.config.base.checkpoint is not None:
                return self._adopt_base(Path(self.config.base.checkpoint))
            spec = self.config.base.model_dump(mode="json", exclude={"checkpoint"})
            return self._train("base", None, 0, spec, seed=self.config.seed)

        self._once(Phase.BASE, None, train)
        if evaluate:
            self.evaluate(None, version=0)

    def _check_base_checkpoint(self) -> None:
        """A ``base.checkpoint`` still to adopt must be a checkpoint directory (before any demo is collected)."""
        src = self.config.base.checkpoint
        if src is None or self.run_dir.done(Phase.BASE, None) is not None:
            return
        if not (Path(src) / META_FILE).is_file() or not (Path(src) / WEIGHTS_FILE).is_file():
            raise ValueError(f"base.checkpoint={src!r} is not a checkpoint directory: it needs {META_FILE} and "
                             f"{WEIGHTS_FILE}")  # fmt: skip

    def _adopt_base(self, src: Path) -> dict[str, Any]:
        """``base.checkpoint`` as pi_0: checked against the campaign, copied in as version 0 (atomically)."""
        from tdagger_dist.campaign.archive import weights_hash

        self._check_base_checkpoint()
        where = f"base.checkpoint={str(src)!r}"
        try:  # the format, the recorded SHA-256 of the weights and their fit to the stored config, before any copy
            _, _, _, meta = load_checkpoint(src)
        except ValueError as err:
            raise ValueError(f"{where} is not a usable checkpoint: {err}") from err
        shape = meta["config"]
        with EpisodeStore.open(self.run_dir.store, mode="r") as store:
            dims = store.dims
        camera = self.config.camera_size if self.config.obs_mode == "rgb" else 0
        wanted = {"policy": self.config.policy.name, "obs_dim": dims["obs_dim"], "act_dim": dims["act_dim"],
                  "image_size": camera}  # fmt: skip
        found = {"policy": meta.get("policy"), **{k: shape.get(k) for k in ("obs_dim", "act_dim", "image_size")}}
        wrong = [f"{k} {found[k]!r} (the campaign's: {wanted[k]!r})" for k in wanted if found[k] != wanted[k]]
        if wrong:
            raise ValueError(f"{where} does not fit this campaign: {', '.join(wrong)}")
        dst = self.run_dir.checkpoint(0)
        tmp = dst.with_name(dst.name + ".adopting")
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(src, tmp)
        (tmp / META_FILE).write_text(json.dumps({**meta, "version": 0}, indent=2))
        shutil.rmtree(dst, ignore_errors=True)
        tmp.replace(dst)
        return {"policy_version": 0, "train_steps": 0, "adopted_checkpoint": str(src.resolve()),
                "adopted_version": meta.get("version"), "base_weights": weights_hash(dst / WEIGHTS_FILE)}  # fmt: skip

    def construct_gate(self, r: int) -> float:
        """Fit Bridge-PCA on pi_r's bridge features of D_ID, calibrate gamma_B (and what else calibrates), install it.

        What else: FTA's agreement tolerance when ``fta.tolerance`` is ``calibrated``, and the acquisition rule's
        score threshold when the rule calibrates one (``RuleSpec.calibrates``, e.g. ``diff_dagger``).
        """
        record = self._once(Phase.GATE, r, lambda: self._gate(r))
        saved = self.run_dir.load_gate(r)
        gate = {
            "gate": saved.bridge_pca().state_dict(),
            "agreement_tolerance": saved.agreement_tolerance,
            "rule_threshold": saved.rule_threshold,
            "profile": None if saved.profile is None else TimeIndexedThreshold.of(saved.profile).state_dict(),
        }
        self._state.update(gate)
        self.scheduler.broadcast("set_state", gate)
        return rule_gamma_b(record, get_acquisition(self.config.acquisition.rule).needs_profile)

    def _gate(self, r: int) -> dict[str, Any]:
        cfg, fta = self.config.gate, self.config.fta
        quantile = fta.tolerance_quantile if fta.tolerance == "calibrated" else None
        rule = get_acquisition(self.config.acquisition.rule)
        built = self.learner.call("construct_gate", cfg.rank, quantile)
        gate = BridgePCA.from_state_dict(built["gate"])
        seeds = calibration_seeds(r, cfg.calibration_rollouts, self.config.seed)
        calibrates = rule.calibrates
        with self.progress.phase("calibrate", r, len(seeds)) as advance:
            kwargs = {"with_bridge": True, **({"with_scores": True} if calibrates else {})}
            requests = [Request("rollout", ("id", s), kwargs) for s in seeds]
            rollouts = self.scheduler.map(requests, lambda _: advance())
        features = [o["bridge"] for o in rollouts if o["success"]]
        if not features:
            raise RuntimeError(
                f"round {r}: none of {len(seeds)} ID calibration rollouts succeeded, so gamma_B is undefined "
                "(the policy fails in distribution; train the base policy longer or on more demos)"
            )
        gamma_b = gate.calibrate(features, alpha=cfg.alpha, quantile=cfg.quantile)
        agreement = built["agreement"]
        record = {
            "gamma_B": gamma_b,
            "calibration_successes": len(features),
            "calibration_rollouts": len(seeds),
            "rank": cfg.rank,
            "alpha": cfg.alpha,
            "fta_tolerance": agreement["tolerance"] if agreement["tolerance"] is not None else fta.tolerance,
            "agreement": agreement,
        }
        if calibrates:
            record["rule_threshold"] = self._rule_threshold_of([o["scores"] for o in rollouts if o["success"]])
        saved = GateFile.of(
            gate, agreement_tolerance=agreement["tolerance"], rule_threshold=record.get("rule_threshold")
        )
        # a threshold per query index (core.time_threshold), calibrated on the same rollouts for every rule, so a
        # bench's cells of any rule adopt one gate: gamma_B_t is its scale, what a time-indexed rule starts from
        profile = TimeIndexedThreshold().fit(built["demo_scores"])
        record["gamma_B_t"] = profile.calibrate(
            [gate.score_batch(f) for f in features], alpha=cfg.alpha, quantile=cfg.quantile
        )
        record["profile"] = [round(float(p), 6) for p in profile.profile_]
        saved = dataclasses.replace(saved, profile=profile.profile_, profile_gamma_b=record["gamma_B_t"])
        self.run_dir.save_gate(r, saved)
        return record

    def _rule_threshold_of(self, scores: list[np.ndarray]) -> float:
        """The rule's threshold: the ``acquisition.quantile`` (``method="higher"``) of every per-query score."""
        flat = np.concatenate([np.asarray(s, dtype=np.float64).ravel() for s in scores])  # (sum of Q,)
        if flat.size == 0 or not np.all(np.isfinite(flat)):
            raise RuntimeError(f"the calibration rollouts gave {flat.size} scores, not all finite: no rule threshold")
        return float(np.quantile(flat, self.config.acquisition.quantile, method="higher"))

    def collect(self, r: int, gamma_b: float) -> dict[str, Any]:
        """Gated collection of round ``r`` until the store has retained exactly B expert actions."""
        return self._once(Phase.COLLECT, r, lambda: self._collect(r, gamma_b))

    def _collect(self, r: int, gamma_b: float) -> dict[str, Any]:
        task, cfg = self.config.task, self.config.collection
        log = self.run_dir.read_threshold_log()
        if not any(e["kind"] == "reset" and e["task"] == task and e["round"] == r for e in log):
            self.server.call("reset", task, gamma_b, round=r)
        self.writer.call("set_round_budget", r, cfg.budget, cfg.budget_policy)
        start_seq = self._next_seqs(r, log)
        ledger0 = self.writer.call("ledger", r)
        time_budget = self.config.experts.time_budget_s
        if self.pool is not None:
            self.pool.call("stats", reset=True)  # the round's accounting period starts now
            self.pool.call("set_time_budget", time_budget)
            self.pool.call("set_info", budget_left=ledger0["budget"] - ledger0["retained"], round=r)
        start = time.perf_counter()
        with self.progress.phase("collect", r, cfg.budget) as advance:
            advance(ledger0["retained"])
            retained = [ledger0["retained"]]

            def on_result(result: Any, ledger: dict[str, Any]) -> None:
                ep = result.episode
                self.logger.tell("episode", task, r, ep.threshold, ep.takeover_step is not None, ledger)
                if self.pool is not None:  # what every person's page shows
                    self.pool.tell("set_info", budget_left=ledger["budget"] - ledger["retained"], round=r)
                advance(ledger["retained"] - retained[0], gamma=ep.threshold)
                retained[0] = ledger["retained"]

            stats = collect_round(
                self.scheduler,
                self.writer,
                round=r,
                max_episodes=cfg.max_episodes,
                start_seq=start_seq,
                on_result=on_result,
                on_full=lambda: self.server.call("close_round", task, r),
                group_commit=cfg.group_commit,
                stop=(lambda: bool(self.pool.call("exhausted"))) if self.pool is not None and time_budget else None,
            )
        # A resumed round counts what ran before the restart too: every episode seq already used (each collector's
        # episodes up to its last one on record; later ones without a takeover left no trace) and every takeover
        # the store decided on.
        before = sum(start_seq)
        takeovers_before = sum(ledger0.get("n_by_status", {}).values())
        return {
            "ledger": self.writer.call("ledger", r),
            "filled": stats.filled,
            "stopped_by_expert_time": stats.stopped,
            "max_episodes": cfg.max_episodes,
            "episodes": stats.episodes + before,
            "takeovers": stats.takeovers + takeovers_before,
            "episodes_before_resume": before,
            "env_steps": stats.env_steps,
            "lost": stats.lost,
            "skipped": stats.skipped,
            "nonfinite": stats.nonfinite,
            "sim_errors": stats.sim_errors,
            "skipped_seeds": stats.skipped_seeds,
            "seconds": time.perf_counter() - start,
            "gamma_final": float(self.server.call("get", task)[0]),
            "resumed_from_retained": ledger0["retained"],
            "successes": stats.successes,
            **({"experts": self._expert_stats(r, stats)} if self.pool is not None else {}),
        }

    def _expert_stats(self, r: int, stats: Any) -> dict[str, float]:
        """The pool's figures of round ``r`` (``ExpertPool.stats``), robot waits and ROHE.

        ROHE, Fleet-DAgger's return on human effort (Hoque et al. 2022): here successful episodes per minute of
        expert time. Logged to W&B (``experts/...``) and set as Ray gauges (``tdagger_experts``).
        """
        out = dict(self.pool.call("stats", reset=True))
        busy_min = out["expert_busy_s"] / 60.0
        out |= {"gave_up": stats.gave_up, "robot_wait_s": stats.wait_s, "successes": stats.successes,
                "rohe_per_min": stats.successes / busy_min if busy_min > 0 else float("nan")}  # fmt: skip
        self.logger.tell("experts", r, out)
        return out

    def finetune(self, r: int) -> dict[str, Any]:
        """pi_{r+1}: fine-tune pi_r on D_ID and the corrections (of rounds 0..r, or of round r) at the ratio."""
        rounds = list(range(r + 1)) if self.config.collection.aggregate == "all" else [r]

        def train() -> dict[str, Any]:
            train = self.config.finetune.model_dump(mode="json")
            out = self._train("finetune", r, r + 1, train, seed=self.config.seed + r + 1, rounds=rounds)
            return {**out, "correction_rounds": rounds}

        return self._once(Phase.FINETUNE, r, train)

    def _train(self, name: str, r: int | None, version: int, train: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        """``learner.train`` of ``version`` under a phase bar over its steps, fed with the learner's progress reports.

        A thread reads the reports (``actors.learner.read_train_progress``) every second while the call is in
        flight, on either backend; each one also goes to the campaign logger (``train/loss``, ``train/samples_per_s``).
        """
        with self.progress.phase(name, r, train["steps"]) as advance:
            seen, shown = 0, 0

            def forward() -> None:
                nonlocal seen, shown
                reports = read_train_progress(self.run_dir.root, version)
                seen = 0 if len(reports) < seen else seen  # a retried training starts its reports again
                for p in reports[seen:]:
                    self.logger.tell(
                        "log",
                        {"event": "train", "phase": name, "round": r, "policy_version": version,
                         TRAIN_STEP: p["step"], TRAIN_LOSS: p["loss"], TRAIN_SAMPLES_PER_S: p["samples_per_s"]},
                    )  # fmt: skip
                    advance(max(0, p["step"] - shown), loss=p["loss"], samples_per_s=p["samples_per_s"])
                    shown = max(shown, p["step"])
                seen = len(reports)

            with _every(1.0, forward):
                out: dict[str, Any] = self.learner.call("train", version, train, **kwargs)
            forward()  # the reports the thread had not read yet
        return out

    def evaluate(self, r: int | None, *, version: int) -> dict[str, Any]:
        """Autonomous success of policy ``version`` on the held-out seeds of every evaluation condition."""
        return self._once(Phase.EVALUATE, r, lambda: self._evaluate(r, version))

    def _evaluate(self, r: int | None, version: int) -> dict[str, Any]:
        self.publish(version)
        cfg = self.config.evaluation
        counts = {c: cfg.episodes_for(c) for c in cfg.conditions}
        requests = [
            Request("rollout", (c, seed_block(EVAL_SEED_BASE, self.config.seed) + i), tag=c)
            for c, n in counts.items()
            for i in range(n)
        ]
        with self.progress.phase("evaluate", r, len(requests)) as advance:
            outs = self.scheduler.map(requests, lambda _: advance())
        if any(o["version"] != version for o in outs):
            raise RuntimeError(f"evaluation of version {version} ran on another policy version")
        wins = {c: [bool(o["success"]) for q, o in zip(requests, outs, strict=True) if q.tag == c] for c in counts}
        success = {c: float(np.mean(w)) for c, w in wins.items()}
        return {
            "policy_version": version,
            "success": success,
            "successes": {c: int(sum(w)) for c, w in wins.items()},
            "episodes": cfg.episodes,
            "episodes_per_condition": counts,
        }

    def record_rollouts(
        self, version: int, episodes: int, *, samples: int, conditions: tuple[str, ...] = ("id", "ood")
    ) -> list[RecordedRollout]:
        """Policy ``version``'s detection rollouts (``rollouts.recorded``): ``episodes`` per condition, in order.

        One collector request per condition: a condition's rollouts run one after another on one env, as
        :func:`~tdagger_dist.rollouts.recorded.record_rollouts` runs them (an episode depends on the env's history,
        see ``TaskEnv``), so they are the same whichever collector runs them. Starts and stops the actors.
        """
        out: list[RecordedRollout] = []

        def body() -> None:
            self.publish(version)
            requests = [Request("record", (c, episodes), {"samples": samples}) for c in conditions]
            with self.progress.phase("detection rollouts", None, len(conditions) * episodes) as advance:
                for batch in self.scheduler.map(requests, lambda done: advance(len(done))):
                    out.extend(batch)

        self._with_actors(body)
        return out

    # -- summaries -------------------------------------------------------------------------------------
    def round_summary(self, r: int) -> dict[str, Any]:
        """Round ``r`` in one dict: gamma_B, final gamma, episodes, takeovers, budget and success after it."""
        gate, coll = self.run_dir.done(Phase.GATE, r), self.run_dir.done(Phase.COLLECT, r)
        ev, base = self.run_dir.done(Phase.EVALUATE, r), self.run_dir.done(Phase.EVALUATE, None)
        return {
            "round": r,
            "gamma_B": gate["gamma_B"] if gate else None,
            "fta_tolerance": gate.get("fta_tolerance") if gate else None,
            "gamma_final": coll["gamma_final"] if coll else None,
            "episodes": coll["episodes"] if coll else None,
            "takeovers": coll["takeovers"] if coll else None,
            "retained": coll["ledger"]["retained"] if coll else None,
            "budget": coll["ledger"]["budget"] if coll else None,
            "wasted": coll["ledger"]["wasted"] if coll else None,
            "filled": coll.get("filled", True) if coll else None,
            "max_episodes": coll.get("max_episodes") if coll else None,
            "stopped_by_expert_time": coll.get("stopped_by_expert_time", False) if coll else None,
            "success": ev["success"] if ev else None,
            "base_success": base["success"] if base else None,
        }

    def final_summary(self) -> dict[str, Any]:
        """Success of the base policy and of the last round's policy (the W&B run summary)."""
        out: dict[str, Any] = {}
        for label, r in (("base", None), ("final", self.config.rounds - 1)):
            ev = self.run_dir.done(Phase.EVALUATE, r)
            if ev is not None:
                out.update({f"{label}/{c}_success": v for c, v in ev["success"].items()})
        return out

    # -- actors ----------------------------------------------------------------------------------------
    def publish(self, version: int) -> None:
        """Make policy ``version`` current on the learner (loading its checkpoint) and on every collector."""
        if self._published == version:
            return
        self.learner.call("load", version)
        message = self.learner.submit("policy_message")  # one shared value (Ray: one object-store entry)
        self._state["policy"] = message  # a collector restarted while installing gets this one
        installed = self.scheduler.broadcast("set_state", {"policy": message})
        if set(installed.values()) != {version}:
            raise RuntimeError(f"collectors installed versions {installed}, expected {version}")
        self._published = version
        if not self._placed:  # every actor has been placed by now: record where
            self._placed = True
            live = [self.collectors[i] for i in sorted(self.scheduler.alive)]
            self._record_placement([self.server, self.writer, self.learner, self.logger, *live], "start")

    def _record_placement(self, handles: list[Handle], event: str) -> None:
        """``placement.jsonl``: the node of each of ``handles``; logged, so a cluster run says where it ran."""
        nodes = handles[0].backend.nodes_of(handles)  # one backend made them all
        self.run_dir.record_placement(nodes, event)
        logger.info("placement (%s): %s", event, ", ".join(f"{k} on {(v or '?')[:12]}" for k, v in nodes.items()))

    def _reinstall(self, i: int) -> None:
        """State of restarted collector ``i``: a new incarnation, the published policy, the round's gate."""
        c = self.collectors[i]
        c.call("set_state", {**self._state, "incarnation": self.run_dir.next_incarnation(i)})
        self._record_placement([c], "restart")

    def _start_actors(self) -> None:
        cfg, backend, run_dir, res = self.config, self.backend, str(self.run_dir.root), self.config.resources
        assert backend is not None  # set by run()
        # what every collector holds (Collector.set_state): the published policy and the round's gate; a restarted
        # one gets it again, with its new incarnation
        self._published, self._state = None, {}
        learner_cpus = res.learner_cpus
        backend.place(central=res.central, spread_collectors=res.spread_collectors, learner_cpus=learner_cpus)
        self._placed = False
        faults = cfg.faults
        self.server = backend.spawn(
            ThresholdServer, label="threshold_server", run_dir=run_dir, beta=cfg.fta.beta,
            kill_after_seq=tuple(faults.server_kill_after_seq),
        )  # fmt: skip
        self._start_pool()
        self.collectors = self._spawn_collectors()
        self.scheduler = Scheduler(
            backend,
            self.collectors,
            max_in_flight=cfg.collection.max_in_flight,
            on_restart=self._reinstall,
            restart_timeout_s=res.restart_timeout_s,
            request_timeout_s=res.request_timeout_s,
            on_finished=self._request_finished if self._kill.enabled else None,
        )
        dims = None if self.run_dir.has_store else self.collectors[0].call("dims")
        self.writer = backend.spawn(
            StoreWriter, str(self.run_dir.store), label="store_writer", dims=dims, task=cfg.task,
            family=get_task(cfg.task).family, kill_at=dict(faults.writer_kill_at) or None,
        )  # fmt: skip
        self.learner = backend.spawn(
            Learner, run_dir, cfg.task, label="learner", options=replace(Learner.actor_options, num_cpus=learner_cpus),
            policy=cfg.policy.model_dump(mode="json"), threads=res.learner_threads,
            variants=[v.model_dump(mode="json") for v in cfg.variants],
            kill_at_step=faults.learner_kill_at_step,
        )  # fmt: skip
        self.logger = backend.spawn(
            CampaignLogger, run_dir, label="logger", name=cfg.name, project=cfg.wandb.project, mode=cfg.wandb.mode,
            entity=cfg.wandb.entity, config={**cfg.model_dump(mode="json"), "config_yaml": config_to_yaml(cfg)},
        )  # fmt: skip
        for handle in (self.server, *self.collectors, self.writer, self.logger):
            handle.timeout_s = res.call_timeout_s
        self.learner.timeout_s = res.learner_timeout_s
        self._actors_up = True

    def _start_pool(self) -> None:
        """The expert pool (a named actor) and, when people can join, their page in this process."""
        ex, backend = self.config.experts, self.backend
        if not ex.pooled or backend is None:
            return
        self.pool = backend.spawn(ExpertPool, ex.kind, ex.count, ex.allocation, label="expert_pool",
                                  options=ActorOptions(named=True))  # fmt: skip
        self.pool.timeout_s = self.config.resources.call_timeout_s
        if ex.has_people:
            from tdagger_dist.experts.teleop import TeleopServer, make_app, new_token

            token = new_token()
            app = make_app(backend.client(self.pool, self.pool.timeout_s), token, rate_hz=ex.rate_hz)
            self.teleop = TeleopServer(app, host=ex.teleop_host, port=ex.teleop_port).start()
            url = self.teleop.url(token)
            self.run_dir.write_teleop({"url": url, "host": ex.teleop_host, "port": self.teleop.port,
                                       "pool": self.pool.actor_name, "backend": backend.name, "rate_hz": ex.rate_hz,
                                       "ray_address": getattr(backend, "address", None),
                                       "ray_namespace": getattr(backend, "namespace", None)})  # fmt: skip
            self.progress.note(f"teleoperation page: {url}")

    def _spawn_collectors(self) -> list[Handle]:
        """``resources.collectors`` collectors of :func:`collector_spec`, each reaching the threshold server."""
        assert self.backend is not None
        res = self.config.resources
        client = self.backend.threshold_client(self.server, res.call_timeout_s)
        pool = None if self.pool is None else self.backend.client(self.pool, res.call_timeout_s)
        spec = collector_spec(self.config)
        options = replace(Collector.actor_options, num_cpus=res.collector_cpus, max_restarts=res.collector_max_restarts)
        return [
            self.backend.spawn(
                Collector,
                spec,
                label=f"collector {i}",
                options=options,
                actor_id=i,
                incarnation=self.run_dir.next_incarnation(i),
                threshold_client=client,
                pool_client=pool,
            )
            for i in range(res.collectors)
        ]

    def _stop_actors(self) -> None:
        if not self._actors_up or self.backend is None:
            return
        self._actors_up = False
        for handle, method in ((self.writer, "close"), (self.logger, "finish")):
            try:
                handle.call(method)
            except Exception as err:  # keep the original error, if any, in front
                logger.warning("shutting down %s failed: %s", handle.label, err)
        if self.teleop is not None:
            self.teleop.stop()
            self.teleop = None
        pool = [self.pool] if self.pool is not None else []
        self.backend.stop([*self.collectors, self.learner, self.writer, self.logger, self.server, *pool])
        self.pool = None

    def _next_seqs(self, r: int, log: list[dict[str, Any]]) -> list[int]:
        """First unused episode_seq per collector in round ``r`` (after the store's records and the server's log)."""
        last = {int(k): v for k, v in self.writer.call("last_seqs", r).items()}
        for e in log:
            if e["kind"] == "feedback" and e["round"] == r:
                eid = EpisodeId.parse(e["episode_id"])
                last[eid.actor_id] = max(last.get(eid.actor_id, -1), eid.episode_seq)
        return [last.get(i, -1) + 1 for i in range(len(self.collectors))]


def collector_spec(cfg: CampaignConfig) -> CollectorSpec:
    """What every collector of the campaign ``cfg`` is built from, out of its config sections."""
    fta: dict[str, float] = {"reversal_cosine": cfg.fta.reversal_cosine, "min_motion": cfg.fta.min_motion}
    if cfg.fta.tolerance != "calibrated":
        fta["tolerance"] = float(cfg.fta.tolerance)
    return CollectorSpec(
        task=cfg.task,
        condition=cfg.collection.condition,
        campaign_id=cfg.name,
        campaign_seed=cfg.seed,
        acquisition=cfg.acquisition.rule,
        acquisition_params=cfg.acquisition.params(),
        use_fta=cfg.fta.enabled,
        fta=fta,
        variants=[v.model_dump(mode="json") for v in cfg.variants],
        sim_retries=cfg.collection.sim_retries,
        faults=cfg.faults.model_dump(),
        camera_size=cfg.camera_size if cfg.obs_mode == "rgb" else 0,
        image_stride=cfg.camera_stride or cfg.policy.execute,
        demo_noise=cfg.demos.action_noise,
        takeover=cfg.experts.takeover_settings() if cfg.experts.pooled else None,
    )


def rule_gamma_b(gate_record: dict[str, Any], time_indexed: bool) -> float:
    """The gamma_B a rule starts its round from: ``gamma_B_t`` (the profile's scale) for a time-indexed rule."""
    return float(gate_record["gamma_B_t"] if time_indexed else gate_record["gamma_B"])


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}/"))
        else:
            out[f"{prefix}{k}"] = v
    return out
