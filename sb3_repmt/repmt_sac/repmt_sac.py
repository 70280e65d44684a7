"""RepMT-SAC: representation-based multi-task SAC."""

from typing import Any, ClassVar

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
        example_kwargs=', policy_kwargs=dict(task_keys=("task",))',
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
