"""sb3_repmt.common: the contrastive loss, observation key selection, ensembles, unique rows,
the one-liner resolution."""

import inspect
import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from toy_envs import TOY_ENV_ID, PointMassTasks

from sb3_repmt.common.contrastive import contrastive_loss, feature_spread
from sb3_repmt.common.networks import (
    EnsembleLinear,
    ObsKeys,
    check_observation_keys,
    ensemble_mlp,
    unique_rows,
)
from sb3_repmt.common.utils import resolve_policy_and_env

# ----------------------------------------------------------------------------------------------
# contrastive_loss
# ----------------------------------------------------------------------------------------------


def reference_contrastive_loss(phi: th.Tensor, mu: th.Tensor) -> float:
    """The loss written out, in float64."""
    logits = phi.double() @ mu.double().T
    log_softmax = logits - th.logsumexp(logits, dim=1, keepdim=True)
    return -log_softmax.diagonal().mean().item()


def test_uninformative_features_give_log_batch_size():
    for batch_size in (8, 256):
        loss, _ = contrastive_loss(th.zeros(batch_size, 16), th.randn(batch_size, 16))
        assert loss.item() == pytest.approx(math.log(batch_size), rel=1e-6)


def test_matches_the_written_out_loss():
    gen = th.Generator().manual_seed(0)
    phi, mu = th.randn(32, 8, generator=gen), th.randn(32, 8, generator=gen)
    loss, _ = contrastive_loss(phi, mu)
    assert loss.item() == pytest.approx(reference_contrastive_loss(phi, mu), rel=1e-5)


def test_the_logits_are_plain_inner_products():
    """No temperature: the logits are <phi, mu> as given (scaling phi by 3 sharpens the loss
    exactly as the written-out loss says)."""
    assert list(inspect.signature(contrastive_loss).parameters) == ["phi", "mu"]
    gen = th.Generator().manual_seed(2)
    phi, mu = th.randn(32, 8, generator=gen), th.randn(32, 8, generator=gen)
    sharper, _ = contrastive_loss(3.0 * phi, mu)
    assert sharper.item() == pytest.approx(reference_contrastive_loss(3.0 * phi, mu), rel=1e-5)
    assert sharper.item() != pytest.approx(contrastive_loss(phi, mu)[0].item(), rel=1e-3)


def test_accuracy_counts_rows_whose_diagonal_wins():
    phi = th.eye(4)
    mu = th.eye(4)
    mu[3] = th.tensor([0.0, 0.0, 2.0, -1.0])  # rows 2 and 3 now prefer another column
    _, accuracy = contrastive_loss(phi, mu)
    assert accuracy.item() == pytest.approx(0.5)


def test_float32_and_stable_for_low_precision_and_large_logits():
    gen = th.Generator().manual_seed(1)
    phi = (1e3 * th.randn(16, 8, generator=gen)).bfloat16()
    mu = th.randn(16, 8, generator=gen).bfloat16()
    loss, _ = contrastive_loss(phi, mu)
    assert loss.dtype == th.float32
    assert th.isfinite(loss)
    assert loss.item() == pytest.approx(reference_contrastive_loss(phi, mu), rel=1e-3)


def test_gradients_reach_phi_and_mu():
    phi = th.randn(8, 4, requires_grad=True)
    mu = th.randn(8, 4, requires_grad=True)
    loss, _ = contrastive_loss(phi, mu)
    loss.backward()
    assert phi.grad is not None and phi.grad.abs().sum() > 0
    assert mu.grad is not None and mu.grad.abs().sum() > 0


# ----------------------------------------------------------------------------------------------
# ObsKeys, check_observation_keys
# ----------------------------------------------------------------------------------------------

DICT_SPACE = spaces.Dict(
    {
        "state": spaces.Box(-1, 1, (3,)),
        "task": spaces.Box(-1, 1, (2,)),
        "reference": spaces.Box(-1, 1, (2, 2)),
    }
)


def test_obs_keys_selects_and_concatenates_in_order():
    obs = {
        "state": th.tensor([[1.0, 2.0, 3.0]]),
        "task": th.tensor([[4.0, 5.0]]),
        "reference": th.tensor([[[6.0, 7.0], [8.0, 9.0]]]),
    }
    select = ObsKeys(DICT_SPACE, ("reference", "task"))
    assert select.output_dim == 6
    assert select(obs).tolist() == [[6.0, 7.0, 8.0, 9.0, 4.0, 5.0]]
    assert ObsKeys(DICT_SPACE, ("state",))(obs).tolist() == [[1.0, 2.0, 3.0]]
    assert ObsKeys(DICT_SPACE, None).output_dim == 9  # every key


def test_obs_keys_on_a_box_takes_the_whole_observation():
    select = ObsKeys(spaces.Box(-1, 1, (2, 3)), None)
    assert select.output_dim == 6
    assert select(th.ones(5, 2, 3)).shape == (5, 6)


def test_missing_keys_error_names_missing_and_available_keys():
    with pytest.raises(
        ValueError, match=r"\['goal'\].*Available keys: \['reference', 'state', 'task'\]"
    ):
        check_observation_keys(DICT_SPACE, ("state", "goal"), "state_keys", "SomePolicy")
    with pytest.raises(ValueError, match="at least one"):
        check_observation_keys(DICT_SPACE, (), "task_keys", "SomePolicy")
    assert check_observation_keys(DICT_SPACE, "state", "state_keys", "SomePolicy") == ("state",)


# ----------------------------------------------------------------------------------------------
# resolve_policy_and_env: Algo("EnvId-v0"), Algo(env), Algo(policy, env)
# ----------------------------------------------------------------------------------------------

ALIASES = {"MyPolicy": object, "MultiInputPolicy": object}


def resolve(policy, env=None):
    return resolve_policy_and_env(policy, env, "MyPolicy", ALIASES, "Algo")


def test_env_id_alone_selects_the_default_policy():
    assert resolve(TOY_ENV_ID) == ("MyPolicy", TOY_ENV_ID)


def test_env_instance_alone_selects_the_default_policy():
    env = PointMassTasks()
    assert resolve(env) == ("MyPolicy", env)


def test_sb3_form_is_unchanged():
    env = PointMassTasks()
    assert resolve("MultiInputPolicy", env) == ("MultiInputPolicy", env)
    assert resolve("MyPolicy", TOY_ENV_ID) == ("MyPolicy", TOY_ENV_ID)
    assert resolve(dict, None) == (dict, None)  # a class, as load() passes it
    assert resolve(None, env) == ("MyPolicy", env)


def test_unknown_name_without_env_is_a_clear_error():
    with pytest.raises(ValueError, match=r"neither a policy .* nor a registered gymnasium"):
        resolve("NoSuchThing-v0")
    assert "NoSuchThing-v0" not in gym.registry


def test_toy_env_is_deterministic():
    """The algorithm tests rely on it: the same actions from the same start give the same path."""
    paths = []
    for _ in range(2):
        env = PointMassTasks()
        obs, _ = env.reset(seed=3)
        path = [obs["state"]]
        for t in range(10):
            obs, *_ = env.step(np.array([np.sin(t), np.cos(t)], np.float32))
            path.append(obs["state"])
        paths.append(np.array(path))
    np.testing.assert_array_equal(paths[0], paths[1])


def test_contrastive_loss_of_an_ensemble_is_the_mean_of_its_members():
    gen = th.Generator().manual_seed(3)
    phi, mu = th.randn(2, 16, 8, generator=gen), th.randn(16, 8, generator=gen)
    loss, accuracy = contrastive_loss(phi, mu)
    losses = [contrastive_loss(phi[k], mu) for k in range(2)]
    assert loss.item() == pytest.approx(np.mean([l_k.item() for l_k, _ in losses]), rel=1e-6)
    assert accuracy.item() == pytest.approx(np.mean([a_k.item() for _, a_k in losses]))
    assert feature_spread(phi).item() == pytest.approx(
        np.mean([feature_spread(phi[k]).item() for k in range(2)]), rel=1e-6
    )


def test_ensemble_mlp_members_are_independent_mlps():
    net = ensemble_mlp(3, 5, 4, [7], layer_norm_output=True)
    x = th.randn(6, 5)
    out = net(x)
    assert out.shape == (3, 6, 4)
    # Member k equals the plain MLP built from its slices, whether the input is shared or not.
    linears = [m for m in net if isinstance(m, EnsembleLinear)]
    norm = net[-1]
    for k in range(3):
        hidden = th.relu(x @ linears[0].weight[k] + linears[0].bias[k])
        expected = th.nn.functional.layer_norm(
            hidden @ linears[1].weight[k] + linears[1].bias[k], (4,)
        )
        expected = expected * norm.weight[k] + norm.bias[k]
        assert th.allclose(out[k], expected, atol=1e-6)
    assert th.allclose(net(x.expand(3, 6, 5)), out, atol=1e-6)
    assert not th.allclose(linears[0].weight[0], linears[0].weight[1])


# ----------------------------------------------------------------------------------------------
# unique_rows
# ----------------------------------------------------------------------------------------------


def test_unique_rows_finds_each_distinct_row_once():
    tasks = th.eye(7)[th.tensor([2, 0, 2, 2, 1, 0, 2, 1])]
    rows, inverse = unique_rows(tasks)
    assert inverse is not None and rows.shape == (3, 7)
    assert th.equal(rows.index_select(0, inverse), tasks)
    assert len({tuple(r.tolist()) for r in rows}) == 3
    # rows that differ in one coordinate only stay apart
    close = th.tensor([[0.5, 0.25], [0.5, 0.25 + 1e-7], [0.5, 0.25], [0.5, 0.25 + 1e-7]])
    rows, inverse = unique_rows(close)
    assert inverse is not None and rows.shape == (2, 2)
    assert th.equal(rows.index_select(0, inverse), close)


def test_unique_rows_returns_the_batch_when_there_is_nothing_to_gain_or_keys_collide():
    distinct = th.randn(16, 7)
    rows, inverse = unique_rows(distinct)
    assert inverse is None and rows is distinct
    # The projection weights are 1 and 2 for two columns: [2, 0] and [0, 1] project alike.
    colliding = th.tensor([[2.0, 0.0], [0.0, 1.0]] * 4)
    rows, inverse = unique_rows(colliding)
    assert inverse is None and rows is colliding
    single = th.ones(1, 3)
    assert unique_rows(single)[1] is None
