"""Behaviour cloning and mixed ID/correction fine-tuning of a flow-matching policy from an episode store.

One loop serves both (TimelyDAgger, Method, "Policy Update"): each mini-batch draws ID demos and corrections at a
fixed ratio from :class:`~tdagger_dist.storage.sampler.MixedChunkSampler`; behaviour cloning is the ratio (1, 0).
Fine-tuning starts from the given weights with a *fresh* optimiser, as in the paper's protocol, and keeps the
normaliser fitted on ID demos (so the gate and the policy see the same input scaling in every round).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator
from torch import nn

from tdagger_dist.policy import Normalizer, PolicyConfig, embed_instruction, make_policy
from tdagger_dist.storage import EpisodeStore
from tdagger_dist.storage.sampler import MixedChunkSampler

logger = logging.getLogger(__name__)


class TrainConfig(BaseModel):
    """Optimisation settings (this project's defaults, not the paper's: the paper does not report them)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    steps: int = Field(default=4000, ge=1)
    batch_size: int = Field(default=256, ge=1)
    lr: float = Field(default=1e-3, gt=0)
    weight_decay: float = Field(default=1e-4, ge=0)
    grad_clip: float = Field(default=1.0, gt=0)
    warmup_steps: int = Field(default=100, ge=0)
    seed: int = 0
    #: ID : correction samples per batch when fine-tuning (the paper: a fixed ratio; 1:1 is this default).
    ratio: tuple[int, int] = (1, 1)
    #: Random-shift augmentation of camera frames: each training frame is padded by this many pixels (edge
    #: pixels repeated) and cropped back at a random offset (DrQ, Yarats et al. 2021: 4 pixels at 84 x 84).
    #: 0 (the default) leaves frames as rendered; state policies ignore it.
    image_shift: int = Field(default=0, ge=0)
    #: Exponential moving average of the weights (decay per step, e.g. 0.999; 0 = off): the trained policy is the
    #: average (as diffusion policies evaluate; torch.optim.swa_utils).
    ema: float = Field(default=0.0, ge=0.0, lt=1.0)
    #: Weight of an auxiliary loss (0 = off): a keypoint camera policy's ``aux_head`` regresses privileged
    #: training targets (``train_policy``'s ``aux_columns`` of the stored env_state, standardised), so the keypoints
    #: learn where the objects are; the policy still acts from the camera alone.
    aux_weight: float = Field(default=0.0, ge=0.0)

    @model_validator(mode="after")
    def _check(self) -> TrainConfig:
        if min(self.ratio) < 0 or sum(self.ratio) == 0:
            raise ValueError(f"ratio={self.ratio} must be two non-negative integers, not both 0")
        return self


#: Optimiser steps between two :class:`TrainProgress` reports (and the last step is always reported).
DEFAULT_PROGRESS_EVERY = 50


@dataclass(frozen=True)
class TrainProgress:
    """A training's progress after ``step`` of ``total`` optimiser steps (what ``on_progress`` receives).

    ``loss`` is the mean flow loss and ``samples_per_s`` the throughput, both over the steps since the last report.
    """

    step: int  # optimiser steps done, 1..total
    total: int
    loss: float
    samples_per_s: float


@dataclass
class TrainResult:
    """A trained policy, its normaliser and the loss curve (mean flow loss per step)."""

    policy: nn.Module
    normalizer: Normalizer
    losses: list[float] = field(default_factory=list)
    seconds: float = 0.0
    samples: int = 0

    @property
    def samples_per_s(self) -> float:
        """Training throughput."""
        return self.samples / self.seconds if self.seconds > 0 else float("nan")


def fit_normalizer(store: EpisodeStore, *, sources: tuple[str, ...] = ("id_demo",)) -> Normalizer:
    """Observation/action statistics of the stored episodes of ``sources`` (ID demos by default)."""
    index = store.episode_indices(source=list(sources))
    if len(index) == 0:
        raise ValueError(f"the store at {store.path} holds no episodes of sources {sources}: nothing to fit on")
    episodes = [store.episode(int(i)) for i in index]
    obs = np.concatenate([e.obs for e in episodes])
    actions = np.concatenate([e.action for e in episodes])
    return Normalizer().fit(obs, actions)


def _instruction_table(store: EpisodeStore, dim: int) -> dict[int, np.ndarray]:
    """Instruction embedding per stored episode index (one embedding per distinct string)."""
    cache: dict[str, np.ndarray] = {}
    table = {}
    for i, rec in enumerate(store.metadata()):
        text = rec["instruction"]
        if text not in cache:
            cache[text] = embed_instruction(text, dim)
        table[i] = cache[text]
    return table


def train_policy(
    store: EpisodeStore,
    policy_config: PolicyConfig,
    config: TrainConfig,
    *,
    ratio: tuple[int, int] | None = None,
    init_weights: Mapping[str, Any] | None = None,
    normalizer: Normalizer | None = None,
    rounds: list[int] | None = None,
    correction_sources: tuple[str, ...] = ("correction",),
    on_step: Callable[[int, float], None] | None = None,
    on_progress: Callable[[TrainProgress], None] | None = None,
    progress_every: int = DEFAULT_PROGRESS_EVERY,
    policy_name: str = "vla_flow",
    aux_columns: list[int] | None = None,
) -> TrainResult:
    """Train from ``init_weights`` (a torch state dict; None: from scratch) with a fresh AdamW optimiser.

    ``ratio`` overrides ``config.ratio`` ((1, 0) is behaviour cloning on ID demos alone). ``on_step(step, loss)``
    is called after every optimiser step (``step`` from 0), ``on_progress`` with a :class:`TrainProgress` every
    ``progress_every`` steps and after the last (progress bars, logging). ``policy_name`` is a registered
    architecture. ``aux_columns`` (with ``config.aux_weight`` > 0 and ``policy_config.aux_dim`` = their number):
    the env_state columns the auxiliary head regresses (e.g. ``sim.factory.object_position_columns``).
    """
    if isinstance(progress_every, bool) or not isinstance(progress_every, int) or progress_every < 1:
        raise ValueError(f"progress_every={progress_every!r} must be an integer >= 1")
    ratio = config.ratio if ratio is None else ratio
    aux = config.aux_weight > 0
    if aux and (not aux_columns or len(aux_columns) != policy_config.aux_dim):
        raise ValueError(
            f"aux_weight={config.aux_weight} needs aux_columns with policy_config.aux_dim={policy_config.aux_dim} "
            f"entries, got {aux_columns!r}"
        )
    torch.manual_seed(config.seed)
    normalizer = normalizer if normalizer is not None else fit_normalizer(store)
    policy = make_policy(policy_name, policy_config)
    if init_weights is not None:
        policy.load_state_dict(dict(init_weights))
    average = (
        torch.optim.swa_utils.AveragedModel(policy, multi_avg_fn=torch.optim.swa_utils.get_ema_multi_avg_fn(config.ema))
        if config.ema > 0
        else None
    )
    sampler = MixedChunkSampler(
        store,
        config.batch_size,
        chunk=policy_config.chunk,
        ratio=ratio,
        rounds=rounds,
        correction_sources=correction_sources,
        seed=config.seed,
        images=policy_config.image_size > 0,
        state_columns=aux_columns if aux else None,
    )
    if sampler.images and store.image_size != (policy_config.image_size, policy_config.image_size):
        raise ValueError(
            f"the policy takes {policy_config.image_size}x{policy_config.image_size} frames but {store.path} holds "
            f"{store.image_size}: set policy.image_size to the camera size"
        )
    instr_of = _instruction_table(store, policy_config.instruction_dim)
    aux_scale = None
    if aux:  # targets standardised over the stored rows (x, y, z in metres differ in spread)
        targets = sampler.state  # the sampler already read these columns of every row
        assert targets is not None
        aux_scale = (targets.mean(axis=0), targets.std(axis=0) + 1e-6)
    optimiser = torch.optim.AdamW(policy.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, _cosine_with_warmup(config.warmup_steps, config.steps))
    generator = torch.Generator().manual_seed(config.seed)
    result = TrainResult(policy=policy, normalizer=normalizer)
    start = last = time.perf_counter()
    reported = 0  # steps covered by the last progress report
    policy.train()
    for step in range(config.steps):
        batch = sampler.sample()
        if config.image_shift and "image" in batch:
            batch["image"] = random_shift(batch["image"], config.image_shift, generator)
        loss = _train_step(
            policy, batch, normalizer, instr_of, optimiser, generator, config.grad_clip,
            aux=(config.aux_weight, *aux_scale) if aux_scale is not None else None,
        )  # fmt: skip
        schedule.step()
        if average is not None:
            average.update_parameters(policy)
        result.losses.append(loss)
        if on_step is not None:
            on_step(step, loss)
        done = step + 1
        if on_progress is not None and (done % progress_every == 0 or done == config.steps):
            now = time.perf_counter()
            window = result.losses[reported:]
            sps = len(window) * config.batch_size / (now - last) if now > last else float("nan")
            on_progress(TrainProgress(done, config.steps, float(np.mean(window)), sps))
            reported, last = done, now
    if average is not None:  # the averaged weights are the result (the module has no buffers that need a pass)
        policy.load_state_dict(average.module.state_dict())
    policy.eval()
    result.seconds = time.perf_counter() - start
    result.samples = config.steps * config.batch_size
    logger.info("trained %d steps in %.1fs (final loss %.4f)", config.steps, result.seconds, result.losses[-1])
    return result


def _train_step(
    policy: nn.Module,
    batch: dict[str, np.ndarray],
    normalizer: Normalizer,
    instr_of: dict[int, np.ndarray],
    optimiser: torch.optim.Optimizer,
    generator: torch.Generator,
    grad_clip: float,
    aux: tuple[float, np.ndarray, np.ndarray] | None = None,
) -> float:
    b, h, a = batch["action"].shape
    obs_n = torch.from_numpy(normalizer.normalize_obs(batch["obs"]))  # (B, D)
    chunk_n = torch.from_numpy(normalizer.normalize_action(batch["action"].reshape(b * h, a)).reshape(b, h, a))
    mask = torch.from_numpy(batch["action_mask"])  # (B, H) bool
    instr = torch.from_numpy(np.stack([instr_of[int(i)] for i in batch["episode_index"]]))  # (B, I)
    extra = {"image": torch.from_numpy(batch["image"])} if "image" in batch else {}  # (B, H, W, 3) uint8
    loss = policy.flow_loss(obs_n, instr, chunk_n, mask, generator=generator, **extra).mean()
    total = loss
    if aux is not None:  # the keypoints of this forward pass regress the standardised targets
        weight, mean, std = aux
        target = torch.from_numpy(((batch["state"] - mean) / std).astype(np.float32))
        total = loss + weight * (policy.aux_prediction() - target).square().mean()
    optimiser.zero_grad(set_to_none=True)
    total.backward()
    nn.utils.clip_grad_norm_(policy.parameters(), grad_clip)
    optimiser.step()
    return float(loss.detach())


def random_shift(image: np.ndarray, pad: int, generator: torch.Generator) -> np.ndarray:
    """Frames (B, S, S, 3), each shifted by up to ``pad`` pixels in x and y (edges repeated).

    The frames are numpy, as the sampler gives them; the offsets come from ``generator``, so one seed fixes a run.
    """
    b, h, w, _ = image.shape
    padded = np.pad(image, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")  # (B, S+2p, S+2p, 3)
    dy, dx = (torch.randint(0, 2 * pad + 1, (2, b), generator=generator)).numpy()  # (B,) each
    rows = dy[:, None] + np.arange(h)[None, :]  # (B, S)
    cols = dx[:, None] + np.arange(w)[None, :]  # (B, S)
    return padded[np.arange(b)[:, None, None], rows[:, :, None], cols[:, None, :]]  # (B, S, S, 3)


def _cosine_with_warmup(warmup: int, total: int) -> Callable[[int], float]:
    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(1, total - warmup)
        return 0.1 + 0.9 * 0.5 * (1.0 + float(np.cos(np.pi * min(1.0, progress))))

    return factor
