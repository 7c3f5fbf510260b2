import pytest
import torch

from tdagger_dist.policy import Normalizer, PolicyConfig, VLAFlowPolicy

# The machine's 2 cores are shared with simulations: keep every policy test single-threaded.
torch.set_num_threads(1)

OBS_DIM = 40


@pytest.fixture
def small_config() -> PolicyConfig:
    return PolicyConfig(obs_dim=OBS_DIM, d_model=32, n_heads=2, instruction_dim=16, flow_steps=4)


@pytest.fixture
def small_policy(small_config) -> VLAFlowPolicy:
    torch.manual_seed(0)
    return VLAFlowPolicy(small_config).eval()


@pytest.fixture
def fitted_normalizer(small_config) -> Normalizer:
    g = torch.Generator().manual_seed(1)
    obs = torch.randn(200, small_config.obs_dim, generator=g).numpy() * 0.3 + 0.1
    act = (torch.rand(200, small_config.act_dim, generator=g).numpy() * 2 - 1) * 0.5
    return Normalizer().fit(obs, act)
