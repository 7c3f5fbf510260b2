"""lerobot's ACT and Diffusion Policy as campaign policies: ``lerobot_act`` and ``lerobot_diffusion``.

Both need the lerobot route (``make setup EXTRAS=dev,lerobot``).

``lerobot_act`` is lerobot's own ACT (``ACTConfig`` / ``ACTPolicy``). It uses no VAE and no image backbone, and
nothing comes from the hub. The normalised observation is both its robot-state and its environment-state input
(ACT needs an image or an environment state, and lerobot 0.4.4's ACT without the VAE also reads the robot state's
device, so it needs both). Its shape comes from
:class:`~tdagger_dist.policy.config.PolicyConfig`:

- ``chunk_size`` = ``chunk`` and ``n_action_steps`` = ``execute``;
- ``dim_model`` = ``d_model``, ``n_heads``, ``n_encoder_layers`` = ``n_layers``, one decoder layer;
- ``dim_feedforward`` = 4·``d_model``, and ``dropout``.

What differs from ``vla_flow``:

- ACT takes no language, so the instruction embedding is not used. Every suite variant keeps its instruction in ID
  and OOD, so ``vla_flow`` gains nothing from it either.
- The bridge is the documented tap (:mod:`~tdagger_dist.policy.lerobot_adapter`): the encoder's output
  mean-pooled over its tokens, (B, ``d_model``).
- ``flow_loss`` is ACT's own objective, per sample: the L1 error of the predicted chunk over the valid steps. It
  keeps the protocol's name, and Diff-DAgger scores with it as it does with the flow loss.
- ACT without its VAE is a regression, so ``predict_chunk`` ignores ``deterministic`` and ``generator``.

``lerobot_diffusion`` is lerobot's own Diffusion Policy (``DiffusionConfig`` / ``DiffusionPolicy``: a conditional 1-D
U-Net, DDIM with ``flow_steps`` inference steps over 100 training steps, one observation step). It takes the same two
state inputs; its U-Net has ``down_dims`` = (``d_model``, 2·``d_model``), so its horizon is ``chunk`` rounded up to
a multiple of 4 (12 for 10), and the steps past ``chunk`` are padding. Its bridge is the documented tap: the global
conditioning vector, (B, 2·``obs_dim``). ``flow_loss`` is its own denoising loss per sample (the noise's MSE over
the valid steps), and ``predict_chunk`` starts DDIM from zero noise when ``deterministic``, else from noise drawn
from ``generator``.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from tdagger_dist.extras.lerobot import import_lerobot
from tdagger_dist.policy.config import PolicyConfig, register_policy
from tdagger_dist.policy.lerobot_adapter import lerobot_bridge_tap
from tdagger_dist.policy.model import _hold_last_valid, check_chunk_and_mask

ENV_STATE = "observation.environment_state"
ROBOT_STATE = "observation.state"


def _check_obs(config: PolicyConfig, obs_n: Tensor, image: Tensor | None) -> None:
    if image is not None or config.image_size > 0:
        got = "no image" if image is None else f"an image of shape {tuple(image.shape)}"
        raise ValueError(
            f"camera frames are only supported by vla_flow so far: a lerobot policy got image_size={config.image_size} "
            f"and {got} (use image_size=0 and image=None)"
        )
    if obs_n.ndim != 2 or obs_n.shape[1] != config.obs_dim:
        raise ValueError(f"obs_n must have shape (B, obs_dim={config.obs_dim}), got {tuple(obs_n.shape)}")


@register_policy("lerobot_act")
class LeRobotACTPolicy(nn.Module):
    """lerobot's ACT behind the campaign's policy protocol (module docstring)."""

    policy_name: str  # set by @register_policy

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        import_lerobot("lerobot.policies.act.modeling_act")  # raises with the install route when it is absent
        from lerobot.configs.types import FeatureType, PolicyFeature
        from lerobot.policies.act.configuration_act import ACTConfig
        from lerobot.policies.act.modeling_act import ACTPolicy

        self.config = config
        c = config
        act_config = ACTConfig(
            input_features={
                ROBOT_STATE: PolicyFeature(type=FeatureType.STATE, shape=(c.obs_dim,)),
                ENV_STATE: PolicyFeature(type=FeatureType.ENV, shape=(c.obs_dim,)),
            },
            output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(c.act_dim,))},
            chunk_size=c.chunk,
            n_action_steps=c.execute,
            dim_model=c.d_model,
            n_heads=c.n_heads,
            dim_feedforward=c.ff_dim,
            n_encoder_layers=c.n_layers,
            n_decoder_layers=1,
            dropout=c.dropout,
            use_vae=False,
            pretrained_backbone_weights=None,
            device="cpu",
        )
        self.act = ACTPolicy(act_config)
        self._tap: Any = lerobot_bridge_tap(self.act)  # stays on: every forward leaves its bridge in .last

    def _run(self, obs_n: Tensor, image: Tensor | None) -> tuple[Tensor, Tensor]:
        _check_obs(self.config, obs_n, image)
        chunk, _ = self.act.model({ROBOT_STATE: obs_n, ENV_STATE: obs_n})  # (B, H, A)
        return chunk, self._tap.last

    def bridge_features(self, obs_n: Tensor, instr: Tensor, *, image: Tensor | None = None) -> Tensor:
        """Bridge feature z (B, d_model): ACT's encoder output, mean over tokens (``instr`` is not used)."""
        return self._run(obs_n, image)[1]

    def predict_chunk(
        self,
        obs_n: Tensor,
        instr: Tensor,
        *,
        image: Tensor | None = None,
        deterministic: bool = True,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Normalised action chunk (B, H, A) and bridge feature z (B, d)."""
        return self._run(obs_n, image)

    def forward(self, obs_n: Tensor, instr: Tensor, image: Tensor | None = None) -> Tensor:
        """Normalised action chunk (B, H, A)."""
        return self._run(obs_n, image)[0]

    def flow_loss(
        self,
        obs_n: Tensor,
        instr: Tensor,
        chunk: Tensor,
        mask: Tensor,
        *,
        image: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Per-sample L1 error (B,) of the predicted chunk, mean over valid steps and action dims (ACT's loss)."""
        c, b = self.config, obs_n.shape[0]
        check_chunk_and_mask(c, b, chunk, mask)
        predicted, _ = self._run(obs_n, image)
        err = (predicted - torch.nan_to_num(chunk)).abs().mean(dim=2)  # (B, H); padded steps masked below
        valid = mask.to(err.dtype)
        return (err * valid).sum(dim=1) / valid.sum(dim=1).clamp(min=1.0)


@register_policy("lerobot_diffusion")
class LeRobotDiffusionPolicy(nn.Module):
    """lerobot's Diffusion Policy behind the campaign's policy protocol (module docstring)."""

    policy_name: str  # set by @register_policy

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        import_lerobot("lerobot.policies.diffusion.modeling_diffusion")
        from lerobot.configs.types import FeatureType, PolicyFeature
        from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
        from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

        self.config = config
        c = config
        down = (c.d_model, 2 * c.d_model)
        factor = 2 ** len(down)
        self.horizon = -(-c.chunk // factor) * factor  # chunk rounded up to the U-Net's downsampling factor
        dp_config = DiffusionConfig(
            input_features={
                ROBOT_STATE: PolicyFeature(type=FeatureType.STATE, shape=(c.obs_dim,)),
                ENV_STATE: PolicyFeature(type=FeatureType.ENV, shape=(c.obs_dim,)),
            },
            output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(c.act_dim,))},
            n_obs_steps=1,
            horizon=self.horizon,
            n_action_steps=c.execute,
            drop_n_last_frames=0,
            down_dims=down,
            diffusion_step_embed_dim=c.d_model,
            noise_scheduler_type="DDIM",
            num_train_timesteps=100,
            num_inference_steps=c.flow_steps,
            pretrained_backbone_weights=None,
            device="cpu",
        )
        self.dp = DiffusionPolicy(dp_config)
        self._tap: Any = lerobot_bridge_tap(self.dp)  # wraps _prepare_global_conditioning on this instance

    def _batch(self, obs_n: Tensor, image: Tensor | None) -> dict[str, Tensor]:
        _check_obs(self.config, obs_n, image)
        one_step = obs_n.unsqueeze(1)  # (B, n_obs_steps=1, D)
        return {ROBOT_STATE: one_step, ENV_STATE: one_step}

    def bridge_features(self, obs_n: Tensor, instr: Tensor, *, image: Tensor | None = None) -> Tensor:
        """Bridge feature z (B, 2·obs_dim): the global conditioning (``instr`` is not used)."""
        return self.dp.diffusion._prepare_global_conditioning(self._batch(obs_n, image))

    def predict_chunk(
        self,
        obs_n: Tensor,
        instr: Tensor,
        *,
        image: Tensor | None = None,
        deterministic: bool = True,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Normalised action chunk (B, H, A) by DDIM and bridge feature z (B, d)."""
        c, b = self.config, obs_n.shape[0]
        z = self.bridge_features(obs_n, instr, image=image)
        shape = (b, self.horizon, c.act_dim)
        noise = torch.zeros(shape) if deterministic else torch.randn(shape, generator=generator)
        sample = self.dp.diffusion.conditional_sample(b, global_cond=z, noise=noise)
        return sample[:, : c.chunk], z

    def forward(self, obs_n: Tensor, instr: Tensor, image: Tensor | None = None) -> Tensor:
        """Deterministic normalised action chunk (B, H, A)."""
        return self.predict_chunk(obs_n, instr, image=image)[0]

    def flow_loss(
        self,
        obs_n: Tensor,
        instr: Tensor,
        chunk: Tensor,
        mask: Tensor,
        *,
        image: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Per-sample denoising loss (B,): the predicted noise's MSE over valid steps and action dims.

        Padded steps (``mask`` False, and the horizon past ``chunk``) hold the last valid action, as lerobot's datasets
        pad, so the values stored there never matter; noise and timesteps are drawn from ``generator``.
        """
        c, b = self.config, obs_n.shape[0]
        check_chunk_and_mask(c, b, chunk, mask)
        diffusion = self.dp.diffusion
        pad = self.horizon - c.chunk
        held = _hold_last_valid(chunk, mask)  # what is stored at padded steps never reaches the U-Net
        trajectory = torch.cat([held, held[:, -1:].expand(b, pad, c.act_dim)], dim=1)  # (B, horizon, A)
        valid = torch.nn.functional.pad(mask, (0, pad), value=False).to(trajectory.dtype)  # (B, horizon)
        cond = self.bridge_features(obs_n, instr, image=image)
        eps = torch.randn(trajectory.shape, generator=generator)
        steps = torch.randint(0, diffusion.noise_scheduler.config.num_train_timesteps, (b,), generator=generator)
        noisy = diffusion.noise_scheduler.add_noise(trajectory, eps, steps)
        err = (diffusion.unet(noisy, steps, global_cond=cond) - eps).square().mean(dim=2)  # (B, horizon)
        return (err * valid).sum(dim=1) / valid.sum(dim=1).clamp(min=1.0)
