"""Fine-tuning recipes: how each method adapts to new tasks, one named entry per recipe.

A recipe says which networks learn on the new tasks and how the actor is updated. Every
fine-tuning (:func:`sb3_repmt.fine_tune`, ``sb3-repmt finetune --recipe``, the fine-tuning yaml's
``recipe:`` key and the protocol) is chosen by one of these names:

============== =================== ================================= ===========================
recipe         phi and mu          actor update                      shipped for
============== =================== ================================= ===========================
frozen_awac    frozen              AWAC, temperature 0.1, advantage  RepMT-SAC
                                   from the TD target
trained_awac   trained (TD and     the same                          (RepMT-SAC's alternative)
               contrastive loss)
frozen_sac     frozen              SAC's reparametrised step         CTRL-SAC
trained_sac    trained, or no      SAC's reparametrised step         SAC, TQC, CrossQ
               representation
============== =================== ================================= ===========================

In every recipe the fine-tuning starts from an empty replay buffer, the pretrained policy acts
during the warm-up, and the task heads w (or a plain SAC's critics) and the actor learn.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch as th

#: Largest advantage weight of the AWAC actor loss (as in AWAC and IQL: keeps one lucky
#: transition from dominating the batch).
AWAC_MAX_WEIGHT = 100.0


@dataclass(frozen=True)
class Recipe:
    """One way to fine-tune.

    :param name: the recipe's name (a key of :data:`RECIPES`)
    :param freeze: freeze phi and mu (the paper's downstream phase, Algorithm 2); only models
        with a representation (RepMT-SAC, CTRL-SAC) can be frozen
    :param awac_temperature: None: the actor takes SAC's reparametrised step on
        ``alpha log pi - min_i Q_i``. A number: the actor learns by advantage-weighted regression
        on the replay actions, ``-exp(A / temperature) log pi(a | s)`` with
        ``A = y(s, a) - min_i Q_i(s, a_pi)``, ``y`` the replay sample's TD target (observed reward,
        then the target critics' soft value), weights clipped at :data:`AWAC_MAX_WEIGHT`; it never
        follows dQ/da off the data. Only for RepMT-SAC and CTRL-SAC
    :param summary: one line for the help texts
    """

    name: str
    freeze: bool
    awac_temperature: float | None
    summary: str

    @property
    def needs_representation(self) -> bool:
        """Whether only RepMT-SAC and CTRL-SAC models can use it."""
        return self.freeze or self.awac_temperature is not None

    def to_json(self) -> dict[str, Any]:
        """The recipe as plain JSON data (what a model file records)."""
        return asdict(self)


#: Every recipe by name (also ``sb3_repmt.RECIPES``): ``frozen_awac``, ``trained_awac``,
#: ``frozen_sac``, ``trained_sac``.
RECIPES: dict[str, Recipe] = {
    recipe.name: recipe
    for recipe in (
        Recipe(
            "frozen_awac",
            freeze=True,
            awac_temperature=0.1,
            summary="phi and mu frozen, AWAC actor (RepMT-SAC's default)",
        ),
        Recipe(
            "trained_awac",
            freeze=False,
            awac_temperature=0.1,
            summary="phi and mu trained too, AWAC actor",
        ),
        Recipe(
            "frozen_sac",
            freeze=True,
            awac_temperature=None,
            summary="phi and mu frozen, SAC actor step (CTRL-SAC's default)",
        ),
        Recipe(
            "trained_sac",
            freeze=False,
            awac_temperature=None,
            summary="everything trained, SAC actor step (SAC's, TQC's and CrossQ's default)",
        ),
    )
}
#: The recipe of a model class without a ``default_recipe`` of its own (SB3's SAC, TQC, CrossQ).
DEFAULT_RECIPE = "trained_sac"


def get_recipe(name: str) -> Recipe:
    """The recipe called ``name``.

    :raises ValueError: for an unknown name (the message lists the accepted ones).
    """
    try:
        return RECIPES[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown fine-tuning recipe {name!r}; accepted: {list(RECIPES)}"
        ) from None


def awac_weights(advantage: th.Tensor, temperature: float) -> th.Tensor:
    """AWAC's weights of the replay actions: ``exp(advantage / temperature)``, clipped at
    :data:`AWAC_MAX_WEIGHT`, without gradient (the actor loss is ``-mean(weights * log pi)``)."""
    with th.no_grad():
        return th.exp(advantage / temperature).clamp(max=AWAC_MAX_WEIGHT)
