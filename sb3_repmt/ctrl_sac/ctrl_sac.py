"""CTRL-SAC: SAC with a critic linear in contrastively learned features, without task structure."""

from typing import ClassVar

from stable_baselines3.common.policies import BasePolicy

from sb3_repmt.common.representation_sac import RepresentationSAC
from sb3_repmt.ctrl_sac.policies import CTRLCritic, CTRLPolicy


class CTRLSAC(RepresentationSAC):
    """
    CTRL-SAC: the ablation of RepMT-SAC without the task decomposition.

    Paper: "Making Linear MDPs Practical via Contrastive Representation Learning", Zhang, Ren,
    Yang, Schuurmans, Dai and Dai (ICML 2022), as the baseline of RepMT-SAC's paper. The critics
    are ``Q_i(x, a) = <phi(x, a), w_i> + b_i`` with x the whole observation (state, task and
    reference, all keys flattened): the heads are task-agnostic linear maps of phi. phi and mu are
    learned by the same contrastive loss as in RepMT-SAC; mu sees the whole next observation x',
    since without a task decomposition the augmented state x is CTRL's MDP state.
    Hyperparameters mean the same as in :class:`~sb3_repmt.RepMTSAC`.
    Dict and Box observations are both accepted: an env with a plain Box observation needs no
    wrapper (``CTRLSAC("Pendulum-v1")``), and ``policy_kwargs=dict(state_keys=...)`` may
    restrict phi and mu to some keys of a Dict observation (None, the default: all of them).
    The shipped settings of MultiTaskQuad-v0 are one call: ``CTRLSAC.from_hyperparams(seed=0)``.

    :param policy: the policy (an alias such as ``"CTRLPolicy"``, or a class). When ``env`` is not
        given, an environment (a registered id or an instance) is accepted here instead and the
        default policy is used: ``CTRLSAC("MultiTaskQuad-v0")``. For the shipped settings of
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
        ``feature_dim``, ``state_keys``, ``independent_phi``; see :class:`CTRLPolicy`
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
        "CTRLPolicy": CTRLPolicy,
        "MultiInputPolicy": CTRLPolicy,
        "MlpPolicy": CTRLPolicy,
    }
    default_policy: ClassVar[str] = "CTRLPolicy"
    # phi and mu frozen, SAC's actor step.
    default_recipe: ClassVar[str] = "frozen_sac"
    algo_name: ClassVar[str] = "ctrl_sac"
    policy: CTRLPolicy
    critic: CTRLCritic
    critic_target: CTRLCritic
