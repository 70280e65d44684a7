"""Gradient updates per second of RepMTSAC, CTRLSAC, SB3's SAC, TQC and CrossQ, in one run.

The algorithms get the same hidden widths and batch size, and a replay buffer of random transitions
on a Dict space of the sizes of MultiTaskQuad-v0 (state 13, task 7, reference 60, action 4), so the
environment is not needed. The task key holds one of the three one-hot source tasks, as in
pretraining (``--tasks random``: a random vector per transition, as in the runs before 2026-12-21,
which every table up to that date measured). Each repeat times ``model.train(gradient_steps=K)`` for
every algorithm in turn (interleaved, so drifts of a shared machine hit all alike); the table gives
the median over repeats of the wall time per update and its ratio to SAC, and the same for the
process CPU time (less sensitive to other processes on a shared machine), and the floating point
operations of one update counted by ``torch.utils.flop_counter`` (matrix products, which are most of
the work at these widths; the same on every machine, so it tells what a ratio of times owes to the
arithmetic of the networks and what to the per-operation overhead).

- "SAC-fused": SB3's SAC with the fused Adam that RepMTSAC and CTRLSAC use by default.
- "RepMT-shared": RepMTSAC with one phi shared by the twin critics.
- "RepMT-taskref": RepMTSAC with the keys of its default before 2026-12-18: phi and mu see the
  state only, the heads the task and the 60-d reference window (today: phi sees state and
  reference, the heads only the task).
- "RepMT-one" / "RepMT-all": RepMTSAC whose contrastive loss fits one of the twin phis per
  update, in turn, or both at every update (``contrastive_members``).
- "RepMT-addmm": RepMTSAC whose ensembles' first layer (phi's) adds the bias inside the matrix
  product (``torch.addmm``) instead of as a separate operation after it: the same values up to
  float rounding; its ratio to "RepMTSAC" is what that fusion would gain.
- TQC and CrossQ (sb3-contrib) get the same widths; CrossQ learns on the flattened observation
  (as the package trains it) and is also timed with each critic width of ``--crossq-qf`` (its
  library default is 1024, its paper's 2048).

    python benchmarks/bench_updates.py                  # default sizes, 1 thread
    python benchmarks/bench_updates.py --net-arch 64 64 --feature-dim 64
    python benchmarks/bench_updates.py --net-arch 128 128 --feature-dim 64 --only RepMTSAC CTRLSAC
    python benchmarks/bench_updates.py --net-arch 128 128 --crossq-qf 256 1024 2048
"""

import argparse
import contextlib
import statistics
import time
from collections.abc import Callable, Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from gymnasium.wrappers import FlattenObservation
from sb3_contrib import TQC, CrossQ
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.logger import Logger

from sb3_repmt import CTRLSAC, RepMTSAC
from sb3_repmt.common.networks import EnsembleLinear

PREVIOUS_KEYS: dict[str, tuple[str, ...]] = dict(
    state_keys=("state",), task_keys=("task", "reference")
)


class QuadSizedEnv(gym.Env):
    """Spaces of MultiTaskQuad-v0; never stepped (the buffer is filled directly)."""

    def __init__(self) -> None:
        box = lambda n: spaces.Box(-np.inf, np.inf, (n,), np.float32)  # noqa: E731
        self.observation_space = spaces.Dict(
            {"state": box(13), "task": box(7), "reference": box(60)}
        )
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """A random observation of the space."""
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """A random observation, a constant reward, no episode end."""
        return self.observation_space.sample(), 0.5, False, False, {}


SOURCE_TASKS = 3


def fill_buffer(
    model: BaseAlgorithm, n: int, rng: np.random.Generator, tasks: str = "source"
) -> None:
    """``n`` random transitions; the task key one of ``SOURCE_TASKS`` one-hot vectors (kept
    from a transition to its next observation), or random (``tasks="random"``)."""
    obs_space = model.observation_space
    one_hot = tasks == "source" and isinstance(obs_space, spaces.Dict)

    def sample(task: np.ndarray | None) -> Any:
        if isinstance(obs_space, spaces.Dict):
            obs = {
                k: rng.standard_normal((1, *s.shape)).astype(np.float32)
                for k, s in obs_space.items()
            }
            if task is not None:
                obs["task"] = task
            return obs
        return rng.standard_normal((1, *obs_space.shape)).astype(np.float32)

    for _ in range(n):
        task = None  # random (and, with --tasks random, the draws of the runs before 2026-12-21)
        if one_hot:
            task = np.eye(obs_space["task"].shape[0], dtype=np.float32)[rng.integers(SOURCE_TASKS)]
            task = task[None]
        obs, next_obs = sample(task), sample(task)
        action = rng.uniform(-1, 1, (1, 4)).astype(np.float32)
        model.replay_buffer.add(obs, next_obs, action, rng.uniform(0, 1, 1), np.zeros(1), [{}])  # type: ignore[union-attr]


# Updates the floating point operations are averaged over: even, so that a model whose
# contrastive loss fits one of the twin phis per update, in turn, is counted fairly.
FLOP_UPDATES = 4


def update_flops(model: BaseAlgorithm, batch_size: int) -> float:
    """Floating point operations of one gradient update (forward, backward, optimizer), the mean
    over ``FLOP_UPDATES`` consecutive updates."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        model.train(gradient_steps=FLOP_UPDATES, batch_size=batch_size)  # type: ignore[attr-defined]
    return counter.get_total_flops() / FLOP_UPDATES


def addmm_ensemble_forward(self: EnsembleLinear, x: th.Tensor) -> th.Tensor:
    """``EnsembleLinear.forward`` with the bias of its 2-D path added by ``torch.addmm`` (for
    the "RepMT-addmm" row)."""
    if x.dim() == 2:
        weight = self.weight.permute(1, 0, 2).reshape(self.in_features, -1)
        bias = self.bias.permute(1, 0, 2).reshape(1, -1)
        out = th.addmm(bias, x, weight)
        return out.view(x.shape[0], self.n, self.out_features).transpose(0, 1)
    return th.baddbmm(self.bias, x, self.weight)


@contextlib.contextmanager
def addmm_ensembles() -> Iterator[None]:
    """Every ``EnsembleLinear`` runs :func:`addmm_ensemble_forward` inside the block."""
    shipped = EnsembleLinear.forward
    EnsembleLinear.forward = addmm_ensemble_forward  # type: ignore[method-assign]
    try:
        yield
    finally:
        EnsembleLinear.forward = shipped  # type: ignore[method-assign]


# Rows timed inside a context (the others run as they are).
ROW_CONTEXTS: dict[str, Callable[[], contextlib.AbstractContextManager[None]]] = {
    "RepMT-addmm": addmm_ensembles
}


def model_factories(args: argparse.Namespace) -> dict[str, Callable[[], BaseAlgorithm]]:
    """The rows of the table: a name and how to build its model (built for the rows timed)."""
    rep_kwargs: dict[str, Any] = dict(net_arch=args.net_arch)
    if args.feature_dim is not None:
        rep_kwargs["feature_dim"] = args.feature_dim
    env = QuadSizedEnv()
    common = dict(buffer_size=10_000, batch_size=args.batch_size, seed=0, device=args.device)
    sac_kwargs = dict(net_arch=args.net_arch)
    sac_fused = dict(net_arch=args.net_arch, optimizer_kwargs=dict(fused=True))

    def repmt(policy_kwargs: dict[str, Any] | None = None, **kwargs: Any) -> BaseAlgorithm:
        policy_kwargs = {**rep_kwargs, **(policy_kwargs or {})}
        return RepMTSAC("RepMTPolicy", env, policy_kwargs=policy_kwargs, **kwargs, **common)

    def crossq(net_arch: Any) -> BaseAlgorithm:
        policy_kwargs = dict(net_arch=net_arch)
        return CrossQ("MlpPolicy", FlattenObservation(env), policy_kwargs=policy_kwargs, **common)

    factories: dict[str, Callable[[], BaseAlgorithm]] = {
        "SAC": lambda: SAC("MultiInputPolicy", env, policy_kwargs=sac_kwargs, **common),
        "SAC-fused": lambda: SAC("MultiInputPolicy", env, policy_kwargs=sac_fused, **common),
        "RepMTSAC": lambda: repmt(),
        "RepMT-one": lambda: repmt(contrastive_members="one"),
        "RepMT-all": lambda: repmt(contrastive_members="all"),
        "RepMT-addmm": lambda: repmt(),
        "RepMT-shared": lambda: repmt({"independent_phi": False}),
        "RepMT-taskref": lambda: repmt(PREVIOUS_KEYS),
        "CTRLSAC": lambda: CTRLSAC("CTRLPolicy", env, policy_kwargs=rep_kwargs, **common),
        "TQC": lambda: TQC("MultiInputPolicy", env, policy_kwargs=sac_kwargs, **common),
        "CrossQ": lambda: crossq(args.net_arch),
    }
    for width in args.crossq_qf:
        arch = dict(pi=args.net_arch, qf=[width, width])
        factories[f"CrossQ-qf{width}"] = lambda arch=arch: crossq(arch)
    return factories


def time_updates(
    models: dict[str, BaseAlgorithm], args: argparse.Namespace
) -> tuple[dict[str, float], dict[str, list[float]], dict[str, list[float]]]:
    """FLOP per update, and wall and CPU ms per update of every repeat, of every model."""
    rng = np.random.default_rng(0)

    def context(name: str) -> contextlib.AbstractContextManager[None]:
        return ROW_CONTEXTS.get(name, contextlib.nullcontext)()

    for name, model in models.items():
        model.set_logger(Logger(folder=None, output_formats=[]))
        fill_buffer(model, 5_000, rng, args.tasks)
        with context(name):
            model.train(gradient_steps=5, batch_size=args.batch_size)  # warm-up
    flops = {}
    for name, model in models.items():
        with context(name):
            flops[name] = update_flops(model, args.batch_size)
    wall: dict[str, list[float]] = {name: [] for name in models}
    cpu: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(args.repeats):
        for name, model in models.items():
            with context(name):
                start, start_cpu = time.perf_counter(), time.process_time()
                model.train(gradient_steps=args.steps, batch_size=args.batch_size)
                wall[name].append((time.perf_counter() - start) / args.steps * 1e3)
                cpu[name].append((time.process_time() - start_cpu) / args.steps * 1e3)
    return flops, wall, cpu


def print_table(
    models: dict[str, BaseAlgorithm],
    args: argparse.Namespace,
    timings: tuple[dict[str, float], dict[str, list[float]], dict[str, list[float]]],
) -> None:
    """The settings, then per row the median ms per update (wall, CPU), MFLOP, and ratios to SAC."""
    flops, wall, cpu = timings
    print(
        f"net_arch={args.net_arch} feature_dim={args.feature_dim or 'default'} "
        f"batch_size={args.batch_size} tasks={args.tasks} threads={args.threads} "
        f"device={args.device} "
        f"steps={args.steps} repeats={args.repeats}"
    )
    print(
        f"{'algorithm':<16} {'ms/update':>10} {'updates/s':>10} {'x SAC':>7} "
        f"{'cpu ms':>7} {'x SAC':>7} {'MFLOP':>7} {'x SAC':>7}"
    )
    sac_ms, sac_cpu = statistics.median(wall["SAC"]), statistics.median(cpu["SAC"])
    for name in models:
        ms, cpu_ms = statistics.median(wall[name]), statistics.median(cpu[name])
        print(
            f"{name:<16} {ms:>10.2f} {1e3 / ms:>10.1f} {ms / sac_ms:>7.2f} "
            f"{cpu_ms:>7.2f} {cpu_ms / sac_cpu:>7.2f} "
            f"{flops[name] / 1e6:>7.1f} {flops[name] / flops['SAC']:>7.2f}"
        )


def main() -> None:
    """The command line (``benchmarks/bench_updates.py``): time the updates, print the table."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--net-arch", type=int, nargs="+", default=[256, 256], help="hidden widths (all)"
    )
    parser.add_argument(
        "--feature-dim", type=int, default=None, help="phi dimension (default: the policy's)"
    )
    parser.add_argument(
        "--crossq-qf", type=int, nargs="*", default=[], help="more CrossQ critic widths to time"
    )
    parser.add_argument(
        "--only", nargs="+", default=None, help="time only these rows (SAC is always timed)"
    )
    parser.add_argument(
        "--tasks",
        choices=("source", "random"),
        default="source",
        help="the task key of the transitions: one of 3 one-hot tasks (default) or random",
    )
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--steps", type=int, default=50, help="gradient steps per timing")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    th.set_num_threads(args.threads)

    factories = model_factories(args)
    if args.only is not None:
        unknown = sorted(set(args.only) - set(factories))
        if unknown:
            parser.error(f"--only: unknown rows {unknown}; accepted: {sorted(factories)}")
    models = {
        name: build()
        for name, build in factories.items()
        if args.only is None or name == "SAC" or name in args.only
    }
    print_table(models, args, time_updates(models, args))


if __name__ == "__main__":
    main()
