"""The experiment harness: what measures the plugin, built on it.

The plugin (``sb3_repmt`` outside this package: the algorithms, their registry, the rl-zoo3
integration, the wrappers and the ``train``, ``finetune`` and ``enjoy`` commands) is what a user
trains with. This package is what the results pages were made with: the paper's protocol (its
configuration, :mod:`~sb3_repmt.harness.protocol`; its runner,
:mod:`~sb3_repmt.harness.reproduce`), the report (:mod:`~sb3_repmt.harness.report`, its figures
:mod:`~sb3_repmt.harness.report_figures`), the evaluation on the MultiTaskQuad suites
(:mod:`~sb3_repmt.harness.evaluation`), training checkpoints that resume bit for bit
(:mod:`~sb3_repmt.harness.checkpoint`), the panda-gym benchmark, the code of the scripts under
``benchmarks/``, and the ``sb3-repmt`` program (:mod:`~sb3_repmt.harness.cli`), which adds the
commands ``evaluate``, ``render``, ``push-to-hub``, ``reproduce`` and ``report`` to the plugin's.

The harness imports the plugin; the plugin never imports the harness (``tests/test_package.py``
checks it). Importing this package imports none of its modules.
"""
