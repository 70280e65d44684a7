"""Tasks of the benchmark: Legendre-polynomial reference trajectories and the task sets.

A task tau is a vector of ``NUM_COEFFS`` Legendre coefficients c_0..c_6. Its reference, as in the
paper authors' setup, runs along x at constant speed v for T seconds::

    x(t) = v t,   y(x) = g(x) - g(0),   g(x) = sum_i c_i P_i(2 x / L - 1),   z = z_0,   L = v T.

The task sets are

- ``"source"``: the one-hot vectors of P_0, P_1, P_2;
- ``"id"`` (in distribution): sum_i alpha_i P_i over the source basis, alpha_i in [-1, 1] and
  sum_i alpha_i = 1;
- ``"ood"`` (out of distribution): the one-hot vectors of P_3..P_6, and random vectors with
  coefficients up to degree 6.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.polynomial import legendre

if TYPE_CHECKING:
    from multitask_quad.config import QuadConfig

NUM_COEFFS = 7
TASK_SETS = ("source", "id", "ood")
SOURCE_DEGREES = (0, 1, 2)
OOD_DEGREES = (3, 4, 5, 6)
# Half-width of the coefficients of random OOD vectors; the degree-6 one is at least 0.2 in size.
OOD_RANDOM_SCALE = 0.4
OOD_MIN_TOP_COEFF = 0.2
# Largest accepted |c_i|: a reference up to ~14 km off the x axis, still far inside float32.
MAX_ABS_COEFF = 1000.0
SUITE_SEED = 2024
SUITE_SIZES = {"source": 3, "id": 10, "ood": 10}


def one_hot(degree: int) -> np.ndarray:
    """The coefficient vector of the single Legendre polynomial P_degree."""
    c = np.zeros(NUM_COEFFS)
    c[degree] = 1.0
    return c


def validate_task(task: Sequence[float] | np.ndarray) -> np.ndarray:
    """Return ``task`` as a float64 array of ``NUM_COEFFS`` coefficients, or raise ``ValueError``.

    Each coefficient must be finite with ``|c_i| <= MAX_ABS_COEFF``: beyond that the reference
    (and so the float32 observation) is far outside anything a quadrotor can fly.
    """
    try:
        c = np.asarray(task, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(
            f"a task is a vector of {NUM_COEFFS} Legendre coefficients c_0..c_6 (numbers), "
            f"got {task!r}"
        ) from None
    if c.shape != (NUM_COEFFS,):
        raise ValueError(
            f"a task is a vector of {NUM_COEFFS} Legendre coefficients c_0..c_6, "
            f"got shape {c.shape}"
        )
    if not np.all(np.isfinite(c)) or np.any(np.abs(c) > MAX_ABS_COEFF):
        raise ValueError(
            f"task coefficients must be finite with |c_i| <= {MAX_ABS_COEFF:g}, got {c.tolist()}"
        )
    return c


def validate_task_set(task_set: str) -> str:
    """Return ``task_set`` if it names a task set, or raise ``ValueError``."""
    if task_set not in TASK_SETS:
        raise ValueError(f"unknown task_set {task_set!r}; accepted: {list(TASK_SETS)}")
    return task_set


def sample_id_task(rng: np.random.Generator) -> np.ndarray:
    """An in-distribution task: alpha over P_0..P_2, each in [-1, 1], summing to 1."""
    while True:
        a0, a1 = rng.uniform(-1.0, 1.0, size=2)
        a2 = 1.0 - a0 - a1
        if -1.0 <= a2 <= 1.0:
            c = np.zeros(NUM_COEFFS)
            c[list(SOURCE_DEGREES)] = (a0, a1, a2)
            return c


def sample_ood_random_task(rng: np.random.Generator) -> np.ndarray:
    """A random task that reaches degree 6 (coefficients in [-0.4, 0.4], |c_6| >= 0.2)."""
    c = rng.uniform(-OOD_RANDOM_SCALE, OOD_RANDOM_SCALE, size=NUM_COEFFS)
    top = rng.uniform(OOD_MIN_TOP_COEFF, OOD_RANDOM_SCALE)
    c[-1] = top if rng.random() < 0.5 else -top
    return c


def sample_task(task_set: str, rng: np.random.Generator) -> np.ndarray:
    """Draw one task of ``task_set`` from ``rng``.

    ``"ood"`` draws one of P_3..P_6 with probability 1/2 and a random degree-6 vector otherwise.
    """
    validate_task_set(task_set)
    if task_set == "source":
        return one_hot(SOURCE_DEGREES[rng.integers(len(SOURCE_DEGREES))])
    if task_set == "id":
        return sample_id_task(rng)
    if rng.random() < 0.5:
        return one_hot(OOD_DEGREES[rng.integers(len(OOD_DEGREES))])
    return sample_ood_random_task(rng)


def evaluation_suite(task_set: str, suite_seed: int = SUITE_SEED) -> np.ndarray:
    """The fixed evaluation tasks of a task set, shape (n_tasks, 7), the same on every call.

    ``"source"``: P_0, P_1, P_2. ``"id"``: 10 in-distribution combinations. ``"ood"``: P_3..P_6
    and 6 random degree-6 vectors. Drawn from a fixed seed, so every method and every training
    seed is evaluated on the same tasks.

    :param suite_seed: the seed the ID combinations and the random OOD vectors are drawn from
        (:data:`SUITE_SEED` by default; another seed is a new draw of the suites, the one-hot
        tasks stay).
    """
    validate_task_set(task_set)
    if isinstance(suite_seed, bool) or not isinstance(suite_seed, int | np.integer):
        raise ValueError(f"suite_seed must be an integer, got {suite_seed!r}")
    if suite_seed < 0:
        raise ValueError(f"suite_seed must be >= 0, got {suite_seed}")
    rng = np.random.default_rng(int(suite_seed))
    if task_set == "source":
        tasks = [one_hot(d) for d in SOURCE_DEGREES]
    elif task_set == "id":
        tasks = [sample_id_task(rng) for _ in range(SUITE_SIZES["id"])]
    else:
        tasks = [one_hot(d) for d in OOD_DEGREES]
        tasks += [sample_ood_random_task(rng) for _ in range(SUITE_SIZES["ood"] - len(OOD_DEGREES))]
    return np.stack(tasks)


@dataclass(frozen=True)
class Reference:
    """A reference trajectory sampled at every control step.

    :param position_m: positions, shape (n, 3), in the world frame.
    :param velocity_m_s: velocities, shape (n, 3).
    :param acceleration_m_s2: accelerations, shape (n, 3).
    :param dt_s: time between two samples.
    """

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    acceleration_m_s2: np.ndarray
    dt_s: float


def reference_trajectory(
    task: np.ndarray,
    *,
    speed_m_s: float,
    duration_s: float,
    height_m: float,
    dt_s: float,
    n_samples: int,
) -> Reference:
    """Sample the reference of ``task`` at t = k dt_s for k = 0..n_samples-1.

    Times past the duration T are clamped to T (the reference stops at its end point, with the
    velocity and acceleration it had there), so a look-ahead window at the last steps stays on
    the curve.
    """
    c = validate_task(task)
    length = speed_m_s * duration_s
    t = np.minimum(np.arange(n_samples) * dt_s, duration_s)
    x = speed_m_s * t
    u = 2.0 * x / length - 1.0
    du_dt = 2.0 * speed_m_s / length
    g0 = legendre.legval(-1.0, c)
    y = legendre.legval(u, c) - g0
    dy = legendre.legval(u, legendre.legder(c, 1)) * du_dt
    ddy = legendre.legval(u, legendre.legder(c, 2)) * du_dt**2
    position = np.stack([x, y, np.full_like(x, height_m)], axis=1)
    velocity = np.stack([np.full_like(x, speed_m_s), dy, np.zeros_like(x)], axis=1)
    acceleration = np.stack([np.zeros_like(x), ddy, np.zeros_like(x)], axis=1)
    return Reference(position, velocity, acceleration, dt_s)


def config_reference(task: np.ndarray, config: QuadConfig, n_samples: int) -> Reference:
    """:func:`reference_trajectory` of ``task`` with an env configuration's speed, duration,
    height and control period (what the env follows)."""
    return reference_trajectory(
        task,
        speed_m_s=config.speed_m_s,
        duration_s=config.episode_s,
        height_m=config.start_height_m,
        dt_s=config.control_dt,
        n_samples=n_samples,
    )


def fit_legendre(
    x_m: Sequence[float] | np.ndarray,
    y_m: Sequence[float] | np.ndarray,
    *,
    speed_m_s: float = 0.5,
    duration_s: float = 10.0,
    degree: int = NUM_COEFFS - 1,
) -> np.ndarray:
    """Least-squares task coefficients whose reference passes through waypoints (x, y).

    The reference is y(x) = g(x) - g(0) on x in [0, L], L = speed * duration (see
    :mod:`multitask_quad.trajectories`), so it starts at y = 0 and c_0 has no effect on it: the
    fit returns c_0 = 0.

    :param x_m: waypoint x in m, within [0, L].
    :param y_m: waypoint y in m (give y(0) = 0 for the path to start where the vehicle does).
    :param degree: highest Legendre degree used (at most 6).
    :return: the 7 coefficients c_0..c_6.
    """
    x = np.asarray(x_m, dtype=np.float64)
    y = np.asarray(y_m, dtype=np.float64)
    length = speed_m_s * duration_s
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"x and y must be 1-d and of one length, got {x.shape} and {y.shape}")
    if not 1 <= degree <= NUM_COEFFS - 1:
        raise ValueError(f"degree must be in 1..{NUM_COEFFS - 1}, got {degree}")
    if len(x) < degree:
        raise ValueError(f"need at least {degree} waypoints for degree {degree}, got {len(x)}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("waypoints must be finite")
    if x.min() < 0.0 or x.max() > length + 1e-9:
        raise ValueError(f"waypoint x must lie in [0, L] = [0, {length:g}] m")
    u = 2.0 * x / length - 1.0
    basis = np.stack(
        [legendre.legval(u, one_hot(i)) - (-1.0) ** i for i in range(1, degree + 1)], axis=1
    )
    coefficients, *_ = np.linalg.lstsq(basis, y, rcond=None)
    c = np.zeros(NUM_COEFFS)
    c[1 : degree + 1] = coefficients
    return c
