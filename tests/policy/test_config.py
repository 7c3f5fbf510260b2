import pytest
from pydantic import ValidationError

from tdagger_dist.policy import PolicyConfig, VLAFlowPolicy, make_policy, policy_names, register_policy


def test_defaults_and_derived_values():
    c = PolicyConfig(obs_dim=45)
    assert (c.act_dim, c.chunk, c.execute, c.d_model, c.n_layers, c.n_heads) == (7, 10, 5, 128, 2, 4)
    assert (c.n_obs_tokens, c.instruction_dim, c.flow_steps, c.dropout) == (4, 64, 10, 0.0)
    assert (c.n_tokens, c.head_dim, c.bridge_dim, c.flat_chunk_dim, c.ff_dim) == (5, 32, 128, 70, 512)


def test_round_trips_through_a_dict():
    c = PolicyConfig(obs_dim=33, chunk=8, execute=8)
    assert PolicyConfig.model_validate(c.model_dump()) == c


def test_execute_must_not_exceed_chunk():
    with pytest.raises(ValidationError, match=r"execute=11 must be <= chunk=10"):
        PolicyConfig(obs_dim=4, execute=11)
    with pytest.raises(ValidationError, match="execute"):
        PolicyConfig(obs_dim=4, execute=0)


def test_image_fields_default_to_a_state_policy_and_round_trip():
    c = PolicyConfig(obs_dim=4)
    assert (c.image_size, c.image_patch, c.n_image_tokens, c.n_tokens) == (0, 16, 0, 5)
    camera = PolicyConfig(obs_dim=4, image_size=64)
    assert (camera.n_image_tokens, camera.n_tokens, camera.image_token_slice) == (16, 21, slice(5, 21))
    assert PolicyConfig(obs_dim=4, image_size=12, image_patch=4).n_image_tokens == 9
    assert PolicyConfig.model_validate(camera.model_dump(mode="json")) == camera


# not a multiple of the patch, smaller than one patch, odd
@pytest.mark.parametrize(("size", "patch", "remainder"), [(20, 8, 4), (4, 8, 4), (6, 4, 2)])
def test_image_size_must_be_a_multiple_of_the_patch(size, patch, remainder):
    message = rf"image_size={size} must be 0 .* multiple of image_patch={patch} .*= {remainder}\)"
    with pytest.raises(ValidationError, match=message):
        PolicyConfig(obs_dim=4, image_size=size, image_patch=patch)


def test_image_size_and_patch_ranges():
    with pytest.raises(ValidationError, match="image_size"):
        PolicyConfig(obs_dim=4, image_size=-8)
    with pytest.raises(ValidationError, match="image_patch"):
        PolicyConfig(obs_dim=4, image_size=8, image_patch=0)
    with pytest.raises(ValidationError, match=r"image_patch\n.*multiple of 4 \[type=multiple_of, input_value=6"):
        PolicyConfig(obs_dim=4, image_size=12, image_patch=6)


def test_d_model_must_divide_by_heads():
    with pytest.raises(ValidationError, match=r"d_model=30 must be divisible by n_heads=4"):
        PolicyConfig(obs_dim=4, d_model=30)


@pytest.mark.parametrize("bad", [{"obs_dim": 0}, {"obs_dim": 4, "dropout": 1.0}, {"obs_dim": 4, "flow_steps": 0}])
def test_out_of_range_values_raise_with_the_value(bad):
    with pytest.raises(ValidationError) as err:
        PolicyConfig(**bad)
    assert str(list(bad.values())[-1]) in str(err.value)


def test_frozen_and_extra_forbidden():
    c = PolicyConfig(obs_dim=4)
    with pytest.raises(ValidationError):
        c.chunk = 3
    with pytest.raises(ValidationError, match="unknown_field"):
        PolicyConfig(obs_dim=4, unknown_field=1)
    with pytest.raises(ValidationError, match="obs_dim"):
        PolicyConfig()


def test_registry():
    assert "vla_flow" in policy_names()
    assert isinstance(make_policy("vla_flow", PolicyConfig(obs_dim=5, d_model=16)), VLAFlowPolicy)
    assert VLAFlowPolicy.policy_name == "vla_flow"
    with pytest.raises(ValueError, match=r"unknown policy 'nope'; choose one of \[.*'vla_flow'.*\]"):
        make_policy("nope", PolicyConfig(obs_dim=5))
    with pytest.raises(ValueError, match="already registered"):
        register_policy("vla_flow")(type("Other", (), {}))
