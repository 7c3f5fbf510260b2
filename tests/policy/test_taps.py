import pytest
import torch
from torch import nn

from tdagger_dist.policy import BridgeTap, MethodTap


class DictOut(nn.Module):
    def forward(self, x):
        return {"feat": 2 * x, "other": x}


class TupleOut(nn.Module):
    def forward(self, x):
        return (None, x + 1, x)


class Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.dict_out = DictOut()
        self.tuple_out = TupleOut()

    def features(self, x):
        return x.sum(dim=1)

    def forward(self, x):
        self.dict_out(x)
        self.tuple_out(x)
        return self.features(x)


def test_unknown_path_lists_available_modules(small_policy):
    with pytest.raises(ValueError, match=r"no submodule at path 'brige' in VLAFlowPolicy; available.*'bridge'") as err:
        BridgeTap(small_policy, "brige")
    assert "first 20 of" in str(err.value) and "'trunk'" in str(err.value)


def test_reduce_select_and_tuples(small_policy, small_config):
    obs = torch.randn(2, small_config.obs_dim)
    instr = torch.randn(2, small_config.instruction_dim)
    with BridgeTap(small_policy, "trunk", reduce="mean_tokens") as pooled, BridgeTap(small_policy, "bridge") as z:
        small_policy.bridge_features(obs, instr)
        assert pooled.last.shape == (2, small_config.d_model)
        assert torch.equal(small_policy.bridge(pooled.last), z.last)
    net = Net()
    x = torch.randn(4, 3, 5)
    with (
        BridgeTap(net, "dict_out", select="feat", reduce="mean_tokens_seq_first") as d,
        BridgeTap(net, "tuple_out", reduce=lambda t: t.flatten(1)) as t,
    ):
        net(x)
        assert torch.equal(d.last, (2 * x).mean(dim=0))
        assert torch.equal(t.last, (x + 1).flatten(1))
    with pytest.raises(ValueError, match="unknown reduce='max'"):
        BridgeTap(net, "dict_out", reduce="max")
    with BridgeTap(net, "dict_out", select="missing"), pytest.raises(ValueError, match="cannot select 'missing'"):
        net(x)


def test_remove_and_value(small_policy, small_config):
    tap = BridgeTap(small_policy, "bridge")
    with pytest.raises(RuntimeError, match="nothing captured at 'bridge'"):
        tap.value()
    obs, instr = torch.randn(1, small_config.obs_dim), torch.randn(1, small_config.instruction_dim)
    small_policy.bridge_features(obs, instr)
    assert tap.calls == 1 and not tap.last.requires_grad
    tap.remove()
    tap.remove()  # idempotent
    small_policy.bridge_features(obs, instr)
    assert tap.calls == 1
    tap.clear()
    assert tap.last is None


def test_method_tap_wraps_and_restores():
    net = Net()
    x = torch.randn(2, 3)
    with MethodTap(net, "features") as tap:
        out = net(x)
        assert torch.equal(tap.last, out) and tap.calls == 1
    assert "features" not in vars(net)  # the class method is back
    net(x)
    assert tap.calls == 1
    holder = nn.Module()
    holder.inner = net
    with MethodTap(holder, "inner.features", reduce=lambda t: t[:, None]) as tap:
        holder.inner(x)
        assert tap.last.shape == (2, 1)
    with pytest.raises(ValueError, match="has no attribute 'nope'"):
        MethodTap(holder, "nope.features")
    with pytest.raises(ValueError, match="is not a method"):
        MethodTap(holder, "inner.training")
