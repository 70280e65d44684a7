"""The 1.0 import paths of the names that moved to the experiment harness (sb3_repmt.harness):
each still gives the same object, with a DeprecationWarning that names its new path."""

from __future__ import annotations

import importlib
import re
import warnings

import pytest

from sb3_repmt import _moved

# (1.0 module, a name it had, the module the name lives in now, its name there)
MOVED = [
    ("sb3_repmt.protocol", "ProtocolConfig", "sb3_repmt.harness.protocol", "ProtocolConfig"),
    ("sb3_repmt.protocol", "write_json", "sb3_repmt.harness.protocol", "write_json"),
    ("sb3_repmt.reproduce", "run_protocol", "sb3_repmt.harness.reproduce", "run_protocol"),
    ("sb3_repmt.reproduce", "ProtocolConfig", "sb3_repmt.harness.reproduce", "ProtocolConfig"),
    (
        "sb3_repmt.reproduce",
        "ProtocolInterrupted",
        "sb3_repmt.harness.reproduce",
        "ProtocolInterrupted",
    ),
    ("sb3_repmt.reproduce", "run_one", "sb3_repmt.harness.reproduce", "run_one"),
    ("sb3_repmt.reproduce", "fine_tune_stage", "sb3_repmt.harness.reproduce", "fine_tune_stage"),
    (
        "sb3_repmt.reproduce",
        "FINETUNE_SEED_OFFSET",
        "sb3_repmt.harness.stages",
        "FINETUNE_SEED_OFFSET",
    ),
    ("sb3_repmt.reproduce", "check_main_guard", "sb3_repmt.harness.reproduce", "check_main_guard"),
    # the private helpers the 1.0 benchmark scripts imported
    ("sb3_repmt.reproduce", "_worker_init", "sb3_repmt.harness.workers", "worker_init"),
    (
        "sb3_repmt.reproduce",
        "_signals_raise_interrupt",
        "sb3_repmt.harness.workers",
        "signals_raise_interrupt",
    ),
    ("sb3_repmt.report", "merge_reports", "sb3_repmt.harness.report", "merge_reports"),
    ("sb3_repmt.report", "iqm_interval", "sb3_repmt.harness.report", "iqm_interval"),
    ("sb3_repmt.report_figures", "task_family", "sb3_repmt.harness.report_figures", "task_family"),
    ("sb3_repmt.evaluation", "evaluate", "sb3_repmt.harness.evaluation", "evaluate_quad_suites"),
    ("sb3_repmt.evaluation", "value_estimates", "sb3_repmt.harness.evaluation", "value_estimates"),
    ("sb3_repmt.evaluation", "load_model", "sb3_repmt.algorithms", "load_model"),
    ("sb3_repmt.evaluation", "detect_algorithm", "sb3_repmt.algorithms", "detect_algorithm"),
    ("sb3_repmt.evaluation", "algorithm_classes", "sb3_repmt.algorithms", "algorithm_classes"),
    (
        "sb3_repmt.common.checkpoint",
        "save_checkpoint",
        "sb3_repmt.harness.checkpoint",
        "save_checkpoint",
    ),
    ("sb3_repmt.cli", "main", "sb3_repmt.harness.cli", "main"),
    ("sb3_repmt.cli", "build_parser", "sb3_repmt.harness.cli", "build_parser"),
    ("sb3_repmt.cli", "cmd_reproduce", "sb3_repmt.harness.cli", "cmd_reproduce"),
    ("sb3_repmt", "evaluate", "sb3_repmt.harness.evaluation", "evaluate_quad_suites"),
]


@pytest.mark.parametrize(("old", "name", "new", "new_name"), MOVED)
def test_a_moved_name_warns_with_its_new_path_and_is_the_same_object(old, name, new, new_name):
    module = importlib.import_module(old)
    with pytest.warns(DeprecationWarning) as caught:
        value = getattr(module, name)
    assert value is getattr(importlib.import_module(new), new_name)
    (warning,) = [w for w in caught if w.category is DeprecationWarning]
    assert str(warning.message).startswith(f"{old}.{name} moved to {new}.{new_name};")
    assert warning.filename == __file__  # it points at the line that asked for the old name


def test_the_from_import_form_warns_too():
    with pytest.warns(DeprecationWarning, match=r"sb3_repmt\.harness\.reproduce\.run_protocol"):
        from sb3_repmt.reproduce import run_protocol
    from sb3_repmt.harness.reproduce import run_protocol as new

    assert run_protocol is new


def test_importing_a_shim_alone_warns_nothing_and_an_unknown_name_is_an_attribute_error():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        shim = importlib.import_module("sb3_repmt.report")
        with pytest.raises(
            AttributeError, match=re.escape("'sb3_repmt.report' has no attribute 'nothing'")
        ):
            shim.nothing  # noqa: B018
        with pytest.raises(AttributeError):
            shim.__wrapped__  # noqa: B018  (the import system's look-ups are not moved names)
    assert {"merge_reports", "write_report"} <= set(dir(shim))


def test_a_shim_gives_the_new_modules_all_and_a_moved_names_module_only_its_names():
    shim = importlib.import_module("sb3_repmt.reproduce")
    with pytest.warns(DeprecationWarning):
        names = shim.__all__
    from sb3_repmt.harness import reproduce

    assert names == reproduce.__all__ and "run_protocol" in names
    getattr_ = _moved.moved_names("pkg.old", {"a": "sb3_repmt.harness.protocol:ENV_ID"})
    with pytest.warns(DeprecationWarning, match=r"pkg\.old\.a moved to .*protocol\.ENV_ID"):
        assert getattr_("a") == "MultiTaskQuad-v0"
    with pytest.raises(AttributeError, match=re.escape("'pkg.old' has no attribute 'b'")):
        getattr_("b")


def test_the_package_no_longer_lists_evaluate_but_keeps_its_other_names():
    import sb3_repmt

    assert "evaluate" not in sb3_repmt.__all__
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert sb3_repmt.load_model is importlib.import_module("sb3_repmt.algorithms").load_model
