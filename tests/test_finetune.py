"""sb3_repmt.common.finetune: fresh warm-up fine-tuning, for plain SAC as for RepMT-SAC."""

import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback
from toy_envs import TOY_REPMT_KWARGS, PointMassTasks, toy_mean_return

from sb3_repmt import RepMTSAC
from sb3_repmt.common.finetune import fine_tune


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
        policy_kwargs={"net_arch": [32, 32], "feature_dim": 16},
        batch_size=32,
        learning_starts=learning_starts,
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


def test_sac_fine_tune_after_load(tmp_path):
    model = make_sac()
    model.learn(100)
    model.save(tmp_path / "sac.zip")
    loaded = SAC.load(tmp_path / "sac.zip", env=PointMassTasks(goals=[(1.0, -1.0)]))
    assert loaded.num_timesteps > loaded.learning_starts and loaded.replay_buffer.size() == 0
    actor = [p.detach().clone() for p in loaded.actor.parameters()]
    updates = loaded._n_updates
    fine_tune(loaded, None, total_timesteps=120, learning_starts=80, freeze=False)
    assert loaded.num_timesteps == 120 and loaded.replay_buffer.size() == 120
    assert loaded._n_updates - updates == 120 - 80
    assert loaded.learning_starts == 50
    assert type(loaded) is SAC
    assert any(
        not np.array_equal(a, b.detach())
        for a, b in zip(actor, loaded.actor.parameters(), strict=True)
    )
    assert np.all(loaded.replay_buffer.observations["task"][:120] == np.float32([1.0, -1.0]))


def test_freezing_a_model_without_representation_is_an_error():
    with pytest.raises(ValueError, match="no representation to freeze"):
        fine_tune(make_sac(), None, total_timesteps=10)


@pytest.mark.parametrize("warmup, policy_calls", [("policy", 30), ("random", 0)])
def test_policy_warmup_for_sac(warmup, policy_calls):
    model = make_sac()
    calls = []
    predict = model.predict
    model.predict = lambda *a, **k: calls.append(1) or predict(*a, **k)
    fine_tune(model, None, total_timesteps=30, learning_starts=30, freeze=False, warmup=warmup)
    assert len(calls) == policy_calls


def test_checkpoints_during_fine_tuning_load_as_the_algorithm(tmp_path):
    model = make_repmt(learning_starts=20)
    model.learn(40)
    checkpoint = CheckpointCallback(save_freq=50, save_path=str(tmp_path), name_prefix="ft")
    fine_tune(model, None, total_timesteps=60, learning_starts=30, callback=checkpoint)
    (path,) = tmp_path.glob("ft_*.zip")
    loaded = RepMTSAC.load(path)
    assert type(loaded) is RepMTSAC and loaded.representation_frozen


def _params(module):
    return [p.detach().clone() for p in module.parameters()]


def _changed(before, module):
    return any(not th.equal(a, b) for a, b in zip(before, module.parameters(), strict=True))


@pytest.mark.parametrize("algo", ["sac", "repmt_sac"])
def test_critic_warmup_holds_the_actor_and_entropy_then_releases_them(algo):
    model = make_sac() if algo == "sac" else make_repmt()
    model.learn(100)
    actor, critic = _params(model.actor), _params(model.critic)
    log_ent_coef = model.log_ent_coef.detach().clone()
    kwargs = {"freeze": algo != "sac", "learning_starts": 20, "critic_warmup_updates": 40}
    fine_tune(model, None, total_timesteps=60, **kwargs)  # exactly 40 updates
    assert not _changed(actor, model.actor) and th.equal(log_ent_coef, model.log_ent_coef)
    assert _changed(critic, model.critic)
    assert type(model) in (SAC, RepMTSAC)
    fine_tune(model, None, total_timesteps=30, **{**kwargs, "critic_warmup_updates": 5})
    assert _changed(actor, model.actor) and not th.equal(log_ent_coef, model.log_ent_coef)


def test_negative_critic_warmup_is_an_error():
    with pytest.raises(ValueError, match="critic_warmup_updates must be an integer >= 0, got -1"):
        fine_tune(make_sac(), None, total_timesteps=10, freeze=False, critic_warmup_updates=-1)


def test_representation_options_on_a_model_without_representation_are_an_error():
    with pytest.raises(ValueError, match="no representation critic"):
        fine_tune(make_sac(), None, total_timesteps=10, freeze=False, fit_heads=True)
    with pytest.raises(ValueError, match="no representation critic"):
        fine_tune(make_sac(), None, total_timesteps=10, freeze=False, actor_loss="awac")
    with pytest.raises(ValueError, match="no representation critic"):
        fine_tune(make_sac(), None, total_timesteps=10, freeze=False, awac_temperature=0.5)


def test_default_adaptation_improves_the_return_on_new_toy_tasks():
    """RepMT-SAC's default fine-tuning (frozen phi, the AWAC actor at temperature 0.1) raises the
    return on goals outside those the model was pretrained on: the toy's corners (the goals
    between the pretraining ones it reaches zero-shot; benchmarks/toy_adaptation.py)."""
    new_goals = [(1.0, -1.0), (-1.0, -1.0)]
    model = RepMTSAC("RepMTPolicy", PointMassTasks(), seed=0, **TOY_REPMT_KWARGS)
    model.learn(3_000)
    before = toy_mean_return(model, new_goals)
    phi = [p.detach().clone() for p in model.critic.phi_net.parameters()]
    # Seeded: SB3 does not seed an env given after construction, and an unseeded draw of the
    # fine-tuning data failed this bound once in a full run (+4.1; seeds 0-3 give +7.7 to +17).
    new_env = PointMassTasks(goals=new_goals)
    new_env.reset(seed=0)
    model.fine_tune(new_env, total_timesteps=3_000, learning_starts=300)
    after = toy_mean_return(model, new_goals)
    assert model.representation_frozen
    assert all(th.equal(a, b) for a, b in zip(phi, model.critic.phi_net.parameters(), strict=True))
    assert after > before + 5.0, (before, after)


def test_fine_tuning_learning_rate_applies_during_fine_tuning_only():
    model = make_repmt()
    model.learn(100)
    record = Recorder(lambda m: m.representation_optimizer.param_groups[0]["lr"])
    seen = record.seen

    fine_tune(
        model, None, total_timesteps=80, learning_starts=20, learning_rate=1e-5, callback=record
    )
    assert max(seen[-10:]) == pytest.approx(1e-5)  # set on the optimizers by train()
    assert model.learning_rate == 3e-4 and model.lr_schedule(0.5) == pytest.approx(3e-4)
    with pytest.raises(ValueError, match="learning_rate must be"):
        fine_tune(model, None, total_timesteps=10, learning_rate=-1.0)


def test_fine_tuning_learning_rate_replaces_the_actor_learning_rate_until_the_end():
    model = make_repmt(actor_learning_rate=1e-4)
    model.learn(100)
    record = Recorder(lambda m: m.actor.optimizer.param_groups[0]["lr"])
    seen = record.seen

    fine_tune(
        model, None, total_timesteps=80, learning_starts=20, learning_rate=5e-5, callback=record
    )
    assert max(seen[-10:]) == pytest.approx(5e-5)
    assert model.actor_learning_rate == 1e-4
    fine_tune(model, None, total_timesteps=80, learning_starts=20, callback=record)
    assert max(seen[-10:]) == pytest.approx(1e-4)  # without one, the model's actor lr


def test_n_step_fine_tuning_samples_n_step_returns_and_restores_the_buffer_class():
    from stable_baselines3.common.buffers import DictReplayBuffer

    from sb3_repmt.common.buffers import DictNStepReplayBuffer

    model = make_repmt()
    model.learn(100)
    record = Recorder(lambda m: m.replay_buffer)
    seen = record.seen

    fine_tune(model, None, total_timesteps=80, learning_starts=40, n_steps=4, callback=record)
    buffer = seen[-1]
    assert isinstance(buffer, DictNStepReplayBuffer) and buffer.n_steps == 4
    assert buffer.gamma == model.gamma
    assert buffer.sample(8).discounts is not None
    # The model's own buffer class (what a later learn() or reset builds) is back.
    assert model.replay_buffer_class is DictReplayBuffer
    assert "n_steps" not in model.replay_buffer_kwargs
    with pytest.raises(ValueError, match="n_steps=3 needs a fresh replay buffer"):
        fine_tune(model, None, total_timesteps=10, n_steps=3, reset_buffer=False)
    with pytest.raises(ValueError, match="n_steps must be an integer >= 1, got 0"):
        fine_tune(model, None, total_timesteps=10, n_steps=0)


def test_awac_advantage_option_is_used_during_fine_tuning_only():
    model = make_repmt()
    model.learn(100)
    record = Recorder(lambda m: m.awac_advantage)
    seen = record.seen

    fine_tune(
        model,
        None,
        total_timesteps=60,
        learning_starts=40,
        awac_advantage="target",
        callback=record,
    )
    assert set(seen) == {"target"} and model.awac_advantage == "q"
    with pytest.raises(ValueError, match="awac_advantage must be one of"):
        fine_tune(model, None, total_timesteps=10, awac_advantage="mc")
    with pytest.raises(ValueError, match="no representation critic"):
        fine_tune(make_sac(), None, total_timesteps=10, freeze=False, awac_advantage="target")


def _deviation_from_policy(model) -> float:
    """Mean |replay action - the policy's deterministic action| over the replay buffer."""
    buffer = model.replay_buffer
    n = buffer.size()
    obs = {key: value[:n, 0] for key, value in buffer.observations.items()}
    actions, _ = model.predict(obs, deterministic=True)
    return float(np.abs(buffer.actions[:n, 0] - model.policy.scale_action(actions)).mean())


def test_action_noise_widens_the_replay_actions_during_fine_tuning_only():
    from stable_baselines3.common.noise import NormalActionNoise

    model = make_repmt()
    model.learn(100)
    with th.no_grad():  # a nearly deterministic policy (std ~5e-5), as a pretrained one is
        model.actor.log_std.weight.zero_()
        model.actor.log_std.bias.fill_(-10.0)
    phi = _params(model.critic.phi_net)
    record = Recorder(lambda m: m.action_noise)
    # No update (the warm-up is the whole run): the policy that acted is the one we compare to.
    fine_tune(model, None, total_timesteps=150, learning_starts=150)
    quiet = _deviation_from_policy(model)
    fine_tune(
        model, None, total_timesteps=150, learning_starts=150, action_noise=0.5, callback=record
    )
    noisy = _deviation_from_policy(model)
    assert quiet < 0.01 and noisy > 0.2, (quiet, noisy)
    assert all(isinstance(noise, NormalActionNoise) for noise in record.seen)
    assert np.allclose(record.seen[0]._sigma, 0.5) and model.action_noise is None
    # With updates, the frozen representation stays bit-identical on this path too.
    fine_tune(model, None, total_timesteps=120, learning_starts=60, action_noise=0.3)
    assert not _changed(phi, model.critic.phi_net)
    for bad in (-0.1, "0.3", True):
        with pytest.raises(ValueError, match="action_noise"):
            fine_tune(model, None, total_timesteps=10, action_noise=bad)


class ScrambleActorAtTheEnd(BaseCallback):
    """Replaces the actor's weights by noise when training ends: a fine-tuning that ruins the
    policy, which the selection has to undo."""

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        generator = th.Generator().manual_seed(0)
        with th.no_grad():
            for p in self.model.actor.parameters():
                p.copy_(3.0 * th.randn(p.shape, generator=generator))


def saved_state(model):
    """Every tensor that ``model.save`` keeps (networks, optimizer moments, entropy
    coefficient), copied, by a flat name."""
    from stable_baselines3.common.save_util import recursive_getattr

    state_dicts, tensors = model._get_torch_save_params()
    flat = {}
    for name in state_dicts:
        state = recursive_getattr(model, name).state_dict()
        if name == "policy":
            flat.update({f"policy.{k}": v.detach().clone() for k, v in state.items()})
        else:  # an optimizer: its per-parameter moments
            for index, moments in state["state"].items():
                for key, value in moments.items():
                    flat[f"{name}.{index}.{key}"] = th.as_tensor(value).clone()
    for name in tensors:
        flat[name] = recursive_getattr(model, name).detach().clone()
    return flat


def test_selection_scores_the_same_episodes_twice_and_counts_their_steps():
    from sb3_repmt.common.finetune import selection_return

    model = make_repmt()
    model.learn(60)
    first = selection_return(model, 3, seed=5)
    second = selection_return(model, 3, seed=5)
    other = selection_return(model, 3, seed=6)
    assert first["returns"] == second["returns"] and first["returns"] != other["returns"]
    assert len(first["returns"]) == 3 and first["env_steps"] == 3 * 50  # one env, 50-step episodes
    assert model._last_obs is None  # the next learn() starts from a reset


def test_selection_reverts_a_fine_tuning_that_made_the_policy_worse():
    model = make_repmt()
    model.learn(200)
    model.freeze_representation()  # what fine_tune does first; the snapshot is taken after it
    before = saved_state(model)
    fine_tune(
        model,
        None,
        total_timesteps=400,
        learning_starts=50,
        selection_episodes=2,
        callback=ScrambleActorAtTheEnd(),
    )
    report = model.selection_report
    assert not report["kept_fine_tuned"]
    assert report["after"]["mean_return"] < report["before"]["mean_return"]
    assert report["training_steps"] == 400 - 2 * report["before"]["env_steps"] == 200
    assert model.num_timesteps == 200
    after = saved_state(model)
    assert before.keys() == after.keys()
    assert all(th.equal(before[k], after[k]) for k in before), "not restored bit for bit"
    # the model then acts as before fine-tuning: the first selection's episodes again
    from sb3_repmt.common.finetune import selection_return

    assert selection_return(model, 2, 0)["returns"] == report["before"]["returns"]


def test_selection_keeps_a_fine_tuning_that_improved_the_policy():
    new_goals = [(1.0, -1.0), (-1.0, -1.0)]
    model = RepMTSAC("RepMTPolicy", PointMassTasks(), seed=0, **TOY_REPMT_KWARGS)
    model.learn(3_000)
    phi = [p.detach().clone() for p in model.critic.phi_net.parameters()]
    new_env = PointMassTasks(goals=new_goals)
    new_env.reset(seed=0)
    model.fine_tune(new_env, total_timesteps=3_200, learning_starts=300, selection_episodes=2)
    report = model.selection_report
    assert report["kept_fine_tuned"], report
    assert report["after"]["mean_return"] > report["before"]["mean_return"] + 5.0, report
    assert report["env_steps"] == 3_200 and model.num_timesteps == 3_000
    assert all(th.equal(a, b) for a, b in zip(phi, model.critic.phi_net.parameters(), strict=True))


def test_selection_warmup_stores_the_scored_episodes_and_starts_training_that_much_earlier():
    updates = {}
    for warm in (False, True):
        model = make_repmt()
        model.learn(60)
        start = model._n_updates
        fine_tune(
            model,
            None,
            total_timesteps=400,
            learning_starts=150,
            selection_episodes=2,
            selection_warmup=warm,
        )
        updates[warm] = model._n_updates - start
        report = model.selection_report
        assert model.learning_starts == 50  # the model's own value, restored
        buffer = model.replay_buffer
        if not warm:
            assert report["warmup_steps_stored"] == 0
            assert buffer.pos == report["training_steps"] == 200
            continue
        # Rows 0-99 of the fresh buffer are the two scored episodes (one env, 50 steps each),
        # then the 200 training steps.
        assert report["warmup_steps_stored"] == report["before"]["env_steps"] == 100
        assert buffer.pos == 100 + report["training_steps"] == 300
        stored = [float(buffer.rewards[k * 50 : (k + 1) * 50, 0].sum()) for k in range(2)]
        assert np.allclose(stored, report["before"]["returns"], atol=1e-4)
        assert buffer.dones[49, 0] == 1 and buffer.dones[99, 0] == 1
    # training starts at step 150 - 100 = 50 instead of 150 of the 200 training steps
    assert updates[True] == updates[False] + 100, updates


def test_an_unfinished_selection_episode_is_marked_as_a_truncation():
    from stable_baselines3.common.buffers import ReplayBuffer

    from sb3_repmt.common.finetune import _truncate_last_transitions

    model = make_repmt()
    box = model.observation_space["state"]
    model.replay_buffer = ReplayBuffer(10, box, model.action_space, n_envs=2)
    obs = np.zeros((2, *box.shape), dtype=np.float32)
    action = np.zeros((2, *model.action_space.shape), dtype=np.float32)
    dones = np.array([True, False])
    model.replay_buffer.add(obs, obs, action, np.ones(2), dones, [{}, {}])
    _truncate_last_transitions(model, dones)
    # the open episode of env 1 ends there for an n-step sample; env 0's termination stays one
    assert model.replay_buffer.timeouts[0].tolist() == [0.0, 1.0]
    assert model.replay_buffer.dones[0].tolist() == [1.0, 0.0]


def test_selection_arguments_are_checked():
    model = make_repmt()
    with pytest.raises(ValueError, match="selection_episodes"):
        fine_tune(model, None, total_timesteps=100, selection_episodes=-1)
    with pytest.raises(ValueError, match="needs selection_episodes > 0"):
        fine_tune(model, None, total_timesteps=100, selection_warmup=True)
    with pytest.raises(ValueError, match="selection_warmup must be True or False"):
        fine_tune(model, None, total_timesteps=100, selection_episodes=1, selection_warmup="yes")
    with pytest.raises(ValueError, match="leaves 0 of total_timesteps=200"):
        fine_tune(model, None, total_timesteps=200, learning_starts=50, selection_episodes=2)


def test_freeze_must_be_a_bool():
    # a yaml's "freeze: no" is a bool, but a string or a number is refused with the accepted values
    model = make_repmt()
    for bad in ("false", 0, None):
        with pytest.raises(ValueError, match="freeze must be True or False"):
            fine_tune(model, None, total_timesteps=100, freeze=bad)


@pytest.mark.parametrize("independent_phi", [True, False])
def test_partly_frozen_phi_trains_only_its_output_layer_and_keeps_that_through_save_load(
    tmp_path, independent_phi
):
    from sb3_repmt.common.representation_sac import phi_linear_layers

    model = RepMTSAC(
        "RepMTPolicy",
        PointMassTasks(),
        policy_kwargs={"net_arch": [32, 32], "feature_dim": 16, "independent_phi": independent_phi},
        batch_size=32,
        learning_starts=50,
        seed=0,
    )
    model.learn(100)
    phi_net, target_phi = model.critic.phi_net, model.critic_target.phi_net
    last = phi_linear_layers(model.critic)[-1]  # the output layer; its LayerNorm comes after it
    names = [n for n, _ in phi_net.named_parameters()]
    trainable = {n for n in names if int(n.split(".")[0]) >= last}
    assert trainable and len(trainable) < len(names)
    phi = {n: p.detach().clone() for n, p in phi_net.named_parameters()}
    mu = [p.detach().clone() for p in model.mu.parameters()]
    fine_tune(model, None, total_timesteps=150, learning_starts=50, trainable_phi_layers=1)
    assert model.representation_frozen and model.trainable_phi_layers == 1
    now = dict(phi_net.named_parameters())
    for name in names:  # the output layer and its LayerNorm learn, the hidden layers do not
        assert th.equal(phi[name], now[name]) == (name not in trainable), name
    assert not _changed(mu, model.mu)
    # phi's target: the frozen layers equal phi's, the trainable ones follow by Polyak averaging
    for name, p in target_phi.named_parameters():
        if name in trainable:
            assert not th.equal(p, now[name]) and not th.equal(p, phi[name]), name
        else:
            assert th.equal(p, now[name]), name
    model.save(tmp_path / "partly.zip")
    loaded = RepMTSAC.load(tmp_path / "partly.zip", env=PointMassTasks())
    assert loaded.representation_frozen and loaded.trainable_phi_layers == 1
    flags = {n: p.requires_grad for n, p in loaded.critic.phi_net.named_parameters()}
    assert flags == {n: n in trainable for n in names}
    assert not any(p.requires_grad for p in loaded.mu.parameters())
    # the full freeze again: nothing of phi trains
    fine_tune(loaded, None, total_timesteps=120, learning_starts=60)
    assert loaded.trainable_phi_layers == 0
    assert not any(p.requires_grad for p in loaded.critic.phi_net.parameters())


def test_trainable_phi_layers_is_checked():
    model = make_repmt()
    with pytest.raises(ValueError, match="phi has 3 linear layers; give 0 to 3"):
        model.freeze_representation(trainable_phi_layers=4)
    with pytest.raises(ValueError, match="trainable_phi_layers"):
        model.freeze_representation(trainable_phi_layers=-1)
    with pytest.raises(ValueError, match="needs freeze=True"):
        fine_tune(model, None, total_timesteps=100, freeze=False, trainable_phi_layers=1)
    with pytest.raises(ValueError, match="no representation to freeze"):
        fine_tune(make_sac(), None, total_timesteps=100, trainable_phi_layers=1)
    kwargs = {"net_arch": [32, 32], "feature_dim": 16, "state_block_dim": 6}
    block = RepMTSAC("RepMTPolicy", PointMassTasks(), policy_kwargs=kwargs, seed=0)
    with pytest.raises(ValueError, match="second feature block"):
        block.freeze_representation(trainable_phi_layers=1)
    model.freeze_representation(trainable_phi_layers=3)  # all of phi, mu still frozen
    assert all(p.requires_grad for p in model.critic.phi_net.parameters())
    assert not any(p.requires_grad for p in model.mu.parameters())
    model.unfreeze_representation()
    assert model.trainable_phi_layers == 0 and all(p.requires_grad for p in model.mu.parameters())
