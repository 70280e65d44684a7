"""sb3_repmt.common.finetune: fine-tuning by a named recipe, with a fresh buffer and a warm-up in
which the pretrained policy acts, for RepMT-SAC, CTRL-SAC and SB3's SAC."""

import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback
from stable_baselines3.common.env_util import make_vec_env
from toy_envs import (
    SMALL,
    SMALL_REPMT,
    TOY_ENV_ID,
    TOY_REPMT_KWARGS,
    PointMassTasks,
    toy_mean_return,
)

from sb3_repmt import CTRLSAC, RECIPES, RepMTSAC
from sb3_repmt.common import representation_sac
from sb3_repmt.common.finetune import fine_tune, model_recipe


def make_sac(**kwargs):
    return SAC(
        "MultiInputPolicy",
        PointMassTasks(),
        policy_kwargs={"net_arch": [32, 32]},
        batch_size=32,
        learning_starts=50,
        seed=0,
        **kwargs,
    )


def make_repmt(learning_starts=50, **kwargs):
    return RepMTSAC(
        "RepMTPolicy",
        PointMassTasks(),
        policy_kwargs=SMALL_REPMT,
        batch_size=32,
        learning_starts=learning_starts,
        seed=0,
        **kwargs,
    )


def make_ctrl(**kwargs):
    return CTRLSAC(
        "CTRLPolicy",
        PointMassTasks(),
        policy_kwargs=SMALL,
        batch_size=32,
        learning_starts=50,
        seed=0,
        **kwargs,
    )


class Recorder(BaseCallback):
    """Appends ``read(model)`` to ``self.seen`` at every environment step."""

    def __init__(self, read):
        super().__init__()
        self.read = read
        self.seen: list = []

    def _on_step(self) -> bool:
        self.seen.append(self.read(self.model))
        return True


def _params(module):
    return [p.detach().clone() for p in module.parameters()]


def _changed(before, module):
    return any(not th.equal(a, b) for a, b in zip(before, module.parameters(), strict=True))


@pytest.fixture(autouse=True)
def _restore_awac_weights():
    """_count_awac_steps wraps the update's AWAC weights: put the original back after a test."""
    original = representation_sac.awac_weights
    yield
    representation_sac.awac_weights = original


def _count_awac_steps(model):
    """Count the AWAC actor steps of the updates from now on (the update computes the AWAC
    weights once per AWAC step); the returned list grows by one per step."""
    calls = []
    weights = representation_sac.awac_weights

    def counting(*args, **kwargs):
        calls.append(1)
        return weights(*args, **kwargs)

    representation_sac.awac_weights = counting
    return calls


def _snapshot(model):
    return {
        "phi": _params(model.critic.phi_net),
        "mu": _params(model.mu),
        "heads": _params(model.critic.w_heads),
        "actor": _params(model.actor),
    }


def _what_changed(before, model):
    modules = {
        "phi": model.critic.phi_net,
        "mu": model.mu,
        "heads": model.critic.w_heads,
        "actor": model.actor,
    }
    return {name: _changed(before[name], module) for name, module in modules.items()}


# ------------------------------------------------------------------------------ the recipes
def test_the_recipe_table_and_the_defaults():
    assert list(RECIPES) == ["frozen_awac", "trained_awac", "frozen_sac", "trained_sac"]
    assert {n: (r.freeze, r.awac_temperature) for n, r in RECIPES.items()} == {
        "frozen_awac": (True, 0.1),
        "trained_awac": (False, 0.1),
        "frozen_sac": (True, None),
        "trained_sac": (False, None),
    }
    assert RepMTSAC.default_recipe == "frozen_awac" and CTRLSAC.default_recipe == "frozen_sac"
    assert model_recipe(make_repmt()).name == "frozen_awac"
    assert model_recipe(make_ctrl()).name == "frozen_sac"
    assert model_recipe(make_sac()).name == "trained_sac"  # SB3's models have no default


@pytest.mark.parametrize(
    "recipe, frozen, awac",
    [
        ("frozen_awac", True, True),
        ("trained_awac", False, True),
        ("frozen_sac", True, False),
        ("trained_sac", False, False),
    ],
)
def test_each_recipe_trains_what_it_says(recipe, frozen, awac):
    """Frozen recipes leave phi and mu as pretrained, trained ones move them; the heads w and the
    actor learn in every recipe; the AWAC recipes take the AWAC actor step (at temperature 0.1)
    at every update, the others SAC's."""
    model = make_repmt()
    before = _snapshot(model)
    awac_steps = _count_awac_steps(model)
    temperatures = Recorder(lambda m: m.awac_temperature)
    fine_tune(model, None, 80, recipe=recipe, learning_starts=40, callback=temperatures)
    made = model._n_updates
    assert made == 40
    assert _what_changed(before, model) == {
        "phi": not frozen,
        "mu": not frozen,
        "heads": True,
        "actor": True,
    }
    assert model.representation_frozen == frozen  # a frozen representation stays frozen
    assert set(temperatures.seen) == ({0.1} if awac else {None})
    assert len(awac_steps) == (made if awac else 0)
    # the recipe stays applied (visible on the model); learning_starts is the model's again
    assert model.awac_temperature == (0.1 if awac else None) and model.recipe == recipe
    assert model.learning_starts == 50
    if frozen:  # phi's target is phi, not a Polyak average of it
        target = model.critic_target.phi_net.parameters()
        phi = model.critic.phi_net.parameters()
        assert all(th.equal(a, b) for a, b in zip(phi, target, strict=True))


def test_the_default_recipes_of_repmt_and_ctrl_sac():
    for make, awac in ((make_repmt, True), (make_ctrl, False)):
        model = make()
        before = _snapshot(model)
        awac_steps = _count_awac_steps(model)
        model.fine_tune(None, 80, learning_starts=40)
        assert model.representation_frozen
        changed = _what_changed(before, model)
        assert not changed["phi"] and not changed["mu"] and changed["heads"] and changed["actor"]
        assert len(awac_steps) == (40 if awac else 0), type(model).__name__


def test_a_trained_recipe_unfreezes_a_frozen_model():
    model = make_repmt()
    model.freeze_representation()
    assert not any(p.requires_grad for p in model.mu.parameters())
    phi = _params(model.critic.phi_net)
    fine_tune(model, None, 80, recipe="trained_sac", learning_starts=40)
    assert not model.representation_frozen and _changed(phi, model.critic.phi_net)
    assert all(p.requires_grad for p in model.critic.phi_net.parameters())
    assert all(p.requires_grad for p in model.mu.parameters())


@pytest.mark.parametrize("recipe", ["frozen_awac", "trained_awac", "frozen_sac"])
def test_recipes_that_need_a_representation_are_refused_for_sac(recipe):
    model = make_sac()
    model.learn(60)
    actor = _params(model.actor)
    with pytest.raises(ValueError, match=rf"recipe '{recipe}' .* SAC has no representation"):
        fine_tune(model, None, 100, recipe=recipe)
    # refused before anything ran: no step, no update, the buffer kept
    assert model.num_timesteps == 60 and model.replay_buffer.size() == 60
    assert not _changed(actor, model.actor) and not hasattr(model, "awac_temperature")


def test_an_unknown_recipe_is_refused_with_the_accepted_ones():
    model = make_repmt()
    for bad in ("frozen", "FROZEN_AWAC", 3):
        with pytest.raises(ValueError, match="unknown fine-tuning recipe") as error:
            fine_tune(model, None, 100, recipe=bad)
        assert all(name in str(error.value) for name in RECIPES)
    # nothing was applied: not frozen, SAC's actor step, no step taken
    assert not model.representation_frozen and model.awac_temperature is None
    assert model.num_timesteps == 0
    with pytest.raises(ValueError, match="unknown fine-tuning recipe 'nope'"):
        fine_tune(make_sac(), None, 100, recipe="nope")


def test_bad_budgets_are_refused():
    model = make_repmt()
    with pytest.raises(ValueError, match="learning_starts must be an integer >= 0, got -1"):
        fine_tune(model, None, 100, learning_starts=-1)
    with pytest.raises(ValueError, match="total_timesteps must be an integer >= 1, got 0"):
        fine_tune(model, None, 0)


class Explode(BaseCallback):
    def _on_step(self) -> bool:
        raise RuntimeError("boom")


def test_learning_starts_and_gradient_steps_are_restored_when_fine_tuning_fails():
    model = make_repmt()
    model.learn(60)
    with pytest.raises(RuntimeError, match="boom"):
        fine_tune(model, None, 100, learning_starts=70, callback=Explode())
    assert type(model) is RepMTSAC  # never swapped
    assert model.learning_starts == 50 and model.gradient_steps == 1
    assert model.recipe == "frozen_awac" and model.awac_temperature == 0.1  # applied first


def test_the_recipe_is_applied_to_the_model_and_saved_with_it(tmp_path):
    """apply_recipe sets what train() reads, in plain attributes a file keeps; learn() after it
    is the recipe's update (a custom loop's fine-tuning)."""
    model = make_repmt()
    assert model.recipe is None and model.awac_temperature is None
    assert model.apply_recipe("frozen_awac").name == "frozen_awac"
    assert model.representation_frozen and model.awac_temperature == 0.1
    awac_steps = _count_awac_steps(model)
    phi = _params(model.critic.phi_net)
    model.learn(80)
    assert len(awac_steps) == 30 and not _changed(phi, model.critic.phi_net)
    model.save(tmp_path / "m.zip")
    loaded = RepMTSAC.load(tmp_path / "m.zip")
    assert (loaded.recipe, loaded.awac_temperature) == ("frozen_awac", 0.1)
    assert loaded.representation_frozen
    loaded.apply_recipe("trained_sac")
    assert not loaded.representation_frozen and loaded.awac_temperature is None
    with pytest.raises(ValueError, match="unknown fine-tuning recipe 'nope'"):
        loaded.apply_recipe("nope")


# ------------------------------------------------------------------------ warm-up and buffer
def _deviation_from_policy(model) -> float:
    """Mean |replay action - the policy's deterministic action| over the replay buffer."""
    buffer = model.replay_buffer
    n = buffer.size()
    obs = {key: value[:n, 0] for key, value in buffer.observations.items()}
    actions, _ = model.predict(obs, deterministic=True)
    return float(np.abs(buffer.actions[:n, 0] - model.policy.scale_action(actions)).mean())


@pytest.mark.parametrize("make", [make_sac, make_repmt], ids=["sac", "repmt_sac"])
def test_the_warmup_is_the_pretrained_policy_acting_and_makes_no_update(make):
    model = make()
    with th.no_grad():  # a nearly deterministic policy (std ~5e-5), as a pretrained one is
        model.actor.log_std.weight.zero_()
        model.actor.log_std.bias.fill_(-10.0)
    updates = Recorder(lambda m: m._n_updates)
    # The warm-up is the whole run: the policy that acted is the one we compare to. The model's
    # own learning_starts (50) is below it: SB3 would draw uniform actions until step 50 and
    # update after it.
    fine_tune(model, None, 100, learning_starts=100, callback=updates)
    assert model.num_timesteps == 100 and model.replay_buffer.size() == 100
    assert set(updates.seen) == {0}  # no update during the warm-up
    assert _deviation_from_policy(model) < 0.01
    # Past the warm-up, one update per step (train_freq 1, gradient_steps 1, one env).
    updates.seen.clear()
    fine_tune(model, None, 80, learning_starts=60, callback=updates)
    assert set(updates.seen[:60]) == {0} and model._n_updates == 20


def test_sac_fine_tune_after_load(tmp_path):
    model = make_sac()
    model.learn(100)
    model.save(tmp_path / "sac.zip")
    loaded = SAC.load(tmp_path / "sac.zip", env=PointMassTasks(goals=[(1.0, -1.0)]))
    assert loaded.num_timesteps > loaded.learning_starts and loaded.replay_buffer.size() == 0
    actor, critic = _params(loaded.actor), _params(loaded.critic)
    updates = loaded._n_updates
    fine_tune(loaded, None, total_timesteps=120, recipe="trained_sac", learning_starts=80)
    assert loaded.num_timesteps == 120 and loaded.replay_buffer.size() == 120
    assert loaded._n_updates - updates == 120 - 80
    assert loaded.learning_starts == 50
    assert type(loaded) is SAC
    assert _changed(actor, loaded.actor) and _changed(critic, loaded.critic)
    assert np.all(loaded.replay_buffer.observations["task"][:120] == np.float32([1.0, -1.0]))


def test_the_buffer_is_reset_and_the_number_of_envs_may_change():
    model = make_repmt()
    model.learn(60)
    env = make_vec_env(TOY_ENV_ID, n_envs=2, seed=0, env_kwargs={"goals": [(1.0, 1.0)]})
    fine_tune(model, env, 120, learning_starts=80)
    buffer = model.replay_buffer
    assert model.n_envs == 2 and buffer.n_envs == 2 and model.num_timesteps == 120
    assert buffer.pos == 60  # 120 steps of 2 envs, none of the pretraining's transitions
    assert np.all(buffer.observations["task"][:60] == np.float32([1.0, 1.0]))


def test_an_env_of_other_spaces_is_refused_before_the_model_changes():
    class OtherState(PointMassTasks):
        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            box = self.observation_space["state"]
            self.observation_space["state"] = type(box)(-np.inf, np.inf, (5,), np.float32)

    model = make_repmt()
    model.learn(60)
    env = make_vec_env(OtherState, n_envs=3)
    with pytest.raises(ValueError, match="Observation spaces do not match"):
        fine_tune(model, env, 100)
    # no recipe applied, the env, its number and the buffer kept
    assert not model.representation_frozen and model.awac_temperature is None
    assert model.n_envs == model.env.num_envs == 1 and model.replay_buffer.size() == 60


def test_the_fresh_buffer_of_an_n_step_model_samples_n_step_returns():
    from sb3_repmt.common.buffers import DictNStepReplayBuffer

    model = make_repmt(n_steps=3)
    fine_tune(model, None, 80, learning_starts=40)
    buffer = model.replay_buffer
    assert isinstance(buffer, DictNStepReplayBuffer) and buffer.n_steps == 3
    assert buffer.size() == 80 and model._n_updates == 40
    assert buffer.sample(8).discounts is not None


def test_checkpoints_during_fine_tuning_load_as_the_algorithm(tmp_path):
    model = make_repmt(learning_starts=20)
    model.learn(40)
    checkpoint = CheckpointCallback(save_freq=50, save_path=str(tmp_path), name_prefix="ft")
    fine_tune(model, None, total_timesteps=60, learning_starts=30, callback=checkpoint)
    (path,) = tmp_path.glob("ft_*.zip")
    loaded = RepMTSAC.load(path)
    assert type(loaded) is RepMTSAC and loaded.representation_frozen
    # load() re-applies the freeze: phi and mu take no gradient, the heads do
    assert not any(p.requires_grad for p in loaded.critic.phi_net.parameters())
    assert not any(p.requires_grad for p in loaded.mu.parameters())
    assert all(p.requires_grad for p in loaded.critic.w_heads.parameters())


def test_unfreeze_makes_phi_and_mu_learn_again():
    model = make_repmt()
    model.freeze_representation()
    assert model.representation_frozen
    model.unfreeze_representation()
    assert not model.representation_frozen
    assert all(p.requires_grad for p in model.critic.phi_net.parameters())
    assert all(p.requires_grad for p in model.mu.parameters())


@pytest.mark.slow
def test_default_adaptation_improves_the_return_on_new_toy_tasks():
    """RepMT-SAC's default fine-tuning (frozen phi, the AWAC actor at temperature 0.1) raises the
    return on goals outside those the model was pretrained on: the toy's corners (the goals
    between the pretraining ones it reaches zero-shot)."""
    new_goals = [(1.0, -1.0), (-1.0, -1.0)]
    model = RepMTSAC("RepMTPolicy", PointMassTasks(), seed=0, **TOY_REPMT_KWARGS)
    model.learn(3_000)
    before = toy_mean_return(model, new_goals)
    phi = _params(model.critic.phi_net)
    # Seeded: SB3 does not seed an env given after construction, and an unseeded draw of the
    # fine-tuning data failed this bound once in a full run (+4.1; seeds 0-3 give +7.7 to +17).
    new_env = PointMassTasks(goals=new_goals)
    new_env.reset(seed=0)
    model.fine_tune(new_env, total_timesteps=3_000, learning_starts=300)
    after = toy_mean_return(model, new_goals)
    assert model.representation_frozen and model.awac_temperature == 0.1  # the recipe stays
    assert not _changed(phi, model.critic.phi_net)
    assert after > before + 5.0, (before, after)
