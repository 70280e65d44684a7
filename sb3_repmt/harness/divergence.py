"""Stopping a training whose parameters or losses became NaN or infinite.

An off-policy learner whose learning rate is too large (or whose rewards are huge, or that met a
bad observation) can blow up: one gradient step makes a weight infinite, the next makes every
weight NaN, and from then on the model acts and learns nonsense without any error. Its
evaluations then score a NaN policy and its checkpoints save it. :class:`FiniteCheck` is an SB3
callback that stops such a training with :class:`TrainingDiverged`: after every ``train()`` call
(at the start of each rollout, before the new parameters act) and at the end of ``learn()``
(before the caller saves the model), it checks every parameter of the policy, the entropy
coefficient's, and the losses the logger recorded since its last dump. So a training is
stopped at most one ``train()`` call (``gradient_steps`` updates) after the first non-finite
value, and never costs a check inside a gradient step.

A NaN often makes ``train()`` itself raise first (torch's distributions refuse a NaN mean, in the
gradient step after the one that made it): :meth:`FiniteCheck.guard` turns an error raised while
the model is not finite into the same :class:`TrainingDiverged`, the error kept as its cause::

    check = FiniteCheck("sac seed 0, pretraining")
    with check.guard():
        model.learn(100_000, callback=check)
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch as th
from stable_baselines3.common.callbacks import BaseCallback

__all__ = ["FiniteCheck", "TrainingDiverged", "non_finite"]


class TrainingDiverged(RuntimeError):
    """A training's parameters or losses became NaN or infinite; ``step`` is the env step at
    which it was seen (the model's ``num_timesteps``)."""

    def __init__(self, message: str, step: int) -> None:
        super().__init__(message)
        self.step = step

    def __reduce__(self) -> tuple[Any, ...]:
        return type(self), (str(self), self.step)


def _tensors(model: Any) -> list[tuple[str, th.Tensor]]:
    """The trained tensors of ``model``: its policy's parameters, and the entropy
    coefficient's log when it is learned (SAC, TQC: not a parameter of the policy)."""
    tensors = [(name, p) for name, p in model.policy.named_parameters()]
    log_ent_coef = getattr(model, "log_ent_coef", None)
    if isinstance(log_ent_coef, th.Tensor):
        tensors.append(("log_ent_coef", log_ent_coef))
    return tensors


def non_finite(model: Any) -> str | None:
    """What is NaN or infinite in ``model`` (an SB3 algorithm), or None when nothing is: the
    first such parameter by name, else the first logged training value (``train/...``) with its
    value."""
    with th.no_grad():
        tensors = _tensors(model)
        # One fused norm per tensor is the fast test (a NaN or an inf makes its norm so); only
        # when a norm is not finite are the tensors looked at one by one (a norm can overflow).
        norms = th._foreach_norm([t.detach() for _, t in tensors]) if tensors else []
        if norms and not bool(th.isfinite(th.stack(norms)).all()):
            for name, tensor in tensors:
                if not bool(th.isfinite(tensor).all()):
                    return f"the parameter {name}"
    logged = getattr(getattr(model, "logger", None), "name_to_value", {}) or {}
    for key, value in logged.items():
        if key.startswith("train/") and isinstance(value, float | int) and not math.isfinite(value):
            return f"the logged {key} ({value})"
    return None


class FiniteCheck(BaseCallback):
    """Raise :class:`TrainingDiverged` when the model's parameters or logged losses are not
    finite (see the module's documentation for when it checks).

    :param where: what trains, put before the message (``"sac seed 0, pretraining"``).
    :param every: check at most once per ``every`` env steps (1: after every ``train()``
        call); larger values bound the cost of very frequent small updates, and the training
        is then stopped within ``every`` env steps' updates of the first non-finite value. The
        check at the end of ``learn()`` is always made.
    """

    def __init__(self, where: str = "", every: int = 1) -> None:
        super().__init__()
        self.where = where
        self.every = max(int(every), 1)
        self.checked_at = -1

    def check(self) -> None:
        """Raise :class:`TrainingDiverged` if something is NaN or infinite now."""
        self.checked_at = self.model.num_timesteps
        bad = non_finite(self.model)
        if bad is not None:
            raise self._diverged(bad)

    def _diverged(self, bad: str, cause: str = "") -> TrainingDiverged:
        step = int(self.model.num_timesteps)
        prefix = f"{self.where}, " if self.where else ""
        return TrainingDiverged(
            f"{prefix}step {step}: {bad} is NaN or infinite{cause}: the training diverged (a "
            "learning rate or a reward scale too large?) and was stopped",
            step,
        )

    @contextmanager
    def guard(self) -> Iterator[None]:
        """Around ``learn(callback=this)``: an error raised while the model is NaN or infinite
        (after this callback got the model) becomes :class:`TrainingDiverged`; other errors
        pass unchanged."""
        try:
            yield
        except TrainingDiverged:
            raise
        except Exception as error:
            model = getattr(self, "model", None)
            bad = None if model is None else non_finite(model)
            if bad is None:
                raise
            first = (str(error).splitlines() or [""])[0]
            first = first if len(first) <= 80 else first[:77].rstrip() + "..."
            cause = f" (training raised {type(error).__name__}: {first})"
            raise self._diverged(bad, cause) from error

    def _on_rollout_start(self) -> None:
        if self.checked_at < 0 or self.model.num_timesteps - self.checked_at >= self.every:
            self.check()

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        self.check()
