"""RepMT-SAC: representation-based multi-task SAC."""

from typing import Any, ClassVar

import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.common.vec_env import VecFrameStack

from sb3_repmt.common.representation_sac import RepresentationSAC
from sb3_repmt.repmt_sac.policies import RepMTCritic, RepMTPolicy


class RepMTSAC(RepresentationSAC):
    """
    RepMT-SAC (Representation-based Multi-Task SAC).

    Paper: "Learning to Adapt: Representation-Based Reinforcement Learning for Multi-Task Skill
    Transfer", Naveen, Ma, Balim and Li. SAC whose twin critics are
    ``Q_i(s, a; tau) = <phi_i(s, a), w_i(tau)> (+ b_i(tau))``: a task-invariant feature map of the
    state and action (one phi_i per critic, batched as one ensemble, by default; one phi shared by
    both critics, as the paper writes it, with ``policy_kwargs=dict(independent_phi=False)``),
    and per-critic task heads w_i of the task descriptor.
    phi and mu(s') are learned by the contrastive loss of CTRL (Zhang et al., 2022) and phi also by
    the TD loss; w by the TD loss; the actor is SAC's, over the whole observation.
    Downstream (Algorithm 2): :meth:`freeze_representation` then train w and the actor on the new
    tasks, e.g. with :meth:`fine_tune`.

    The shipped settings of MultiTaskQuad-v0 (those of the published results) are one call:
    ``RepMTSAC.from_hyperparams(seed=0)``.

    The observation must be a ``spaces.Dict``: ``policy_kwargs=dict(task_keys=...)`` names the
    keys of the task descriptor (seen by w; None, the default: the key ``"task"``), and
    ``state_keys`` those of the state (seen by phi and mu; None, the default: every key that is
    not a task key). A Box observation space raises a ``ValueError`` that names the wrappers of
    :mod:`sb3_repmt.wrappers`, which give an env this layout. The model writes the resolved
    keys into its ``policy_kwargs``, so that its saved file names them.

    :param policy: the policy (an alias such as ``"RepMTPolicy"``, or a class). When ``env`` is not
        given, an environment (a registered id or an instance) is accepted here instead and the
        default policy is used: ``RepMTSAC("MultiTaskQuad-v0")``. For the shipped settings of
        MultiTaskQuad-v0 (the yaml's), use :meth:`from_hyperparams`.
    :param env: the environment to learn from (if registered in Gym, can be str)
    :param learning_rate: learning rate for Adam, the same for every network (actor, w, phi, mu,
        the entropy coefficient); it can be a function of the current progress remaining (from 1
        to 0)
    :param buffer_size: size of the replay buffer
    :param learning_starts: how many steps of the model to collect transitions for before learning
        starts
    :param batch_size: minibatch size of each gradient step; also the number B of candidates in the
        contrastive loss (B - 1 negatives per positive)
    :param tau: the soft update coefficient ("Polyak update", between 0 and 1) of the target critic
        (phi and w)
    :param gamma: the discount factor
    :param train_freq: update the model every ``train_freq`` steps. Alternatively pass a tuple of
        frequency and unit like ``(5, "step")`` or ``(2, "episode")``.
    :param gradient_steps: how many gradient steps to do after each rollout (see ``train_freq``);
        ``-1`` means as many gradient steps as steps done in the environment during the rollout,
        ``0`` collects without training (as in SB3)
    :param action_noise: the action noise type (None by default)
    :param replay_buffer_class: replay buffer class to use (None: ``DictReplayBuffer`` for Dict
        observations, ``ReplayBuffer`` otherwise)
    :param replay_buffer_kwargs: keyword arguments to pass to the replay buffer on creation
    :param optimize_memory_usage: enable a memory efficient variant of the replay buffer
        (not available with Dict observations)
    :param n_steps: n-step returns in the TD targets (SB3's n-step replay buffer; 1: one-step)
    :param ent_coef: entropy regularization coefficient alpha; ``"auto"`` learns it
        (``"auto_0.1"`` starts it at 0.1)
    :param target_update_interval: update the target network every ``target_update_interval``
        gradient steps
    :param target_entropy: target entropy when learning ``ent_coef`` (``"auto"``: -dim(A))
    :param use_sde: whether to use generalized State Dependent Exploration (gSDE)
    :param sde_sample_freq: sample a new noise matrix every n steps when using gSDE
        (-1: only at the beginning of the rollout)
    :param use_sde_at_warmup: whether to use gSDE instead of uniform sampling during the warm up
        phase (before learning starts)
    :param stats_window_size: window size for the rollout logging (number of episodes averaged)
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments of the policy on creation, e.g. ``net_arch``,
        ``feature_dim``, ``state_keys``, ``task_keys``, ``independent_phi``; see
        :class:`RepMTPolicy`
    :param verbose: verbosity level: 0 for no output, 1 for info messages, 2 for debug messages
    :param seed: seed for the pseudo random generators
    :param device: device (cpu, cuda, ...) on which the code should be run; ``"auto"`` uses the GPU
        if possible
    :param feature_coef: weight of the contrastive feature loss in phi's loss
        ``td_loss + feature_coef * feature_loss`` (mu's gradient is scaled by it too)
    :param feature_steps: contrastive updates of (phi, mu) per gradient step, on the same batch;
        the last one shares phi's forward pass with the TD loss, the others come before it.
        0 turns the feature loss off (phi then learns from the TD loss alone)
    :param contrastive_members: with one phi per critic (``independent_phi``), which phis the
        contrastive loss fits at each gradient step: ``"one"`` (one phi per step, in turn; the
        same expected gradient per phi as ``"all"``, at 1/n of the cost of the B x B logits) or
        ``"all"`` (the mean of every phi's loss, every step); no effect with a shared phi
    :param _init_setup_model: whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "RepMTPolicy": RepMTPolicy,
        "MultiInputPolicy": RepMTPolicy,
    }
    default_policy: ClassVar[str] = "RepMTPolicy"
    # RepMTPolicy's observation keys by default in 1.0.0 (those of MultiTaskQuad-v0): a file it
    # saved holds no keys in policy_kwargs when its user gave none. Later versions default to the
    # task key "task" and every other key as the state, and save the resolved keys.
    legacy_policy_kwargs: ClassVar[dict[str, Any]] = {
        "state_keys": ("state", "reference"),
        "task_keys": ("task",),
    }
    # phi and mu frozen, the AWAC actor step: chosen on validation OOD tasks
    # (docs/results/indep_phi_150k/, docs/results/advantage_probe/).
    default_recipe: ClassVar[str] = "frozen_awac"
    algo_name: ClassVar[str] = "repmt_sac"
    policy: RepMTPolicy
    critic: RepMTCritic
    critic_target: RepMTCritic

    def _setup_model(self) -> None:
        super()._setup_model()
        self._refuse_stacked_task(self.env)

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """SB3's ``set_env``, after refusing a ``VecFrameStack`` env (see :meth:`_setup_model`)."""
        self._refuse_stacked_task(env)
        super().set_env(env, force_reset)

    def _refuse_stacked_task(self, env: Any) -> None:
        """Refuse, in one line, an env wrapped in SB3's ``VecFrameStack``: it stacks every key of
        a Dict observation, the task keys too, and pads the stack with zeros at each episode's
        start, so the task would change within the first steps of every episode."""
        layer = env
        while layer is not None:
            if isinstance(layer, VecFrameStack):
                keys = ", ".join(repr(key) for key in self.policy.task_keys)
                raise ValueError(
                    f"RepMTSAC: the env is wrapped in VecFrameStack, which stacks every "
                    f"observation key, the task key(s) {keys} too, padded with zeros at each "
                    "episode's start, so the task would change within every episode; stack "
                    "inside the env instead, with gymnasium.wrappers.FrameStackObservation "
                    "(its default padding repeats the reset observation, so the task stays "
                    "fixed), or stack the state keys only in a wrapper of your own"
                )
            layer = getattr(layer, "venv", None)

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """SAC's, after checking that no env's task changed within its episode (the heads
        w(tau) stand for one task per episode)."""
        if self._vec_normalize_env is not None:  # compare what the env gave, not normalised
            last, new = self._last_original_obs, self._vec_normalize_env.get_original_obs()
        else:
            last, new = self._last_obs, new_obs
        if isinstance(last, dict) and isinstance(new, dict):
            for key in self.policy.task_keys:
                for i in np.flatnonzero(~np.asarray(dones, dtype=bool)):
                    if not np.array_equal(last[key][i], new[key][i]):
                        raise ValueError(
                            f"RepMTSAC: the task key {key!r} of env {i} changed within an "
                            f"episode (from {np.asarray(last[key][i]).tolist()} to "
                            f"{np.asarray(new[key][i]).tolist()} at step {self.num_timesteps}); "
                            "the task must stay fixed for an episode: put what changes within "
                            "an episode in the state keys (policy_kwargs['state_keys'])"
                        )
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
