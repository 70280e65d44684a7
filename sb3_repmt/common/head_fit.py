"""Closed-form fit of the critic's task heads on a frozen representation (ridge LSTD-Q).

With phi fixed, each critic ``Q_i(s, a; tau) = <phi_i(s, a), w_i(x)> + b_i(x)`` is linear in the
parameters of the last layer of its head: writing ``h(x)`` for the head's last hidden layer (the
task descriptor itself for a head without hidden layer, a constant 1 for CTRL-SAC's task-agnostic
head) and ``P`` for the output layer's weight and bias,

    Q_i(s, a) = [phi_i(s, a); 1]^T P_i [h_i(x); 1] = z(s, a)^T vec(P_i).

The soft Bellman equation of the current policy, ``Q(s, a) = r + gamma (1 - d) E_a'[Q(s', a') -
alpha log pi(a'|s')]``, is then a linear system in ``vec(P_i)``; its least-squares TD fixed point
on a batch of transitions (LSTD-Q, Lagoudakis & Parr 2003) with a ridge term is

    (N lambda I + Z^T (Z - gamma (1 - d) Z')) theta = Z^T (r + gamma (1 - d) alpha H'),

with ``Z'`` the next features averaged over sampled next actions and ``H'`` the sampled entropy
bonus. It is solved in the primal form when there are more transitions than parameters and in
the equivalent dual (N x N) form otherwise, so a few hundred transitions of a new task are enough
to get a head in well under a second.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

# Transitions processed at once when building the primal system (bounds the memory of Z).
CHUNK = 2048


def replay_transitions(buffer: ReplayBuffer) -> dict[str, Any]:
    """Every transition stored in an SB3 replay buffer, flattened over envs, as numpy arrays.

    :param buffer: a ``ReplayBuffer`` or ``DictReplayBuffer`` (not memory-optimised)
    :return: ``observations``, ``next_observations`` (arrays or dicts of arrays), ``actions``,
        ``rewards`` (N,), ``dones`` (N,): 1 where the episode terminated (time-limit truncations,
        which SB3 stores as ``timeouts``, are not terminations)
    """
    if getattr(buffer, "optimize_memory_usage", False):
        raise ValueError("fit_task_heads cannot read a memory-optimised replay buffer")
    upper = buffer.buffer_size if buffer.full else buffer.pos
    if upper == 0:
        raise ValueError("the replay buffer is empty: collect transitions first")

    def flat(array: np.ndarray) -> np.ndarray:
        return array[:upper].reshape(upper * buffer.n_envs, *array.shape[2:])

    if isinstance(buffer, DictReplayBuffer):
        obs: Any = {k: flat(v) for k, v in buffer.observations.items()}
        next_obs: Any = {k: flat(v) for k, v in buffer.next_observations.items()}
    else:
        obs, next_obs = flat(buffer.observations), flat(buffer.next_observations)
    dones = flat(buffer.dones) * (1.0 - flat(buffer.timeouts))
    return {
        "observations": obs,
        "next_observations": next_obs,
        "actions": flat(buffer.actions),
        "rewards": flat(buffer.rewards),
        "dones": dones,
    }


def _take(data: Any, index: slice) -> Any:
    return {k: v[index] for k, v in data.items()} if isinstance(data, dict) else data[index]


def _length(data: Any) -> int:
    return len(next(iter(data.values()))) if isinstance(data, dict) else len(data)


def _features(critic: Any, i: int, phi: th.Tensor, obs: Any) -> th.Tensor:
    """z = vec([phi_i; 1] [h_i; 1]^T) per row, shape (B, dim)."""
    shared = phi.shape[0] == 1
    phi_i = phi[0 if shared else i]
    if critic.head_has_bias(i):
        phi_i = th.cat([phi_i, th.ones_like(phi_i[:, :1])], dim=1)
    h = critic.head_inputs(obs, i)
    return (phi_i.unsqueeze(2) * h.unsqueeze(1)).flatten(1).double()


def fit_task_heads(
    model: OffPolicyAlgorithm,
    data: ReplayBuffer | dict[str, Any] | None = None,
    *,
    ridge: float = 1e-3,
    n_action_samples: int = 4,
    gamma: float | None = None,
) -> dict[str, Any]:
    """Fit the output layer of every critic head in closed form (ridge LSTD-Q) and install it.

    phi (and each head's hidden layers) are held fixed: this is the policy evaluation of the
    current actor for the rewards in ``data``, solved exactly instead of by gradient steps. The
    target critic's heads get the same parameters. Use it on a few hundred transitions of a new
    task when there is no time to train, or before fine-tuning, so that the first actor steps
    climb a critic that already fits the new rewards (``fine_tune(..., fit_heads=True)``).

    :param model: a RepMT-SAC or CTRL-SAC model
    :param data: the transitions: a replay buffer, a dict as :func:`replay_transitions` returns
        (``observations``, ``next_observations``, ``actions``, ``rewards``, ``dones``), or None
        for the model's own replay buffer
    :param ridge: ridge coefficient lambda, relative to the number of transitions
    :param n_action_samples: next actions sampled from the policy per transition for the soft
        value of s' (with SAC's entropy bonus); 0 uses the deterministic action and no bonus
    :param gamma: discount (None: the model's)
    :return: ``n_transitions``, ``n_parameters`` (per head), ``td_rmse`` (per critic, the RMS
        Bellman residual on ``data`` after the fit) and ``form`` (``"primal"`` or ``"dual"``)
    """
    critic = getattr(model, "critic", None)
    if critic is None or not hasattr(critic, "head_inputs"):
        raise ValueError(
            f"{type(model).__name__} has no linear-in-phi critic heads to fit; fit_task_heads "
            "works on RepMTSAC and CTRLSAC models"
        )
    if not (np.isfinite(ridge) and ridge > 0):
        raise ValueError(f"ridge must be a finite number > 0, got {ridge!r}")
    if int(n_action_samples) != n_action_samples or n_action_samples < 0:
        raise ValueError(f"n_action_samples must be an int >= 0, got {n_action_samples!r}")
    if data is None:
        if model.replay_buffer is None:
            raise ValueError("the model has no replay buffer; pass the transitions as data")
        data = model.replay_buffer
    if isinstance(data, ReplayBuffer):
        data = replay_transitions(data)
    missing = {"observations", "next_observations", "actions", "rewards", "dones"} - set(data)
    if missing:
        raise ValueError(f"data lacks {sorted(missing)}")
    gamma = model.gamma if gamma is None else float(gamma)
    n = _length(data["actions"])
    rewards = np.asarray(data["rewards"], dtype=np.float64).reshape(n)
    continues = 1.0 - np.asarray(data["dones"], dtype=np.float64).reshape(n)
    log_ent_coef = getattr(model, "log_ent_coef", None)
    alpha = float(th.exp(log_ent_coef).item()) if log_ent_coef is not None else 0.0
    if log_ent_coef is None and getattr(model, "ent_coef_tensor", None) is not None:
        alpha = float(model.ent_coef_tensor.item())
    policy = model.policy
    was_training = policy.training
    policy.set_training_mode(False)

    def system_rows(index: slice, i: int) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """z, z - gamma (1 - d) z', and the entropy-augmented reward of rows ``index``."""
        obs, _ = policy.obs_to_tensor(_take(data["observations"], index))
        next_obs, _ = policy.obs_to_tensor(_take(data["next_observations"], index))
        actions = th.as_tensor(np.asarray(data["actions"][index]), device=model.device).float()
        z = _features(critic, i, critic.phi(obs, actions), obs)
        if n_action_samples == 0:
            next_actions = model.actor(next_obs, deterministic=True)
            z_next = _features(critic, i, critic.phi(next_obs, next_actions), next_obs)
            bonus = th.zeros(z.shape[0], dtype=th.float64, device=z.device)
        else:
            z_next = th.zeros_like(z)
            bonus = th.zeros(z.shape[0], dtype=th.float64, device=z.device)
            for _ in range(n_action_samples):
                next_actions, log_prob = model.actor.action_log_prob(next_obs)
                z_next += _features(critic, i, critic.phi(next_obs, next_actions), next_obs)
                bonus -= alpha * log_prob.double()
            z_next /= n_action_samples
            bonus /= n_action_samples
        discount = gamma * th.as_tensor(continues[index], device=z.device)
        reward = th.as_tensor(rewards[index], device=z.device) + discount * bonus
        return z, z - discount.unsqueeze(1) * z_next, reward

    chunks = [slice(k, min(k + CHUNK, n)) for k in range(0, n, CHUNK)]
    report: dict[str, Any] = {"n_transitions": n, "td_rmse": []}
    try:
        with th.no_grad():
            for i in range(critic.n_critics):
                dim = critic.head_dimension(i)
                report["n_parameters"] = dim
                if n < dim:
                    # Dual form: theta = Z^T (N lambda I + Y Z^T)^-1 r, an N x N system.
                    z, y, r = (
                        th.cat(parts)
                        for parts in zip(*map(system_rows, chunks, [i] * len(chunks)), strict=True)
                    )
                    gram = y @ z.T + n * ridge * th.eye(n, dtype=th.float64, device=z.device)
                    theta = z.T @ th.linalg.solve(gram, r)
                    residual = r - y @ theta
                    report["form"] = "dual"
                else:
                    # Primal form, accumulated chunk by chunk (float32 products, float64 sums).
                    a = n * ridge * th.eye(dim, dtype=th.float64, device=model.device)
                    b = th.zeros(dim, dtype=th.float64, device=model.device)
                    for index in chunks:
                        z, y, r = system_rows(index, i)
                        a += (z.float().T @ y.float()).double()
                        b += z.T @ r
                    theta = th.linalg.solve(a, b)
                    # (a second pass: the next actions are sampled afresh)
                    residual = th.cat(
                        [r - y @ theta for _, y, r in (system_rows(c, i) for c in chunks)]
                    )
                    report["form"] = "primal"
                report["td_rmse"].append(float(residual.square().mean().sqrt()))
                critic.set_head_parameters(i, theta)
                model.critic_target.set_head_parameters(i, theta)
    finally:
        policy.set_training_mode(was_training)
    return report
