"""Can the suite tasks be flown at all? A lower bound on any controller's RMS tracking error,
per evaluation-suite task, beside the reference controllers' errors.

    python benchmarks/feasibility.py [--task-sets source id ood] [--out FILE.md]

The bound comes from a relaxation that every controller of the env is worse than, or equal to:

- Only the horizontal motion counts (the error in z is dropped: it can only add to the RMS).
- The vehicle is a point mass whose horizontal acceleration is free in direction and bounded in
  size: attitude changes instantly, and the thrust is at its maximum whenever it is needed.
  Two bounds are printed: ``level``, |a| <= g sqrt(k^2 - 1) (k the thrust-to-weight ratio, 2.25:
  19.8 m/s^2, all thrust beyond the weight turned sideways, the height held), and ``any``,
  |a| <= k g (22.1 m/s^2, the whole thrust sideways, the vehicle free to fall; a true lower
  bound for every trajectory the env allows).
- Each axis is bounded on its own (|a_x|, |a_y| <= a_max: a square that contains the disk of
  radius a_max), which keeps the problem a bounded least-squares problem per axis and only
  loosens the bound.
- The acceleration is constant over each physics step and integrated as PyBullet does
  (semi-implicit Euler at ``physics_hz``); the error is taken at every control step, as the env's
  ``rms_error``; the start is the reference's start point at rest (the env adds up to 0.02 m and
  0.05 m/s of noise).
- Only the errors of the first ``--horizon`` seconds (2 s) are minimised, the later ones are
  dropped (a smaller exact problem, still a lower bound: the catch-up at the start is what
  costs; on P6 the bound is the same, 0.040 m, with a horizon of 1 s and of 5 s).

Beside the bounds: the RMS errors of the two reference controllers of the protocol's report,
the observation-limited ``CascadedController`` and the full-knowledge ``PlanningController``,
from the episodes behind the report's reference rows (one per task, ``evaluate_suite`` with
seed 0), in both action modes (``thrust_rates`` / ``thrust_torque``).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
from scipy.optimize import lsq_linear

from multitask_quad import MultiTaskQuadEnv, QuadConfig, evaluation_suite
from multitask_quad.config import GRAVITY_M_S2
from multitask_quad.env import ACTION_MODES
from multitask_quad.trajectories import config_reference
from sb3_repmt.harness.report import REFERENCE_CONTROLLERS, suite_task_labels


def acceleration_limits(config: QuadConfig) -> dict[str, float]:
    """The two horizontal acceleration bounds of the relaxation, in m/s^2."""
    k = config.quad.thrust_to_weight
    return {"level": GRAVITY_M_S2 * math.sqrt(k**2 - 1.0), "any": GRAVITY_M_S2 * k}


def integration_matrix(n_control: int, substeps: int, h: float) -> np.ndarray:
    """Positions at the control steps 1..n_control as a linear map of the accelerations of the
    ``n_control * substeps`` physics steps (semi-implicit Euler from rest at 0, as PyBullet
    integrates: v_j = v_(j-1) + h a_j, p_j = p_(j-1) + h v_j)."""
    n = n_control * substeps
    j = np.arange(n)[:, None]
    i = np.arange(n)[None, :]
    full = np.where(i <= j, (j - i + 1) * h * h, 0.0)
    return full[substeps - 1 :: substeps]


def rms_bound(task: np.ndarray, config: QuadConfig, a_max: float, horizon_s: float) -> float:
    """A lower bound on the RMS position error (m) of ``task`` with |a_x|, |a_y| <= a_max.

    The exact minimum (bounded least squares, BVLS) of the squared errors of the first
    ``horizon_s`` seconds, the later ones dropped, divided by the episode's step count: every
    controller's RMS is at least this, and it grows with the horizon towards the relaxation's
    value (the catch-up at the start is what costs; once caught up the reference is followed).
    """
    n_control = config.episode_steps
    steps = min(n_control, round(horizon_s * config.control_hz))
    physics_hz = config.physics_rate("thrust_rates")  # the env's default action mode
    matrix = integration_matrix(steps, physics_hz // config.control_hz, 1.0 / physics_hz)
    reference = config_reference(task, config, n_control + 1)
    squared = 0.0
    for axis in (0, 1):
        target = reference.position_m[1 : steps + 1, axis] - reference.position_m[0, axis]
        fit = lsq_linear(matrix, target, bounds=(-a_max, a_max), method="bvls")
        squared += float(np.sum((matrix @ fit.x - target) ** 2))
    return math.sqrt(squared / n_control)


def controller_errors(
    task_set: str, controller: str, action_mode: str, episodes_per_task: int = 1
) -> list[float]:
    """A reference controller's mean RMS error per suite task, in one action mode (by default
    the one episode per task, seed k for task k, of the reference rows of the protocol's
    report).

    :param controller: ``"CascadedController"`` or ``"PlanningController"``.
    """
    import multitask_quad
    from multitask_quad import evaluate_suite

    env = MultiTaskQuadEnv(task_set=task_set, action_mode=action_mode)
    try:
        policy = getattr(multitask_quad, controller).for_env(env)
        _, episodes = evaluate_suite(policy, task_set, episodes_per_task=episodes_per_task, env=env)
    finally:
        env.close()
    errors = np.array([e.info["rms_error"] for e in episodes]).reshape(-1, episodes_per_task)
    return [float(e) for e in errors.mean(axis=1)]


def table(task_sets: list[str], horizon_s: float = 2.0) -> str:
    """The Markdown table of every suite task: the bounds and the controllers' errors (each
    cell: the ``thrust_rates`` / ``thrust_torque`` action mode)."""
    config = QuadConfig()
    limits = acceleration_limits(config)
    lines = [
        f"| suite | task | bound, level ({limits['level']:.1f} m/s²) | "
        f"bound, any ({limits['any']:.1f} m/s²) | "
        + "".join(f"{key} controller (rates / torque) | " for key, _, _ in REFERENCE_CONTROLLERS)
        + "threshold |",
        "|" + "---|" * (5 + len(REFERENCE_CONTROLLERS)),
    ]
    for task_set in task_sets:
        tasks = evaluation_suite(task_set)
        errors = {
            (name, mode): controller_errors(task_set, cls, mode)
            for name, _, cls in REFERENCE_CONTROLLERS
            for mode in ACTION_MODES
        }
        for k, (label, task) in enumerate(zip(suite_task_labels(task_set), tasks, strict=True)):
            level, any_ = (rms_bound(task, config, limits[m], horizon_s) for m in ("level", "any"))
            cells = [
                " / ".join(f"{errors[name, mode][k]:.3f}" for mode in ACTION_MODES)
                for name, _, _ in REFERENCE_CONTROLLERS
            ]
            lines.append(
                f"| {task_set} | {label} | {level:.3f} | {any_:.3f} | {' | '.join(cells)} | "
                f"{config.success_rms_m:.2f} |"
            )
    return "\n".join(lines)


def main() -> None:
    """The command line (``benchmarks/feasibility.py``): print the bounds' table, or write it
    to ``--out``."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task-sets", nargs="+", default=["source", "id", "ood"])
    parser.add_argument(
        "--horizon", type=float, default=2.0, help="seconds of the start the bound optimises"
    )
    parser.add_argument("--out", type=Path, help="also write the table to this file")
    args = parser.parse_args()
    text = table(args.task_sets, args.horizon)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
