"""CTRL-SAC: SAC with a critic linear in contrastively learned features, without task structure."""

from typing import ClassVar

from stable_baselines3.common.policies import BasePolicy

from sb3_repmt.common.representation_sac import PARAMETERS_DOC, RepresentationSAC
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
    """

    __doc__ = (__doc__ or "") + PARAMETERS_DOC.format(
        policy="CTRLPolicy",
        algo="CTRLSAC",
        task_keys_doc=", ``independent_phi``",
    )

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
