"""RepMT-SAC: representation-based multi-task SAC."""

from typing import Any, ClassVar

import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BasePolicy

from sb3_repmt.common.compat import LEGACY_REPMT_POLICY_KEYS
from sb3_repmt.common.representation_sac import PARAMETERS_DOC, RepresentationSAC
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
    """

    __doc__ = (__doc__ or "") + PARAMETERS_DOC.format(
        policy="RepMTPolicy",
        algo="RepMTSAC",
        task_keys_doc=", ``task_keys``, ``independent_phi``",
    )

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "RepMTPolicy": RepMTPolicy,
        "MultiInputPolicy": RepMTPolicy,
    }
    default_policy: ClassVar[str] = "RepMTPolicy"
    legacy_policy_kwargs: ClassVar[dict[str, Any]] = LEGACY_REPMT_POLICY_KEYS
    # phi and mu frozen, the AWAC actor step: chosen on validation OOD tasks
    # (docs/results/indep_phi_150k/, docs/results/advantage_probe/).
    default_recipe: ClassVar[str] = "frozen_awac"
    algo_name: ClassVar[str] = "repmt_sac"
    policy: RepMTPolicy
    critic: RepMTCritic
    critic_target: RepMTCritic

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
