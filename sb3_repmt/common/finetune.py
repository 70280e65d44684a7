"""Fine-tuning with fresh warm-up data, for RepMT-SAC, CTRL-SAC and plain SB3 off-policy models.

After ``Model.load(path, env=new_env)`` the replay buffer is empty (it is not in the zip) while
``num_timesteps`` is already past ``learning_starts``, so ``learn(reset_num_timesteps=False)``
would train on the first few transitions of the new tasks. :func:`fine_tune` restarts the step
counter, gives the model a fresh buffer and a warm-up in which the pretrained policy acts, and
applies a fine-tuning recipe (:mod:`sb3_repmt.common.recipes`): for the representation
algorithms, whether phi and mu are frozen and how the actor learns
(``RepresentationSAC.apply_recipe``).

The warm-up is a ``learn()`` call of its own in SB3's collect-only mode (``gradient_steps=0``)
with ``learning_starts=0``, so that SB3 takes the policy's actions instead of uniform ones; the
training is a second ``learn()`` call that goes on from there. Both are plain SB3 calls on the
model as it is: its class and its update rule are never swapped.
"""

from __future__ import annotations

from typing import TypeVar

from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.utils import check_for_correct_spaces
from stable_baselines3.her.her_replay_buffer import HerReplayBuffer

from sb3_repmt.common.recipes import DEFAULT_RECIPE, Recipe, get_recipe
from sb3_repmt.common.utils import check_int

ModelT = TypeVar("ModelT", bound=OffPolicyAlgorithm)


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


def model_recipe(
    model: OffPolicyAlgorithm | type[OffPolicyAlgorithm], recipe: str | None = None
) -> Recipe:
    """The recipe ``recipe`` (None: the model class's ``default_recipe``, else ``trained_sac``),
    checked against the model (or its class).

    :raises ValueError: for an unknown name, or a recipe that needs a representation (a frozen
        phi, the AWAC actor step) for a model without one (SB3's SAC, TQC, CrossQ).
    """
    if recipe is None:
        recipe = getattr(model, "default_recipe", DEFAULT_RECIPE)
    chosen = get_recipe(recipe)  # type: ignore[arg-type]
    if chosen.needs_representation and not hasattr(model, "freeze_representation"):
        name = model.__name__ if isinstance(model, type) else type(model).__name__
        raise ValueError(
            f"fine-tuning recipe {chosen.name!r} needs a representation ({chosen.summary}), "
            f"which RepMTSAC and CTRLSAC models have; {name} has no representation: use "
            "'trained_sac'"
        )
    return chosen


def fine_tune(
    model: ModelT,
    env: GymEnv | str | None,
    total_timesteps: int,
    recipe: str | None = None,
    learning_starts: int | None = None,
    callback: MaybeCallback = None,
    log_interval: int = 4,
    tb_log_name: str | None = None,
    progress_bar: bool = False,
) -> ModelT:
    """Adapt ``model`` in place to new tasks for ``total_timesteps`` env steps, with fresh
    warm-up data.

    The step counter restarts at 0 and the replay buffer starts empty (so the updates see only
    transitions of the new tasks, and the number of envs may change); for the first
    ``learning_starts`` steps the pretrained policy acts and nothing is updated (rounded up to
    whole rollouts when ``train_freq`` does not divide them); then training goes on as in
    ``learn()``. ``learning_starts`` is restored afterwards. The recipe is applied to a
    RepMT-SAC or CTRL-SAC model first and stays applied (``model.apply_recipe``: frozen or
    trained phi and mu, the actor's step, ``model.recipe``).

    :param model: an SB3 off-policy model (RepMTSAC, CTRLSAC, SAC, TQC, CrossQ, ...)
    :param env: the environment of the new tasks (an instance or a registered id);
        None keeps the current one
    :param total_timesteps: number of environment steps of fine-tuning, warm-up included
    :param recipe: the fine-tuning recipe, a name of :data:`sb3_repmt.common.recipes.RECIPES`:
        ``"frozen_awac"`` (phi and mu frozen, the AWAC actor step: RepMT-SAC's default),
        ``"trained_awac"`` (phi and mu trained too), ``"frozen_sac"`` (CTRL-SAC's default) or
        ``"trained_sac"`` (everything trained by SAC's losses: the default of SB3's models).
        None: the model class's ``default_recipe``
    :param learning_starts: steps collected before the first update (None: the model's)
    :param callback: callback(s) called at every step, as in ``learn()`` (of both calls: the
        warm-up's and the training's)
    :param log_interval: episodes between two logs, as in ``learn()``
    :param tb_log_name: name of the TensorBoard run (None: ``"<Algorithm>_finetune"``)
    :param progress_bar: display a progress bar
    :return: the fine-tuned model
    :raises ValueError: for an unknown recipe, one the model cannot use, or a negative
        ``learning_starts``
    """
    chosen = model_recipe(model, recipe)
    total_timesteps = check_int("total_timesteps", total_timesteps, 1)
    if learning_starts is not None:
        learning_starts = check_int("learning_starts", learning_starts, 0)
    vec_env = None
    if env is not None:  # made and checked before the model changes at all
        vec_env = model._wrap_env(maybe_make_env(env, model.verbose), model.verbose)  # type: ignore[arg-type]
        check_for_correct_spaces(vec_env, model.observation_space, model.action_space)
    if hasattr(model, "apply_recipe"):
        model.apply_recipe(chosen)
    if vec_env is not None:
        model.n_envs = vec_env.num_envs  # the new buffer may have another number of envs
        model.set_env(vec_env)
    reset_replay_buffer(model)
    saved_learning_starts, gradient_steps = model.learning_starts, model.gradient_steps
    warmup = saved_learning_starts if learning_starts is None else learning_starts
    name = tb_log_name or f"{type(model).__name__}_finetune"
    learn = {"callback": callback, "log_interval": log_interval, "tb_log_name": name}
    try:
        model.num_timesteps = 0
        if warmup > 0:  # the pretrained policy collects, nothing learns
            model.learning_starts, model.gradient_steps = 0, 0
            model.learn(
                min(warmup, total_timesteps), reset_num_timesteps=True, progress_bar=False, **learn
            )
            model.gradient_steps = gradient_steps
        model.learning_starts = warmup
        if model.num_timesteps < total_timesteps:
            model.learn(
                total_timesteps - model.num_timesteps,
                reset_num_timesteps=warmup == 0,
                progress_bar=progress_bar,
                **learn,
            )
        return model
    finally:
        model.learning_starts, model.gradient_steps = saved_learning_starts, gradient_steps
