"""The campaign's one frozen config tree: YAML file + dotted ``--set`` overrides, resolved once, saved in the run dir.

::

    cfg = load_config("configs/quickstart.yaml", ["collection.budget=800", "rounds=3"])
    save_config(cfg, run_dir)            # run_dir/config.yaml, the resolved tree

Every field has a default, so an empty file is a valid (full-size) campaign on StackCube-Green. Unknown keys are
errors (a typo must not silently run the default). Values from ``--set`` are parsed as YAML scalars
(``rounds=3`` is an int, ``fta.enabled=false`` a bool, ``finetune.ratio=[1,2]`` a list).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    create_model,
    field_validator,
    model_validator,
)

from tdagger_dist.core.episode import EpisodeId
from tdagger_dist.core.fta import (
    DEFAULT_BETA,
    DEFAULT_MIN_MOTION,
    DEFAULT_REVERSAL_COSINE_THRESHOLD,
    DEFAULT_TOLERANCE_QUANTILE,
)
from tdagger_dist.core.seeds import MAX_CAMPAIGN_SEED
from tdagger_dist.core.yaml_file import load_yaml, parse_yaml
from tdagger_dist.policy.config import PolicyConfig, policy_names
from tdagger_dist.rollouts.acquisition import acquisition_names, get_acquisition, resolve_milestone
from tdagger_dist.sim import TASKS, VariantSpec, get_task, task_names
from tdagger_dist.sim.variants import FAMILIES, load_variants
from tdagger_dist.storage.run_dir import RunDir


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class DemoConfig(_Frozen):
    """The ID demonstrations D_ID (oracle, successful only), collected once before round 0."""

    episodes: int = Field(default=150, ge=1)
    #: sd of the noise added to the arm part of each executed demo action (the oracle's clean action is recorded:
    #: demos that show recoveries, DART; ``sim.factory.run_oracle_episode``). 0 (the default): plain oracle demos.
    action_noise: float = Field(default=0.0, ge=0.0, le=1.0)


class TrainingConfig(_Frozen):
    """One training call (base behaviour cloning or a round's fine-tune); see ``learner.TrainConfig``."""

    steps: int = Field(default=1500, ge=1)
    batch_size: int = Field(default=256, ge=1)
    lr: float = Field(default=1e-3, gt=0)
    #: ID : correction samples per batch (fine-tuning only; base BC uses ID demos alone).
    ratio: tuple[int, int] = (1, 1)
    #: Camera frames shifted by up to this many pixels in training (``learner.TrainConfig.image_shift``; 0: off).
    image_shift: int = Field(default=0, ge=0)
    #: EMA decay of the weights in training (``learner.TrainConfig.ema``; 0: off).
    ema: float = Field(default=0.0, ge=0.0, lt=1.0)
    #: Weight of the keypoints' auxiliary loss on the objects' positions (base training of a keypoint camera policy;
    #: ``learner.TrainConfig.aux_weight``; 0: off).
    aux_weight: float = Field(default=0.0, ge=0.0)


class BaseConfig(TrainingConfig):
    """pi_0: behaviour cloning on D_ID, or a trained policy adopted instead (``checkpoint``)."""

    #: A checkpoint directory (``checkpoints/vN`` of any run, or one archived under ``benchmarks/results/``) to
    #: adopt as pi_0 instead of training one: copied in as version 0, fingerprinted by its tensors in the base
    #: phase's record. D_ID is still collected (the gate is fitted on it, fine-tunes mix it in); the training
    #: fields above are then unused. Checked when the base phase runs: its policy, widths and camera must be the
    #: campaign's.
    checkpoint: str | None = None


class GateConfig(_Frozen):
    """Bridge-PCA gate construction and calibration (docs/design.md §3)."""

    rank: int = Field(default=16, ge=1)
    #: gamma_B is the (1 - alpha) quantile of the per-rollout max score over successful ID rollouts.
    alpha: float = Field(default=0.05, gt=0, lt=1)
    #: 60 (measured, docs/bench.md "A stable threshold"): against 30 it halves gamma_B's spread over calibration
    #: samples of one pi_0 and brings the out-of-sample ID false-alarm rate closer to alpha; 120 adds little.
    calibration_rollouts: int = Field(default=60, ge=1)
    #: How that quantile is taken (``core.bridge_pca.upper_quantile``): ``reference`` (the reference's
    #: ``method="higher"``) or ``conformal`` (the ceil((n+1)(1-alpha))-th smallest; needs n >= 1/alpha - 1).
    quantile: Literal["reference", "conformal"] = "reference"


#: ``PolicyConfig``'s shape fields (all but the env's ``obs_dim`` / ``act_dim``), with their defaults and bounds.
_PolicyShape = create_model(  # type: ignore[call-overload]
    "_PolicyShape",
    __base__=_Frozen,
    **{
        k: (f.annotation, f)
        for k, f in PolicyConfig.model_fields.items()
        # from the store: its widths and its camera frames; aux_dim from the task (base.aux_weight's targets)
        if k not in ("obs_dim", "act_dim", "image_size", "aux_dim")
    },
)


class PolicySection(_PolicyShape):  # type: ignore[misc,valid-type]
    """The policy every collector and the learner build: a registered architecture and its shape.

    ``execute`` is Δ: actions executed per query, the gate's scoring period *and* FTA's block (the expert actions
    compared with the frozen policy's predictions). ``obs_dim``/``act_dim`` come from the store, and so does
    ``image_size`` (the campaign's ``camera_size`` when ``obs_mode`` is ``rgb``). Defaults are
    ``PolicyConfig``'s (chunk 10 / execute 5 follow the public reference implementation; the rest are this
    project's choices).
    """

    name: str = "vla_flow"

    @field_validator("name")
    @classmethod
    def _known_policy(cls, name: str) -> str:
        if name not in policy_names():
            raise ValueError(f"policy.name={name!r} is not a registered policy; known: {', '.join(policy_names())}")
        return name

    @model_validator(mode="after")
    def _check(self) -> PolicySection:
        try:  # PolicyConfig owns the consistency rules (execute <= chunk, heads divide d_model)
            PolicyConfig(obs_dim=1, **self.shape())
        except ValidationError as err:
            raise ValueError(
                f"policy: {'; '.join(str(e['ctx']['error']) if 'ctx' in e else e['msg'] for e in err.errors())}"
            ) from None
        return self

    def shape(self) -> dict[str, Any]:
        """The ``PolicyConfig`` fields (everything but ``name``; obs_dim/act_dim are added by the learner)."""
        return self.model_dump(mode="json", exclude={"name"})


class FTAConfig(_Frozen):
    """Feedback-guided Threshold Adaptation (``enabled: false`` is the "TimelyDAgger without FTA" baseline).

    FTA's block Δ is ``policy.execute``. ``tolerance`` is the agreement tolerance (L2 in ManiSkill's normalised
    action units): a number, or ``calibrated`` (default): the ``tolerance_quantile`` of the frozen policy's max
    paired distance to the oracle over Δ-blocks of the ID demos, computed at every gate construction
    (``rollouts.gate``). The reference's fixed 0.05 is ``tolerance: 0.05``. ``reversal_cosine`` (reference −0.5)
    and ``min_motion`` (metres per block; a project choice) decide the corrective reversal.
    """

    enabled: bool = True
    beta: float = Field(default=DEFAULT_BETA, gt=0)
    tolerance: float | Literal["calibrated"] = "calibrated"
    tolerance_quantile: float = Field(default=DEFAULT_TOLERANCE_QUANTILE, gt=0, lt=1)
    reversal_cosine: float = Field(default=DEFAULT_REVERSAL_COSINE_THRESHOLD, ge=-1, le=1)
    min_motion: float = Field(default=DEFAULT_MIN_MOTION, ge=0)

    @field_validator("tolerance")
    @classmethod
    def _tolerance(cls, value: float | str) -> float | str:
        if not isinstance(value, str) and not (value >= 0 and value < float("inf")):
            raise ValueError(f"fta.tolerance={value!r} must be a finite number >= 0 or 'calibrated'")
        return value


class AcquisitionConfig(_Frozen):
    """Who decides the takeover: a rule from the registry (``rollouts.acquisition``), by name.

    ``timely`` (default): the Bridge-PCA gate against gamma (FTA per ``fta.enabled``; the only rule that uses
    FTA, every other one needs ``fta.enabled: false``); ``fixed_step``: take over at the first query at or after
    ``takeover_step`` (the timing study); ``offline_bc``: the expert takes over at step 0 (full OOD oracle demos,
    the Offline BC baseline); ``milestone``: take over once the task's milestone (its ``stage`` not reached by
    step ``by_step``) is missed, with ``milestone_stage`` / ``milestone_step`` overriding the task's (the HG-DAgger
    baseline); ``diff_dagger``: take over when the policy's denoising loss of its own chunk exceeds its
    calibrated threshold (the ``quantile`` of the successful ID calibration rollouts' per-query losses) on
    ``patience`` consecutive queries (the Diff-DAgger baseline). ``never`` is for autonomous rollouts and cannot
    fill a collection budget. ``patience`` 2 and ``quantile`` 0.95 are this project's defaults, not the paper's.
    """

    rule: str = "timely"
    takeover_step: int = Field(default=0, ge=0)
    patience: int = Field(default=2, ge=1)
    quantile: float = Field(default=0.95, gt=0, lt=1)
    milestone_stage: str | None = Field(default=None, min_length=1)
    milestone_step: int | None = Field(default=None, ge=0)

    @field_validator("rule")
    @classmethod
    def _known_rule(cls, rule: str) -> str:
        if rule not in acquisition_names():
            raise ValueError(f"acquisition.rule={rule!r} is not registered; choose one of {acquisition_names()}")
        if not get_acquisition(rule).can_take_over:
            raise ValueError(f"acquisition.rule={rule!r} never takes over, so no collection budget could be filled")
        return rule

    def params(self) -> dict[str, Any]:
        """The rule's parameters as collectors receive them."""
        return {
            "takeover_step": self.takeover_step,
            "patience": self.patience,
            "quantile": self.quantile,
            "milestone_stage": self.milestone_stage,
            "milestone_step": self.milestone_step,
        }


class CollectionConfig(_Frozen):
    """Gated collection: the retained expert-action budget B per round and the collectors' behaviour."""

    budget: int = Field(default=1500, ge=1)
    budget_policy: Literal["truncate", "drop"] = "truncate"
    condition: Literal["id", "ood"] = "ood"
    max_in_flight: int = Field(default=2, ge=1, le=2)
    #: Commit the takeover episodes that finished together in one writer call (completion order, exact budget);
    #: for many collectors (see ``benchmarks/bench_central.py``). Off: one commit per episode.
    group_commit: bool = False
    #: A round ends after this many episodes even if its budget is not full (it ends short; the ledger says so).
    max_episodes: int = Field(default=2000, ge=1)
    #: Corrections a round's fine-tune sees: ``all`` rounds so far (DAgger aggregation) or this ``round`` only.
    aggregate: Literal["all", "round"] = "all"
    #: A seed whose simulator raises runs again on a fresh env this many times, then is skipped (recorded).
    sim_retries: int = Field(default=2, ge=0)


class FaultsConfig(_Frozen):
    """Faults injected on purpose (off by default; seeded, so a run is reproducible)."""

    #: Probability that a collector's simulator step or reset raises (per call).
    sim_error_p: float = Field(default=0.0, ge=0, lt=1)
    #: Probability that a collector SIGKILLs itself as a gated episode starts (per episode; Ray backend only).
    collector_kill_p: float = Field(default=0.0, ge=0, lt=1)
    #: Episode seqs at which each collector's first incarnation SIGKILLs itself (once each; Ray backend only).
    collector_kill_at: list[int] = Field(default_factory=list)
    #: Threshold-log entries after whose append (before the reply) the server SIGKILLs itself (Ray backend only).
    server_kill_after_seq: list[int] = Field(default_factory=list)
    #: The store writer SIGKILLs itself once the given part (``data``, ``records`` or ``index``) of the commit
    #: starting at one of the given record indices is on disk, e.g. ``{data: [40], index: [45, 90]}`` (once each;
    #: Ray backend only).
    writer_kill_at: dict[Literal["data", "records", "index"], list[int]] = Field(default_factory=dict)
    #: The learner SIGKILLs itself at this step of every fine-tune (once per policy version; Ray backend only).
    learner_kill_at_step: int | None = Field(default=None, ge=1)
    #: Probability that the driver SIGKILLs itself at a kill point: a phase's ``start``, each of its finished
    #: collector requests (``1``, ``2``, ...) and its ``end`` (record written), named ``phase/round/point``, e.g.
    #: ``collect/1/7`` (round ``-`` for demos, base and the base evaluation). Each point is drawn once from
    #: ``seed`` and its name and killed at most once, so rerunning the command (a resume) gets past it. Either backend.
    driver_kill_p: float = Field(default=0.0, ge=0, lt=1)
    #: Kill points at which the driver SIGKILLs itself (once each), e.g. ``[gate/0/end, collect/1/3]``.
    driver_kill_at: list[str] = Field(default_factory=list)

    @field_validator("writer_kill_at", mode="before")
    @classmethod
    def _one_index_is_a_list(cls, value: Any) -> Any:
        if isinstance(value, dict):
            return {k: [v] if isinstance(v, int) and not isinstance(v, bool) else v for k, v in value.items()}
        return value

    seed: int = 0

    @property
    def kills(self) -> bool:
        """Whether collectors are to be killed (which only a Ray worker survives)."""
        return bool(
            self.collector_kill_p > 0
            or self.collector_kill_at
            or self.server_kill_after_seq
            or self.writer_kill_at
            or self.learner_kill_at_step is not None
        )


class EvalConfig(_Frozen):
    """Autonomous success of every policy version on held-out seeds (the same seeds for every version)."""

    episodes: int = Field(default=30, ge=1)
    #: ID seeds, when fewer than ``episodes`` are enough (a benchmark compares OOD success; None: ``episodes``).
    id_episodes: int | None = Field(default=None, ge=1)
    conditions: tuple[Literal["id", "ood"], ...] = ("id", "ood")

    def episodes_for(self, condition: str) -> int:
        """Evaluation seeds of ``condition``."""
        return self.id_episodes if condition == "id" and self.id_episodes is not None else self.episodes


class ResourcesConfig(_Frozen):
    """Where the actors run: ``ray`` or ``local``.

    ``ray``: Ray actors; collectors hold a CPU each, the learner trains while they idle (phases alternate).
    ``local``: the same classes in the driver's process, one call after the other; ``import ray`` never happens.
    """

    backend: Literal["ray", "local"] = "ray"
    collectors: int = Field(default=2, ge=1)
    collector_cpus: float = Field(default=1.0, ge=0)
    learner_cpus: float = Field(default=0.0, ge=0)
    #: Torch threads in the learner (0: as many as the cores the process may run on, its CPU affinity), set for
    #: each training and gate call (on the local backend the collectors in the same process run on one).
    learner_threads: int = Field(default=0, ge=0)
    #: Restarts of a crashed collector (a new incarnation; its in-flight episode is lost, nothing partial is kept).
    #: A collector out of restarts is dropped and the phase goes on with the others; with none left it stops.
    collector_max_restarts: int = Field(default=2, ge=0)
    # Every wait is bounded (Ray backend; a local call runs to its end). Past a bound the error names what was
    # waited for; a hung collector is killed for a restart and its request counts as lost.
    #: Seconds for one call on an actor (a commit, a ledger, the threshold server, installing a policy or a gate).
    call_timeout_s: float = Field(default=600.0, gt=0)
    #: Seconds one collector request (an episode, a demo, an evaluation rollout) may run.
    request_timeout_s: float = Field(default=1800.0, gt=0)
    #: Seconds for one learner call (a training, a gate construction).
    learner_timeout_s: float = Field(default=43200.0, gt=0)
    #: Seconds to wait for a crashed collector to answer again after Ray restarted it.
    restart_timeout_s: float = Field(default=300.0, gt=0)
    #: Where the central actors (threshold server, store writer, learner, logger) run, so that the run directory
    #: lives on one machine: ``driver`` pins them to the driver's node (on a cluster, the head when the campaign is
    #: a job or ``--address`` names the head), ``any`` lets Ray place them, ``resource:NAME`` puts them on the node
    #: that advertises the custom resource NAME (``ray start --resources '{"NAME": 1}'``). Ray backend only.
    central: str = "driver"
    #: Spread the collectors over the cluster's nodes (Ray's ``SPREAD`` strategy) instead of packing them.
    spread_collectors: bool = True

    @field_validator("central")
    @classmethod
    def _check_central(cls, value: str) -> str:
        if value in ("driver", "any") or (value.startswith("resource:") and value[len("resource:") :].strip()):
            return value
        raise ValueError(f"central={value!r} must be 'driver', 'any' or 'resource:NAME' (a custom resource's name)")


class ExpertsConfig(_Frozen):
    """Who takes over: the scripted oracle at once, or an expert pool shared by the collectors (docs/design.md §7).

    ``kind``: ``none`` (no pool, the default and every bench's: the scripted oracle, at once, free), ``oracle``
    (``count`` scripted oracles acting at ``rate_hz`` in real time), ``human`` (up to ``count`` people, each on a
    browser page: ``tdagger teleop``), ``mixed`` (``count`` oracles, and up to ``count`` people preferred when
    free). ``allocation``: ``fifo`` or ``priority`` (largest gate margin s - gamma first). ``wait``: a robot whose
    gate fired holds still until an expert is free (``hold``, at most ``max_wait_s``), or gives the episode up at
    once (``give_up``). ``on_disconnect``: after a person's page closes mid-takeover, the scripted ``oracle``
    finishes, or the robot holds and asks again (``hold``). ``deadman_s``: a person's input older than this holds
    the arm. ``teleop_host`` / ``teleop_port``: where the page is served (127.0.0.1: this machine only; port 0
    picks a free one); its URL, with a fresh token, is logged and written to ``<run_dir>/teleop.json``.
    ``time_budget_s``: seconds of expert time per round (the pool's summed busy seconds); once spent the pool grants
    nothing more, waiting robots give their episodes up and the round ends, whether or not B is retained (None:
    only B ends a round). It compares fleets at a matched budget of people's time.
    """

    kind: Literal["none", "oracle", "human", "mixed"] = "none"
    count: int = Field(default=1, ge=1)
    allocation: Literal["fifo", "priority"] = "fifo"
    rate_hz: float = Field(default=10.0, gt=0, le=100)
    wait: Literal["hold", "give_up"] = "hold"
    max_wait_s: float = Field(default=600.0, gt=0)
    deadman_s: float = Field(default=0.5, gt=0)
    on_disconnect: Literal["oracle", "hold"] = "oracle"
    idle_timeout_s: float = Field(default=120.0, gt=0)
    view_size: int = Field(default=160, ge=8, le=512)
    #: Show the scripted oracle's action on the page (for tests and training people; off by default).
    hint: bool = False
    teleop_host: str = "127.0.0.1"
    teleop_port: int = Field(default=0, ge=0, le=65535)
    time_budget_s: float | None = Field(default=None, gt=0)

    @property
    def pooled(self) -> bool:
        """True when takeovers go through an expert pool."""
        return self.kind != "none"

    @property
    def has_people(self) -> bool:
        """True when people can join (``human`` or ``mixed``): the teleoperation page is served."""
        return self.kind in ("human", "mixed")

    def takeover_settings(self) -> dict[str, Any]:
        """The robot-side settings (``experts.takeover.TakeoverSettings`` fields)."""
        keys = ("rate_hz", "wait", "max_wait_s", "deadman_s", "on_disconnect", "idle_timeout_s", "view_size", "hint")
        out = {k: getattr(self, k) for k in keys}
        out["view_size"] = self.view_size if self.has_people else 0
        return out


class WandbConfig(_Frozen):
    """The W&B run owned by the logger actor; ``mode`` None means ``$WANDB_MODE`` (offline when unset)."""

    project: str = "tdagger_dist"
    mode: Literal["online", "offline", "disabled"] | None = None
    entity: str | None = None


class CampaignConfig(_Frozen):
    """A multi-round TimelyDAgger campaign on one task."""

    name: str = "campaign"
    #: A user's own variants (``sim.variants`` format), so ``task`` may name one; ``tdagger campaign --variants F``
    #: fills this from a file, and the saved config carries them, so a resume or a worker needs no file.
    variants: list[VariantSpec] = Field(default_factory=list)
    task: str = "StackCube-Green"
    #: ``state``: ManiSkill's flat state vector. ``rgb``: one fixed camera (``camera_size`` pixels square) plus the
    #: proprioceptive state; frames are rendered at the policy's query steps (every ``policy.execute`` steps of
    #: demos and expert suffixes) and stored compressed; the scripted oracle keeps using the privileged state.
    obs_mode: Literal["state", "rgb"] = "state"
    camera_size: int = Field(default=64, ge=8, le=512)
    #: Frames every ``camera_stride`` steps of demos and expert suffixes (None: ``policy.execute``, the query
    #: steps); 1 renders every step: 5x the camera training rows for about 50 ms more per step.
    camera_stride: int | None = Field(default=None, ge=1)
    #: The campaign seed: collection seeds and every fixed seed block derive from it (``core.seeds``).
    seed: int = Field(default=0, ge=0, le=MAX_CAMPAIGN_SEED)
    rounds: int = Field(default=2, ge=1)
    demos: DemoConfig = DemoConfig()
    policy: PolicySection = PolicySection()
    faults: FaultsConfig = FaultsConfig()
    base: BaseConfig = BaseConfig()
    finetune: TrainingConfig = TrainingConfig()
    gate: GateConfig = GateConfig()
    fta: FTAConfig = FTAConfig()
    acquisition: AcquisitionConfig = AcquisitionConfig()
    collection: CollectionConfig = CollectionConfig()
    evaluation: EvalConfig = EvalConfig()
    resources: ResourcesConfig = ResourcesConfig()
    experts: ExpertsConfig = ExpertsConfig()
    wandb: WandbConfig = WandbConfig()

    @field_validator("task")
    @classmethod
    def _known_task(cls, task: str, info: ValidationInfo) -> str:
        own = [v.name for v in info.data.get("variants", [])]
        if task not in task_names() and task not in own:
            raise ValueError(f"task={task!r} is not a registered task; known: {', '.join(task_names() + own)}")
        return task

    @field_validator("variants")
    @classmethod
    def _distinct_variants(cls, variants: list[VariantSpec]) -> list[VariantSpec]:
        names = [v.name for v in variants]
        for v in variants:
            if names.count(v.name) > 1:
                raise ValueError(f"variant {v.name!r} is defined twice")
            if v.name in task_names() and TASKS[v.name] != v:
                raise ValueError(f"variant {v.name!r} is a registered task with another definition: rename it")
        return variants

    @model_validator(mode="after")
    def _camera_policy(self) -> CampaignConfig:
        keypoints = self.obs_mode == "rgb" and getattr(self.policy, "image_encoder", "patch") == "keypoints"
        for section in ("base", "finetune"):
            weight = getattr(self, section).aux_weight
            if weight > 0 and not keypoints:
                raise ValueError(
                    f"{section}.aux_weight={weight} needs obs_mode='rgb' and policy.image_encoder='keypoints' (the "
                    "auxiliary loss teaches a camera policy's keypoints where the objects are)"
                )
        if self.obs_mode != "rgb":
            return self
        if self.policy.name != "vla_flow":
            raise ValueError(f"obs_mode='rgb' needs policy.name='vla_flow' (camera frames), not {self.policy.name!r}")
        patch = getattr(self.policy, "image_patch", 1)
        if getattr(self.policy, "image_encoder", "patch") == "keypoints":
            if self.camera_size % 4:
                raise ValueError(
                    f"camera_size={self.camera_size} must be a multiple of 4 for policy.image_encoder='keypoints'"
                )
        elif self.camera_size % patch:
            raise ValueError(f"camera_size={self.camera_size} must be a multiple of policy.image_patch={patch}")
        return self

    @property
    def task_spec(self) -> VariantSpec:
        """The campaign's task: one of ``variants`` or a registered one."""
        return next((v for v in self.variants if v.name == self.task), None) or get_task(self.task)

    @field_validator("name")
    @classmethod
    def _safe_name(cls, name: str) -> str:
        try:
            EpisodeId(name, 0, 0, 0, 0)  # the name prefixes every episode id
        except ValueError:
            raise ValueError(f"name={name!r} must be a non-empty string of letters, digits, '_', '.', '-'") from None
        return name

    @model_validator(mode="after")
    def _check(self) -> CampaignConfig:
        if self.faults.kills and self.resources.backend != "ray":
            raise ValueError(
                "faults.collector_kill_p / collector_kill_at / server_kill_after_seq / writer_kill_at / "
                "learner_kill_at_step need resources.backend=ray: a local actor runs in the driver's process, which "
                "the kill would end"
            )
        if self.gate.rank >= self.policy.d_model:
            raise ValueError(
                f"gate.rank={self.gate.rank} must be < policy.d_model={self.policy.d_model} (the bridge feature's "
                "dimension: a subspace of full rank leaves no residual to score)"
            )
        if self.experts.pooled and self.experts.kind != "human" and self.experts.count >= self.resources.collectors:
            raise ValueError(
                f"experts.count={self.experts.count} must be < resources.collectors={self.resources.collectors}: an "
                "expert pool is for fewer experts than robots (with as many, use experts.kind=none, the oracle at once)"
            )
        if self.experts.time_budget_s is not None and not self.experts.pooled:
            raise ValueError(
                f"experts.time_budget_s={self.experts.time_budget_s} needs an expert pool (experts.kind oracle, human "
                "or mixed): the instant oracle (experts.kind=none) spends no expert time"
            )
        if self.finetune.ratio[1] == 0:
            raise ValueError(f"finetune.ratio={self.finetune.ratio} must give corrections a share (second entry > 0)")
        rule = get_acquisition(self.acquisition.rule)
        if self.fta.enabled and not rule.uses_fta:
            raise ValueError(
                f"acquisition.rule={rule.name!r} does not use FTA (FTA adapts the Bridge-PCA gate's gamma, which only "
                "'timely' reads): set fta.enabled=false"
            )
        stage, stages = self.acquisition.milestone_stage, FAMILIES[self.task_spec.family].stages
        if stage is not None and stage not in stages:
            raise ValueError(f"acquisition.milestone_stage={stage!r} is not a stage of {self.task}: {stages}")
        if rule.needs_milestone:
            try:
                resolve_milestone(rule.name, self.acquisition.params(), self.task_spec.milestone)
            except ValueError as err:
                raise ValueError(
                    f"task={self.task!r}: {err}; set acquisition.milestone_stage and acquisition.milestone_step"
                ) from None
        return self


def _set_dotted(tree: dict[str, Any], assignment: str) -> None:
    key, sep, raw = assignment.partition("=")
    if not sep or not key:
        raise ValueError(f"--set {assignment!r} must look like key.sub=value")
    parts = key.strip().split(".")
    node = tree
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ValueError(f"--set {assignment!r}: {part!r} is a value, not a section")
        node = child
    node[parts[-1]] = parse_yaml(raw, where=f"--set {assignment!r}") if raw.strip() else ""


def read_config_tree(
    path: str | os.PathLike[str] | None,
    overrides: list[str] | tuple[str, ...] = (),
    variant_files: list[str] | tuple[str, ...] = (),
    *,
    kind: str = "config",
) -> dict[str, Any]:
    """The YAML tree of ``path`` (None: empty), ``key.sub=value`` overrides applied in order, variants resolved.

    ``variants:`` entries may be variant mappings or variant-file paths (relative to the file's directory), and
    ``variant_files`` (relative to the working directory) adds more. ``kind`` names the file in errors.
    """
    tree: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        loaded = load_yaml(p, what=kind)
        if loaded is not None and not isinstance(loaded, dict):
            raise ValueError(f"{kind}={str(p)!r} must be a YAML mapping, got {type(loaded).__name__}")
        tree = loaded or {}
    for assignment in overrides:
        _set_dotted(tree, assignment)
    base = Path(path).parent if path is not None else Path.cwd()
    variants = resolve_variant_entries(tree.get("variants") or [], base)
    return {**tree, "variants": variants + resolve_variant_entries(list(variant_files), Path.cwd())}


def describe_errors(err: ValidationError) -> str:
    """Pydantic's errors as one line each: ``key.sub: what is wrong (got value)``."""
    out = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "config"
        msg = str(e["msg"]).removeprefix("Value error, ")
        got = "" if e["type"] == "value_error" or not e["loc"] else f" (got {e['input']!r})"
        out.append(f"{loc}: {msg}{got}")
    return "\n  ".join(out)


def load_config(
    path: str | os.PathLike[str] | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    variant_files: list[str] | tuple[str, ...] = (),
) -> CampaignConfig:
    """Read ``path`` (YAML; None: all defaults), apply ``key.sub=value`` overrides in order, validate.

    ``variants:`` entries in the file may be variant mappings or paths of variant files (relative to the config's
    directory); ``variant_files`` adds more. Files are read here, so the resolved tree holds the variants inline.
    """
    tree = read_config_tree(path, overrides, variant_files)
    try:
        return CampaignConfig.model_validate(tree)
    except ValidationError as err:
        raise ValueError(f"invalid campaign config ({path or 'defaults'}):\n  {describe_errors(err)}") from None


def resolve_variant_entries(entries: Any, base: Path) -> list[Any]:
    """Variant mappings as they are, variant-file paths (relative to ``base``) replaced by the file's variants."""
    if isinstance(entries, str):
        entries = [entries]
    if not isinstance(entries, list):
        raise ValueError(f"variants={entries!r} must be a list of variant mappings or variant-file paths")
    out: list[Any] = []
    for entry in entries:
        if isinstance(entry, str | os.PathLike):
            file = Path(entry) if Path(entry).is_absolute() else base / entry
            out.extend(v.model_dump(mode="json") for v in load_variants(file))
        else:
            out.append(entry)
    return out


def config_to_yaml(config: CampaignConfig) -> str:
    """The resolved tree as YAML (every field, defaults included)."""
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)


def save_config(config: CampaignConfig, run_dir: str | os.PathLike[str], *, check_only: bool = False) -> Path:
    """Write the resolved tree to ``run_dir/config.yaml``; a different tree already there is an error.

    ``check_only`` raises as a write would but writes nothing.

    Resuming a campaign with another config would mix two experiments in one store, so the saved tree must match;
    the exceptions: ``rounds`` may grow (extend a finished campaign with more rounds), never shrink, and
    ``resources``, ``wandb`` and ``faults`` (where and how it runs: resume on a bigger cluster, or under other
    injected faults) may change.
    """
    out = RunDir(run_dir).config
    text = config_to_yaml(config)
    if out.is_file():
        tree = load_yaml(out, what="saved config")
        try:
            saved = CampaignConfig.model_validate(tree)
        except ValidationError as err:
            raise ValueError(f"saved config {str(out)!r} is not a campaign config:\n  {describe_errors(err)}") from None
        saved = saved.model_copy(update={"resources": config.resources, "wandb": config.wandb, "faults": config.faults})
        if config.rounds > saved.rounds and saved.model_copy(update={"rounds": config.rounds}) == config:
            saved = config  # more rounds of the same campaign: the saved tree is rewritten below
        elif saved != config:
            diff = _diff(saved.model_dump(mode="json"), config.model_dump(mode="json"))
            raise ValueError(
                f"run dir {str(out.parent)!r} holds a campaign with another config ({'; '.join(diff)}): "
                "resume with the same config (rounds may only grow) or use a new --run-dir"
            )
        elif tree == yaml.safe_load(text):
            return out
    if check_only:
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(out)
    return out


def _diff(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _diff(va, vb, f"{prefix}{key}.")
        elif va != vb:
            out.append(f"{prefix}{key}: saved {va!r}, given {vb!r}")
    return out
