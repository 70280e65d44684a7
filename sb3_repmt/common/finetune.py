"""Fine-tuning with fresh warm-up data, for RepMT-SAC, CTRL-SAC and plain SB3 off-policy models.

After ``Model.load(path, env=new_env)`` the replay buffer is empty (it is not in the zip) while
``num_timesteps`` is already past ``learning_starts``, so ``learn(reset_num_timesteps=False)``
would train on the first few transitions of the new tasks. :func:`fine_tune` restarts the step
counter, gives the model a fresh buffer and a real warm-up, and (for the representation
algorithms) freezes phi and mu first.
"""

from __future__ import annotations

import copy
import math
from typing import Any, Literal, TypeVar

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.noise import ActionNoise, NormalActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.save_util import recursive_getattr
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.vec_env import VecNormalize
from stable_baselines3.her.her_replay_buffer import HerReplayBuffer

from sb3_repmt.common.utils import check_bool, check_float, check_int

ModelT = TypeVar("ModelT", bound=OffPolicyAlgorithm)


def _fine_tuning_class(
    algorithm: type[OffPolicyAlgorithm],
    policy_warmup: bool,
    actor_frozen_until: int,
    fit_heads: bool = False,
) -> type[OffPolicyAlgorithm]:
    """A subclass of ``algorithm`` for one fine-tuning run.

    With ``policy_warmup``, the policy acts during the warm-up: SB3 draws uniform actions while
    ``num_timesteps < learning_starts``, and this subclass passes ``learning_starts=0`` to
    ``_sample_action`` instead. While ``_n_updates < actor_frozen_until``, the learning rates of
    the actor and of the entropy coefficient are set to 0 after SB3 sets them, so that only the
    critic learns (Adam with a zero learning rate leaves the parameters unchanged). With
    ``fit_heads``, the first call of ``train()`` (at the end of the warm-up) first fits the
    critic heads in closed form on the warm-up transitions (``model.fit_task_heads()``).
    :func:`fine_tune` swaps the model's class for the duration of the run only, which keeps
    saves made meanwhile (by a checkpoint callback) exactly as usual: SB3 saves the model's
    attributes, not its class.
    """

    class FineTuning(algorithm):  # type: ignore[valid-type, misc]
        _heads_fitted = not fit_heads

        def train(self, *args: Any, **kwargs: Any) -> None:
            if not self._heads_fitted:
                type(self)._heads_fitted = True
                self.head_fit_report = self.fit_task_heads()
            super().train(*args, **kwargs)

        def _sample_action(self, learning_starts: int, *args: Any, **kwargs: Any) -> Any:
            if policy_warmup:
                learning_starts = 0
            return super()._sample_action(learning_starts, *args, **kwargs)

        def _update_learning_rate(self, optimizers: Any) -> None:
            super()._update_learning_rate(optimizers)
            if self._n_updates < actor_frozen_until:
                for optimizer in (self.actor.optimizer, getattr(self, "ent_coef_optimizer", None)):
                    for group in getattr(optimizer, "param_groups", []):
                        group["lr"] = 0.0

    FineTuning.__name__ = FineTuning.__qualname__ = algorithm.__name__
    return FineTuning


def reset_replay_buffer(model: OffPolicyAlgorithm) -> None:
    """Give ``model`` a new, empty replay buffer like the one ``_setup_model()`` builds."""
    assert model.replay_buffer_class is not None
    kwargs = dict(model.replay_buffer_kwargs)
    if issubclass(model.replay_buffer_class, HerReplayBuffer):
        kwargs["env"] = model.env
    model.replay_buffer = model.replay_buffer_class(
        model.buffer_size,
        model.observation_space,
        model.action_space,
        device=model.device,
        n_envs=model.n_envs,
        optimize_memory_usage=model.optimize_memory_usage,
        **kwargs,
    )


def selection_return(
    model: OffPolicyAlgorithm, episodes: int, seed: int, store: bool = False
) -> dict[str, Any]:
    """Fly the model's deterministic policy on the first episodes of its own (vectorized)
    environment after seeding it with ``seed``: the same seed gives the same episodes (tasks and
    starts) to two policies, so that their returns compare on equal terms.

    Runs ``ceil(episodes / n_envs)`` rounds; round ``k`` seeds the envs with
    ``seed + k * n_envs`` (env i: ``+ i``) and lasts until every env has ended its first
    episode (an env that ends early goes on stepping its next episode, which is not scored, but
    its steps count). With :class:`~stable_baselines3.common.vec_env.VecNormalize`, its
    statistics are not updated and the original rewards are summed.

    With ``store``, every transition (scored or not) also goes into the model's replay buffer, as
    ``learn()`` would store it; the last one of each env in a round, unless it ended an episode,
    is marked as a truncation, so that an n-step sample never runs into the next round's reset.

    :return: ``mean_return`` (over every scored episode: a whole number of rounds, so at least
        ``episodes``), ``returns`` (one per episode) and ``env_steps`` (every env step taken,
        over all envs).
    """
    env = model.get_env()
    if env is None:
        raise ValueError("selection needs the model's environment; give fine_tune an env")
    n_envs = env.num_envs
    normalize = env if isinstance(env, VecNormalize) else None
    training = normalize.training if normalize is not None else False
    if normalize is not None:
        normalize.training = False
    returns: list[float] = []
    steps = 0
    try:
        for round_index in range(math.ceil(episodes / n_envs)):
            env.seed(seed + round_index * n_envs)
            observation = env.reset()
            if store:
                _start_storing(model, observation)
            ended = np.zeros(n_envs, dtype=bool)
            total = np.zeros(n_envs)
            dones = np.zeros(n_envs, dtype=bool)
            while not ended.all():
                action, _ = model.predict(observation, deterministic=True)  # type: ignore[arg-type]
                observation, reward, dones, infos = env.step(action)
                if store:
                    buffer_action = action
                    if isinstance(model.action_space, spaces.Box):
                        buffer_action = model.policy.scale_action(action)
                    model._store_transition(
                        model.replay_buffer,  # type: ignore[arg-type]
                        buffer_action,
                        observation,
                        reward,
                        dones,
                        infos,
                    )
                if normalize is not None:
                    reward = normalize.get_original_reward()
                steps += n_envs
                total += np.where(ended, 0.0, reward)
                ended |= dones
            if store:
                _truncate_last_transitions(model, dones)
            returns.extend(float(r) for r in total)
    finally:
        if normalize is not None:
            normalize.training = training
    model._last_obs = None  # type: ignore[assignment]  # the next learn() resets the env
    return {"mean_return": float(np.mean(returns)), "returns": returns, "env_steps": steps}


def _start_storing(model: OffPolicyAlgorithm, observation: Any) -> None:
    """Set what ``_store_transition`` reads for the first transition after a reset."""
    model._last_obs = observation
    normalize = model._vec_normalize_env
    if normalize is not None:
        model._last_original_obs = normalize.get_original_obs()


def _truncate_last_transitions(model: OffPolicyAlgorithm, dones: np.ndarray) -> None:
    """Mark the newest transition of each env that did not end an episode as a truncation: an
    n-step sample (SB3's ``NStepReplayBuffer``, :class:`DictNStepReplayBuffer`) stops at a
    ``timeouts`` flag and bootstraps from its stored next observation; a one-step sample reads
    the flag only together with ``dones``, which stays 0, so nothing changes for it."""
    buffer = model.replay_buffer
    assert buffer is not None
    row = (buffer.pos - 1) % buffer.buffer_size
    buffer.timeouts[row, ~np.asarray(dones, dtype=bool)] = 1.0


def _snapshot(model: OffPolicyAlgorithm) -> dict[str, Any]:
    """Copies of everything ``model.save`` keeps of the networks: SB3's ``get_parameters()``
    (the policy's and the optimizers' state dicts) and the PyTorch variables (e.g. the entropy
    coefficient)."""
    _, tensors = model._get_torch_save_params()
    return {
        "parameters": copy.deepcopy(model.get_parameters()),
        "tensors": {name: recursive_getattr(model, name).detach().clone() for name in tensors},
    }


def _restore(model: OffPolicyAlgorithm, snapshot: dict[str, Any]) -> None:
    """Put back what :func:`_snapshot` copied, in place (parameters keep their identity)."""
    model.set_parameters(snapshot["parameters"], exact_match=True, device=model.device)
    for name, tensor in snapshot["tensors"].items():
        recursive_getattr(model, name).data.copy_(tensor)


def fine_tune(
    model: ModelT,
    env: GymEnv | str | None,
    total_timesteps: int,
    learning_starts: int | None = None,
    reset_buffer: bool = True,
    freeze: bool = True,
    warmup: Literal["policy", "random"] = "policy",
    critic_warmup_updates: int = 0,
    actor_loss: str | None = None,
    awac_temperature: float | None = None,
    fit_heads: bool | None = None,
    awac_advantage: str | None = None,
    n_steps: int | None = None,
    learning_rate: float | Schedule | None = None,
    action_noise: ActionNoise | float | None = None,
    selection_episodes: int = 0,
    selection_seed: int = 0,
    selection_warmup: bool = False,
    trainable_phi_layers: int = 0,
    callback: MaybeCallback = None,
    log_interval: int = 4,
    tb_log_name: str | None = None,
    progress_bar: bool = False,
) -> ModelT:
    """Adapt ``model`` to new tasks for ``total_timesteps`` steps, with fresh warm-up data.

    The step counter restarts at 0; the first ``learning_starts`` steps only collect data;
    then training goes on as in ``learn()``. ``learning_starts`` is restored afterwards.

    :param model: an SB3 off-policy model (RepMTSAC, CTRLSAC, SAC, ...)
    :param env: the environment of the new tasks (an instance or a registered id);
        None keeps the current one
    :param total_timesteps: number of environment steps of fine-tuning, warm-up included
    :param learning_starts: steps collected before the first update (None: the model's)
    :param reset_buffer: start from an empty replay buffer, so that the updates see only
        transitions of the new tasks (this also allows another number of environments)
    :param freeze: call ``model.freeze_representation()`` first (the paper's downstream phase);
        False fine-tunes every network, which is the only choice for a plain SAC model
    :param warmup: who acts during the warm-up: ``"policy"`` (the pretrained stochastic policy,
        so the warm-up data are relevant to it) or ``"random"`` (uniform actions, as SB3)
    :param critic_warmup_updates: number of first gradient steps in which only the critic
        (for RepMT/CTRL-SAC: the task heads w) learns, while the actor and the entropy
        coefficient keep their pretrained values; 0 updates everything from the start
    :param actor_loss: the actor loss during fine-tuning (RepMT/CTRL-SAC: ``"sac"`` or
        ``"awac"``, see :class:`~sb3_repmt.RepMTSAC`). None: the model class's
        ``fine_tune_defaults`` (``"awac"`` for RepMTSAC), else the model's own setting, which is
        restored afterwards.
    :param awac_temperature: the temperature of the AWAC advantage weights during fine-tuning
        (None: ``fine_tune_defaults``, 0.1 for RepMTSAC, else the model's); restored afterwards
    :param fit_heads: at the end of the warm-up, fit the critic heads in closed form on the
        warm-up transitions (:meth:`~sb3_repmt.RepMTSAC.fit_task_heads`) before the first update
        (None: ``fine_tune_defaults``; False for RepMTSAC and every other model)
    :param awac_advantage: what the AWAC advantage weights rank the replay actions by during
        fine-tuning (RepMT/CTRL-SAC: ``"q"`` or ``"target"``, see :class:`~sb3_repmt.RepMTSAC`;
        None: ``fine_tune_defaults``, else the model's own); restored afterwards
    :param n_steps: with ``n_steps > 1``, the fresh replay buffer samples n-step returns (SB3's
        ``NStepReplayBuffer``, or :class:`~sb3_repmt.common.buffers.DictNStepReplayBuffer` for
        Dict observations) during fine-tuning: the TD targets (and the ``"target"`` advantages)
        sum up to n observed rewards before the critic's value. Needs ``reset_buffer``; the
        model's buffer class is restored afterwards (the fine-tuning buffer stays in place).
        None: ``fine_tune_defaults``, else 1
    :param learning_rate: the learning rate (a number or an SB3 schedule of the fine-tuning's
        progress) of every optimizer during fine-tuning, the actor's included when the model has
        an ``actor_learning_rate`` (None: the model's own; a schedule of pretraining, such as a
        linear decay, restarts from its first value, since the step counter restarts); the
        model's are restored afterwards
    :param action_noise: exploration noise added to the policy's actions while fine-tuning
        (warm-up included), as SB3's ``action_noise``: an ``ActionNoise``, or a number, the std
        of Gaussian noise in the policy's [-1, 1] action units (clipped to [-1, 1], as SB3
        does). The replay actions then vary more than the pretrained policy's own (nearly
        deterministic) ones, which is what an advantage-weighted actor step needs to rank.
        None: the model's own ``action_noise`` (none by default); restored afterwards. On
        MultiTaskQuad it did not help: ``docs/results/state_block_150k/`` (follow-ups 3, 4)
    :param selection_episodes: with ``n > 0``, keep the better of the policy before and after
        fine-tuning: before the first step and after the last, the deterministic policy flies the
        same ``n`` episodes of the fine-tuning env (:func:`selection_return`: rounded up to whole
        rounds of the env's ``n_envs``, seeded with ``selection_seed``), and if the fine-tuned
        policy's mean return is below the one before, every network, optimizer and entropy
        coefficient goes back to its state before fine-tuning (the replay buffer of the new tasks
        is kept). The selection's env steps come out of ``total_timesteps``: training runs for
        ``total_timesteps`` minus twice the first selection's steps (the second selection's
        length may differ a little; ``model.selection_report`` gives both, the two mean returns
        and which policy was kept; they are also logged as ``finetune/selection_*``). 0: no
        selection (the default). On MultiTaskQuad it removed the rare large losses but undid
        small gains as often: ``docs/results/selection_150k/``
    :param selection_seed: seed of the selection episodes' first round
    :param selection_warmup: with a selection, the first selection's transitions (the
        deterministic policy's, on the fine-tuning tasks) also go into the replay buffer and count
        as warm-up data: training starts after ``learning_starts`` minus their number of env
        steps (at least 0), so the steps the selection costs give back as many gradient updates.
        False (the default): they are only scored
    :param trainable_phi_layers: with ``freeze``, keep phi's last ``k`` linear layers (and its
        output LayerNorm) trainable by the TD loss of the new tasks, the rest of phi and mu frozen
        (:meth:`~sb3_repmt.common.representation_sac.RepresentationSAC.freeze_representation`).
        0 (the default): all of phi frozen, the paper's downstream phase
    :param callback: callback(s) called at every step, as in ``learn()``
    :param log_interval: episodes between two logs, as in ``learn()``
    :param tb_log_name: name of the TensorBoard run (None: ``"<Algorithm>_finetune"``)
    :param progress_bar: display a progress bar
    :return: the fine-tuned model
    """
    freeze = check_bool("freeze", freeze)
    if warmup not in ("policy", "random"):
        raise ValueError(f"warmup must be 'policy' or 'random', not {warmup!r}")
    critic_warmup_updates = check_int("critic_warmup_updates", critic_warmup_updates, 0)
    defaults = getattr(model, "fine_tune_defaults", {})
    if n_steps is None:
        n_steps = int(defaults.get("n_steps", 1))
    n_steps = check_int("n_steps", n_steps, 1)
    if n_steps > 1 and not reset_buffer:
        raise ValueError(
            f"n_steps={n_steps} needs a fresh replay buffer (reset_buffer=True): the model's "
            "buffer samples one-step transitions"
        )
    if learning_starts is not None:
        learning_starts = check_int("learning_starts", learning_starts, 0)
    selection_episodes = check_int("selection_episodes", selection_episodes, 0)
    selection_seed = check_int("selection_seed", selection_seed, 0)
    selection_warmup = check_bool("selection_warmup", selection_warmup)
    if selection_warmup and not selection_episodes:
        raise ValueError(
            "selection_warmup=True stores the selection episodes as warm-up data, so it needs "
            "selection_episodes > 0"
        )
    if action_noise is not None and not isinstance(action_noise, ActionNoise):
        if isinstance(action_noise, bool) or not isinstance(action_noise, (int, float)):
            raise ValueError(
                "action_noise must be a stable_baselines3 ActionNoise or a number (the std of "
                f"Gaussian noise in [-1, 1] action units), not {action_noise!r}"
            )
        std = check_float("action_noise", action_noise, 0.0)
        action_dim = int(np.prod(model.action_space.shape))  # type: ignore[arg-type]
        action_noise = NormalActionNoise(np.zeros(action_dim), np.full(action_dim, std))
    if learning_rate is not None and not callable(learning_rate):
        learning_rate = check_float("learning_rate", learning_rate, 0.0)
    if actor_loss is None:
        actor_loss = defaults.get("actor_loss")
    if awac_temperature is None:
        awac_temperature = defaults.get("awac_temperature")
    if fit_heads is None:
        fit_heads = bool(defaults.get("fit_heads", False))
    if awac_advantage is None:
        awac_advantage = defaults.get("awac_advantage")
    representation_only = [
        name
        for name, given in (
            ("freeze", freeze),
            ("actor_loss", actor_loss),
            ("awac_temperature", awac_temperature),
            ("fit_heads", fit_heads),
            ("awac_advantage", awac_advantage),
        )
        if given and not hasattr(model, "freeze_representation")
    ]
    if representation_only and representation_only != ["freeze"]:
        raise ValueError(
            f"{type(model).__name__} has no representation critic: {representation_only} apply "
            "to RepMTSAC and CTRLSAC models only"
        )
    if awac_advantage is not None:
        from sb3_repmt.common.representation_sac import check_awac_advantage

        check_awac_advantage(awac_advantage)
    if actor_loss is not None or awac_temperature is not None:
        from sb3_repmt.common.representation_sac import check_actor_loss

        check_actor_loss(
            actor_loss or model.actor_loss,  # type: ignore[attr-defined]
            model.awac_temperature if awac_temperature is None else awac_temperature,  # type: ignore[attr-defined]
        )
    trainable_phi_layers = check_int("trainable_phi_layers", trainable_phi_layers, 0)
    if trainable_phi_layers and not freeze:
        raise ValueError(
            f"trainable_phi_layers={trainable_phi_layers} keeps some of a frozen phi trainable, "
            "so it needs freeze=True (freeze=False trains all of phi)"
        )
    if freeze:
        if not hasattr(model, "freeze_representation"):
            raise ValueError(
                f"{type(model).__name__} has no representation to freeze; use freeze=False to "
                "fine-tune all of it"
            )
        model.freeze_representation(trainable_phi_layers=trainable_phi_layers)
    if env is not None:
        vec_env = model._wrap_env(maybe_make_env(env, model.verbose), model.verbose)  # type: ignore[arg-type]
        if reset_buffer:
            model.n_envs = vec_env.num_envs  # a new buffer may have another number of envs
        model.set_env(vec_env)
    saved_buffer = (model.replay_buffer_class, model.replay_buffer_kwargs)
    if n_steps > 1:
        from sb3_repmt.common.buffers import n_step_buffer_class

        assert model.replay_buffer_class is not None
        model.replay_buffer_class = n_step_buffer_class(model.replay_buffer_class)
        model.replay_buffer_kwargs = {
            **model.replay_buffer_kwargs,
            "n_steps": n_steps,
            "gamma": model.gamma,
        }
    try:
        if reset_buffer:
            reset_replay_buffer(model)
    finally:
        model.replay_buffer_class, model.replay_buffer_kwargs = saved_buffer

    saved_learning_starts = model.learning_starts
    saved_action_noise = model.action_noise
    if action_noise is not None:
        model.action_noise = action_noise
    if learning_starts is not None:
        model.learning_starts = learning_starts
    saved_learning_rate = model.learning_rate
    saved_actor_learning_rate = getattr(model, "actor_learning_rate", None)
    if learning_rate is not None:
        model.learning_rate = learning_rate
        model._setup_lr_schedule()
        if saved_actor_learning_rate is not None:  # one lr for every network while fine-tuning
            model.actor_learning_rate = None  # type: ignore[attr-defined]
    algorithm = type(model)
    saved_actor_loss = getattr(model, "actor_loss", None)
    saved_awac_temperature = getattr(model, "awac_temperature", None)
    saved_awac_advantage = getattr(model, "awac_advantage", "q")
    if awac_advantage is not None:
        model.awac_advantage = awac_advantage  # type: ignore[attr-defined]
    if actor_loss is not None:
        model.actor_loss = actor_loss  # type: ignore[attr-defined]
    if awac_temperature is not None:
        model.awac_temperature = float(awac_temperature)  # type: ignore[attr-defined]
    if warmup == "policy" or critic_warmup_updates > 0 or fit_heads:
        model.__class__ = _fine_tuning_class(
            algorithm, warmup == "policy", model._n_updates + critic_warmup_updates, fit_heads
        )
    try:
        training_steps = total_timesteps
        if selection_episodes:
            before = selection_return(
                model, selection_episodes, selection_seed, store=selection_warmup
            )
            snapshot = _snapshot(model)
            training_steps = total_timesteps - 2 * before["env_steps"]
            if selection_warmup:
                model.learning_starts = max(0, model.learning_starts - before["env_steps"])
            if training_steps <= model.learning_starts:
                raise ValueError(
                    f"selection_episodes={selection_episodes} costs {before['env_steps']} env "
                    f"steps per selection, which leaves {training_steps} of total_timesteps="
                    f"{total_timesteps} for training, not more than its {model.learning_starts} "
                    "warm-up steps; give fewer selection episodes or a larger budget"
                )
        model.learn(
            total_timesteps=training_steps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name or f"{algorithm.__name__}_finetune",
            reset_num_timesteps=True,
            progress_bar=progress_bar,
        )
        if selection_episodes:
            after = selection_return(model, selection_episodes, selection_seed)
            kept = after["mean_return"] >= before["mean_return"]
            if not kept:
                _restore(model, snapshot)
            model.selection_report = {  # type: ignore[attr-defined]
                "before": before,
                "after": after,
                "kept_fine_tuned": kept,
                "training_steps": training_steps,
                "warmup_steps_stored": before["env_steps"] if selection_warmup else 0,
                "env_steps": training_steps + before["env_steps"] + after["env_steps"],
            }
            model.logger.record("finetune/selection_before", before["mean_return"])
            model.logger.record("finetune/selection_after", after["mean_return"])
            model.logger.record("finetune/selection_kept_fine_tuned", int(kept))
            model.logger.dump(model.num_timesteps)
        return model
    finally:
        model.learning_starts = saved_learning_starts
        model.action_noise = saved_action_noise
        if learning_rate is not None:
            model.learning_rate = saved_learning_rate
            model._setup_lr_schedule()
            if saved_actor_learning_rate is not None:
                model.actor_learning_rate = saved_actor_learning_rate  # type: ignore[attr-defined]
        if actor_loss is not None:
            model.actor_loss = saved_actor_loss  # type: ignore[attr-defined]
        if awac_temperature is not None:
            model.awac_temperature = saved_awac_temperature  # type: ignore[attr-defined]
        if awac_advantage is not None:
            model.awac_advantage = saved_awac_advantage  # type: ignore[attr-defined]
        model.__class__ = algorithm
