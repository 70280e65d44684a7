"""Moved to :mod:`sb3_repmt.harness.reproduce` (the protocol's runner, part of the experiment
harness). This 1.0 path keeps working for the 1.x series: each name comes with a
``DeprecationWarning`` naming its new path."""

from sb3_repmt._moved import moved_module

__getattr__, __dir__ = moved_module(
    __name__,
    "sb3_repmt.harness.reproduce",
    {
        "FINETUNE_SEED_OFFSET": "sb3_repmt.harness.stages:FINETUNE_SEED_OFFSET",
        "REPLICATE_SEED_STRIDE": "sb3_repmt.harness.stages:REPLICATE_SEED_STRIDE",
        "CHECKPOINT_NAME": "sb3_repmt.harness.stages:CHECKPOINT_NAME",
        "curve_callback": "sb3_repmt.harness.stages:curve_callback",
        "_signals_raise_interrupt": "sb3_repmt.harness.workers:signals_raise_interrupt",
        "_worker_init": "sb3_repmt.harness.workers:worker_init",
    },
)
