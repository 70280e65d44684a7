"""Does ``torch.compile`` of the whole RepMT-SAC update make it faster on this machine?

``bench_updates.py`` times ``RepMTSAC.train()`` as the package runs it (eager PyTorch). Here
the losses of one gradient update are written as two functions, as ``RepresentationSAC.train()``
computes them at the shipped settings (SAC actor step, ``contrastive_members="one"``, feature
loss coefficient 1, no Q bounds, no gradient clipping): the critic's (contrastive loss of one
phi against mu, soft TD target from the target critics, TD loss of the twin critics) and the
actor's (alpha log pi - min_i Q_i through frozen phi weights). Each function is timed eager and
compiled whole (``torch.compile``, default inductor backend: on CPU it generates C++ and needs a
C++ compiler), each followed by its backward pass and the optimizers' steps, interleaved over
repeats on the same replay batches. Printed: the compile time (first calls) and the median wall
time per update of each, with their ratio. Random transitions of MultiTaskQuad-v0's sizes, as in
``bench_updates.py``; one torch thread.

    python benchmarks/bench_compile.py [--net-arch 128 128] [--feature-dim 128] [--repeats 7]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from bench_updates import QuadSizedEnv, fill_buffer
from stable_baselines3.common.logger import Logger
from torch.nn import functional as F

from sb3_repmt import RepMTSAC
from sb3_repmt.common.contrastive import contrastive_loss


def loss_functions(
    model: RepMTSAC,
) -> tuple[Callable[..., th.Tensor], Callable[..., th.Tensor]]:
    """The critic's and the actor's loss of one update of ``model`` (see the module docstring)."""
    critic, actor, mu_net = model.critic, model.actor, model.mu
    gamma, temperature = model.gamma, model.contrastive_temperature

    def critic_loss(
        obs: Any,
        actions: th.Tensor,
        next_obs: Any,
        rewards: th.Tensor,
        dones: th.Tensor,
        ent_coef: th.Tensor,
        member: int,
    ) -> th.Tensor:
        phi = critic.phi(obs, actions)
        feature_loss, _ = contrastive_loss(phi[member], mu_net(next_obs), temperature)
        with th.no_grad():
            next_actions, next_log_prob = actor.action_log_prob(next_obs)
            next_q = th.cat(model.critic_target(next_obs, next_actions), dim=1)
            next_q = next_q.min(dim=1, keepdim=True)[0] - ent_coef * next_log_prob.reshape(-1, 1)
            q_target = rewards + (1 - dones) * gamma * next_q
        q = critic.q_values(phi, critic.w(obs))
        td_loss = 0.5 * sum(F.mse_loss(q_i, q_target) for q_i in q)
        return td_loss + feature_loss  # type: ignore[return-value]

    def actor_loss(obs: Any, ent_coef: th.Tensor) -> th.Tensor:
        actions_pi, log_prob = actor.action_log_prob(obs)
        with th.no_grad():
            w = critic.w(obs)
        q_pi = th.cat(critic.q_values(critic.phi(obs, actions_pi), w), dim=1)
        return (ent_coef * log_prob.reshape(-1, 1) - q_pi.min(dim=1, keepdim=True)[0]).mean()

    return critic_loss, actor_loss


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--net-arch", type=int, nargs="+", default=[128, 128])
    parser.add_argument("--feature-dim", type=int, default=128)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--steps", type=int, default=20, help="updates per timing")
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    th.set_num_threads(1)
    th.set_flush_denormal(True)  # as RepresentationSAC.train() does
    model = RepMTSAC(
        "RepMTPolicy",
        QuadSizedEnv(),
        contrastive_members="one",
        policy_kwargs=dict(net_arch=args.net_arch, feature_dim=args.feature_dim),
        buffer_size=10_000,
        batch_size=args.batch_size,
        seed=0,
    )
    model.set_logger(Logger(folder=None, output_formats=[]))
    fill_buffer(model, 5_000, np.random.default_rng(0))
    model.train(gradient_steps=5, batch_size=args.batch_size)  # warm-up
    phi_parameters = list(model.critic.phi_net.parameters())
    critic_optimizers = [model.critic.optimizer, model.representation_optimizer]
    ent_coef = th.tensor(0.1)
    batches = [model.replay_buffer.sample(args.batch_size) for _ in range(args.steps)]  # type: ignore[union-attr]

    def update(losses: tuple[Callable[..., th.Tensor], Callable[..., th.Tensor]], k: int) -> None:
        critic_loss, actor_loss = losses
        b = batches[k % len(batches)]
        loss = critic_loss(
            b.observations, b.actions, b.next_observations, b.rewards, b.dones, ent_coef, k % 2
        )
        for optimizer in critic_optimizers:
            optimizer.zero_grad()
        loss.backward()
        for optimizer in critic_optimizers:
            optimizer.step()
        for param in phi_parameters:
            param.requires_grad_(False)
        loss = actor_loss(b.observations, ent_coef)
        model.actor.optimizer.zero_grad()
        loss.backward()
        model.actor.optimizer.step()
        for param in phi_parameters:
            param.requires_grad_(True)

    eager = loss_functions(model)
    compiled = (th.compile(eager[0]), th.compile(eager[1]))
    start = time.perf_counter()
    for k in range(4):  # both members' graphs
        update(compiled, k)
    compile_s = time.perf_counter() - start

    times: dict[str, list[float]] = {"eager": [], "compiled": []}
    for _ in range(args.repeats):
        for name, losses in (("eager", eager), ("compiled", compiled)):
            start = time.perf_counter()
            for k in range(args.steps):
                update(losses, k)
            times[name].append((time.perf_counter() - start) / args.steps * 1e3)
    print(
        f"net_arch={args.net_arch} feature_dim={args.feature_dim} batch_size={args.batch_size} "
        f"steps={args.steps} repeats={args.repeats} threads=1"
    )
    print(f"compile time (first 4 updates): {compile_s:.1f} s")
    eager_ms = statistics.median(times["eager"])
    for name, values in times.items():
        ms = statistics.median(values)
        print(f"{name:<9} {ms:7.2f} ms/update  {ms / eager_ms:5.2f}x eager")


if __name__ == "__main__":
    main()
