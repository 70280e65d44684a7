"""Model files saved by sb3-repmt 0.1 and 1.0.0: the options 1.0 removed, the observation keys
older files do not hold, and what loading does with them.

A 0.1 model file holds every constructor attribute of its model and the ``policy_kwargs`` it
was built with. An option that 1.0 removed is dropped when it holds the value 0.1 used by
default (the model is then the same as a 1.0 model); any other value stops the load with one
line that names the option, since 1.0 cannot compute what that model computed.

RepMT-SAC's policy had default observation keys (those of MultiTaskQuad-v0) up to 1.0.0; a file
saved without them in its ``policy_kwargs`` loads with those keys
(:data:`LEGACY_REPMT_POLICY_KEYS`).
"""

from __future__ import annotations

from typing import Any

# The last commit of the 0.1 series, which still has every removed option.
LAST_COMMIT_WITH_REMOVED_OPTIONS = "a271630"

# Model attributes 0.1 saved, with the value that 1.0 computes.
REMOVED_ATTRIBUTES: dict[str, Any] = {
    "td_updates_phi": True,
    "contrastive_temperature": 1.0,
    "temperature": 1.0,  # the older name of contrastive_temperature
    "q_target_bounds": None,
    "max_grad_norm": None,
    "policy_delay": 1,
    "feature_interval": 1,
    "actor_learning_rate": None,
    "_trainable_phi_layers": 0,
}
# Saved caches, not options: dropped whatever they hold.
DROPPED_ATTRIBUTES = ("_reward_bounds",)
# policy_kwargs keys of RepMTPolicy and CTRLPolicy that 0.1 accepted, with their 0.1 defaults.
REMOVED_POLICY_OPTIONS: dict[str, Any] = {
    "mu_arch": None,
    "w_arch": None,
    "task_bias": True,
    "shared_phi_layers": 0,
    "phi_hidden_layer_norm": False,
    "state_block_dim": 0,
    "unique_task_heads": True,
    "actor_keys": None,
}
# Meaningful only with a removed option at another value than its default.
IGNORED_POLICY_OPTIONS = ("state_block_keys", "state_block_task_keys")
# RepMTPolicy's observation keys by default in 0.1 and 1.0.0, the keys of MultiTaskQuad-v0:
# files saved by those versions hold no keys in policy_kwargs when the user gave none. Later
# versions default to the task key "task" and every other key as the state (sorted), and save
# the resolved keys in every file.
LEGACY_REPMT_POLICY_KEYS: dict[str, Any] = {
    "state_keys": ("state", "reference"),
    "task_keys": ("task",),
}


def removed_option_error(where: str, name: str, value: Any, default: Any) -> ValueError:
    """The one-line error for a removed option set to ``value`` (1.0 computes ``default``)."""
    return ValueError(
        f"{where}: {name}={value!r} is an option that sb3-repmt 1.0 removed (1.0 computes "
        f"{name}={default!r}); use sb3-repmt 0.1 (commit {LAST_COMMIT_WITH_REMOVED_OPTIONS}) "
        "for a model that needs it"
    )


def drop_removed_attributes(attributes: dict[str, Any], where: str) -> None:
    """Remove from ``attributes`` (a model's ``__dict__``) the removed options at their 0.1
    defaults, and turn 0.1's ``actor_loss`` into 1.0's ``awac_temperature``.

    :raises ValueError: for a removed option at another value (one line naming it).
    """
    if "actor_loss" in attributes:  # 0.1: actor_loss, awac_temperature, awac_advantage
        actor_loss = attributes.pop("actor_loss")
        attributes.pop("awac_advantage", None)
        if actor_loss != "sac":
            raise removed_option_error(where, "actor_loss", actor_loss, "sac")
        attributes["awac_temperature"] = None
    for name, default in REMOVED_ATTRIBUTES.items():
        if name in attributes:
            value = attributes.pop(name)
            if value != default:
                raise removed_option_error(where, name, value, default)
    for name in DROPPED_ATTRIBUTES:
        attributes.pop(name, None)


def drop_removed_policy_options(policy_kwargs: dict[str, Any], where: str) -> dict[str, Any]:
    """``policy_kwargs`` without the removed options at their 0.1 defaults.

    :raises ValueError: for a removed option at another value (one line naming it).
    """
    kept = dict(policy_kwargs)
    for name, default in REMOVED_POLICY_OPTIONS.items():
        if name in kept:
            value = kept.pop(name)
            if value != default:
                raise removed_option_error(where, f"policy_kwargs[{name!r}]", value, default)
    for name in IGNORED_POLICY_OPTIONS:
        kept.pop(name, None)
    return kept


def refuse_removed_policy_options(policy_kwargs: dict[str, Any] | None, where: str) -> None:
    """A new model: refuse every removed policy option, whatever its value.

    :raises ValueError: naming the first removed option found in ``policy_kwargs``.
    """
    for name in (*REMOVED_POLICY_OPTIONS, *IGNORED_POLICY_OPTIONS):
        if policy_kwargs and name in policy_kwargs:
            raise ValueError(
                f"{where}: policy_kwargs[{name!r}] is an option that sb3-repmt 1.0 removed; "
                f"use sb3-repmt 0.1 (commit {LAST_COMMIT_WITH_REMOVED_OPTIONS}) for a model "
                "that needs it"
            )


def fill_legacy_policy_kwargs(
    policy_kwargs: dict[str, Any], legacy: dict[str, Any]
) -> dict[str, Any]:
    """The ``policy_kwargs`` of a loaded file, with the options ``legacy`` it lacks at the values
    the version that saved it used by default (the file's own values are kept)."""
    return {**legacy, **policy_kwargs}
