"""Moved to :mod:`sb3_repmt.harness.evaluation` (the evaluation on the MultiTaskQuad suites, part of
the experiment harness). This 1.0 path keeps working for the 1.x series: each name comes with a
``DeprecationWarning`` naming its new path."""

from sb3_repmt._moved import moved_module

__getattr__, __dir__ = moved_module(
    __name__,
    "sb3_repmt.harness.evaluation",
    {
        "evaluate": "sb3_repmt.harness.evaluation:evaluate_quad_suites",
        "algorithm_classes": "sb3_repmt.algorithms:algorithm_classes",
        "detect_algorithm": "sb3_repmt.algorithms:detect_algorithm",
        "load_model": "sb3_repmt.algorithms:load_model",
    },
)
