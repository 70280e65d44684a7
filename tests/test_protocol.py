"""sb3_repmt.harness.protocol: the protocol's config (budgets, seeds, runs, validation), the layout
of its folder, and the atomic JSON files the resume logic trusts, bad input included."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sb3_repmt import algorithms
from sb3_repmt.harness.protocol import (
    ENV_ID,
    METRICS_KEYS,
    PATHS_FILE,
    ProtocolConfig,
    atomic_write,
    read_json,
    run_dir,
    write_json,
)

# The warm-ups the stubbed yaml files give every method (pretraining, fine-tuning).
WARMUP = {"pretrain": 200, "finetune": 100}


@pytest.fixture
def settings_calls(monkeypatch: pytest.MonkeyPatch) -> list[tuple[Any, ...]]:
    """``model_settings`` replaced by a stub with fixed warm-ups (validation reads no yaml);
    the list records its calls."""
    calls: list[tuple[Any, ...]] = []

    def model_settings(
        method: str, env_id: str, finetune: bool = False, conf_dir: str | None = None
    ) -> dict[str, Any]:
        calls.append((method, env_id, finetune, conf_dir))
        stage = "finetune" if finetune else "pretrain"
        return {"model_kwargs": {"learning_starts": WARMUP[stage]}}

    monkeypatch.setattr("sb3_repmt.zoo.model_settings", model_settings)
    return calls


def test_defaults_are_the_papers_budget() -> None:
    """The defaults: every registered method, 5 seeds, 250k pretraining and 10% of it for
    fine-tuning, yaml warm-ups, shipped hyperparameters; each config has its own method list."""
    config = ProtocolConfig(out="results")
    assert config.methods == algorithms.names()
    assert config.seeds == 5 and config.seed_list() == [0, 1, 2, 3, 4]
    assert (config.pretrain_steps, config.finetune_steps) == (250_000, 25_000)
    assert (config.eval_every, config.finetune_eval_every) == (10_000, 2_500)
    assert config.episodes_per_task == 2 and config.workers == 2
    assert config.pretrain_learning_starts is None and config.finetune_learning_starts is None
    assert config.conf_dir is None and config.checkpoint_every == 25_000
    config.methods.append("sac")
    assert ProtocolConfig(out="results").methods == algorithms.names()


def test_smoke_is_a_tiny_budget_that_takes_overrides() -> None:
    """``smoke`` shrinks every budget to one seed and a few hundred steps; overrides win over
    its values and reach the other fields."""
    config = ProtocolConfig.smoke("out")
    assert config.out == "out" and config.seed_list() == [0]
    assert (config.pretrain_steps, config.finetune_steps) == (800, 400)
    assert (config.eval_every, config.finetune_eval_every) == (400, 200)
    assert (config.pretrain_learning_starts, config.finetune_learning_starts) == (200, 100)
    assert config.episodes_per_task == 1
    assert config.methods == algorithms.names() and config.workers == 2
    custom = ProtocolConfig.smoke("out", seeds=3, workers=1, methods=["sac"])
    assert (custom.seed_list(), custom.workers, custom.methods) == ([0, 1, 2], 1, ["sac"])
    assert custom.pretrain_steps == 800


def test_runs_go_method_by_method_over_the_seeds() -> None:
    """``runs`` lists every (method, seed), seeds inner, in the given orders; an explicit
    seed list (or tuple) is kept as given."""
    config = ProtocolConfig(out="o", methods=["tqc", "sac"], seeds=2)
    assert config.runs() == [("tqc", 0), ("tqc", 1), ("sac", 0), ("sac", 1)]
    assert ProtocolConfig(out="o", methods=["sac"], seeds=(9, 4)).runs() == [("sac", 9), ("sac", 4)]


def test_explicit_learning_starts_win_even_when_zero() -> None:
    """A warm-up of 0 given in the config replaces the yaml's (it is not "unset")."""
    settings = {"model_kwargs": {"learning_starts": 500}}
    config = ProtocolConfig(out="o", pretrain_learning_starts=0, finetune_learning_starts=0)
    assert config.pretrain_warmup(settings) == config.finetune_warmup(settings) == 0


def test_a_config_survives_its_json_file() -> None:
    """The config written as JSON (``config.json``) reads back into an equal config."""
    config = ProtocolConfig.smoke("out", methods=["sac", "tqc"], seeds=[2, 5], conf_dir="conf")
    text = json.dumps(dataclasses.asdict(config))
    assert ProtocolConfig(**json.loads(text)) == config


def test_validate_accepts_good_configs_and_reads_every_stage_settings(
    tmp_path: Path, settings_calls: list[tuple[Any, ...]]
) -> None:
    """A runnable config passes: a missing ``out`` folder, an existing one, seed 0 in a list,
    numpy integers (a numpy seed count then lists its runs), no checkpoints; each method's
    pretraining and fine-tuning settings are read for the protocol's env, from ``conf_dir``."""
    conf = tmp_path / "conf"
    conf.mkdir()
    ProtocolConfig.smoke(
        str(tmp_path / "new"), methods=["sac", "tqc"], conf_dir=str(conf)
    ).validate()
    assert settings_calls == [
        ("sac", ENV_ID, False, str(conf)),
        ("sac", ENV_ID, True, str(conf)),
        ("tqc", ENV_ID, False, str(conf)),
        ("tqc", ENV_ID, True, str(conf)),
    ]
    for config in (
        ProtocolConfig(out=str(tmp_path), seeds=[0, 3], checkpoint_every=0),
        ProtocolConfig(out=str(tmp_path), seeds=np.int64(2), workers=np.int32(1)),
        ProtocolConfig(out=str(tmp_path), pretrain_steps=201, finetune_steps=101),
    ):
        config.validate()
        assert config.runs()  # what validate accepts, the runner can list
    numpy_seeds = ProtocolConfig(out="o", methods=["sac"], seeds=np.int64(2))
    assert numpy_seeds.runs() == [("sac", 0), ("sac", 1)]


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"methods": []}, r"methods must be a non-empty list of names, got \[\]"),
        ({"methods": "sac"}, r"methods must be a non-empty list of names, got 'sac'"),
        ({"methods": ["sac", "ppo"]}, r"unknown method\(s\) \['ppo'\]; accepted: \['repmt_sac'"),
        (
            {"methods": ["sac", "tqc", "sac"]},
            r"methods \['sac', 'tqc', 'sac'\] name a method twice",
        ),
        ({"seeds": 0}, r"seeds must be an integer >= 1, got 0"),
        ({"seeds": "3"}, r"seeds must be an integer >= 1, got '3'"),
        ({"seeds": [1, -2]}, r"every seed must be an integer >= 0, got -2"),
        ({"seeds": [1, True]}, r"every seed must be an integer >= 0, got True"),
        ({"seeds": [4, 4]}, r"seeds \[4, 4\] must be a non-empty list of distinct seeds"),
        ({"eval_every": 0}, r"eval_every must be an integer >= 1, got 0"),
        ({"finetune_steps": 1e4}, r"finetune_steps must be an integer >= 1, got 10000.0"),
        ({"pretrain_learning_starts": -1}, r"pretrain_learning_starts must be an integer >= 0"),
        ({"finetune_learning_starts": 0.5}, r"finetune_learning_starts must be an integer >= 0"),
        ({"checkpoint_every": -1}, r"checkpoint_every must be an integer >= 0, got -1"),
        ({"pretrain_steps": 200}, r"pretrain_steps 200 is not more than sac's pretrain warm-up"),
        ({"finetune_steps": 100}, r"finetune_steps 100 .*\(learning_starts 100\).* no update"),
    ],
)
def test_validate_names_what_cannot_run(
    tmp_path: Path,
    settings_calls: list[tuple[Any, ...]],
    overrides: dict[str, Any],
    message: str,
) -> None:
    """Each bad field raises ValueError naming the field (or the stage) and the bad value."""
    settings: dict[str, Any] = {"methods": ["sac"], "pretrain_steps": 800, "finetune_steps": 400}
    config = ProtocolConfig(out=str(tmp_path), **{**settings, **overrides})
    with pytest.raises(ValueError, match=message):
        config.validate()


def test_validate_refuses_folders_that_are_not_folders(
    tmp_path: Path, settings_calls: list[tuple[Any, ...]]
) -> None:
    """An ``out`` that is a file, or a ``conf_dir`` that is missing or a file, is refused by
    name, before any yaml is read."""
    file = tmp_path / "file"
    file.write_text("")
    with pytest.raises(ValueError, match=r"out '.*file' is a file, not a folder"):
        ProtocolConfig(out=str(file)).validate()
    for conf_dir in (tmp_path / "missing", file):
        with pytest.raises(ValueError, match=rf"conf_dir '{conf_dir}' is not a folder"):
            ProtocolConfig(out=str(tmp_path), conf_dir=str(conf_dir)).validate()
    assert settings_calls == []


def test_run_folders_are_named_method_seed_and_parse_back(tmp_path: Path) -> None:
    """A run's folder is ``<out>/runs/<method>_seed<seed>``, from a config or the out folder
    (str or Path); its name splits back into the method (underscores and all) and the seed."""
    config = ProtocolConfig(out=str(tmp_path))
    assert run_dir(config, "repmt_sac", 3) == tmp_path / "runs" / "repmt_sac_seed3"
    assert run_dir(str(tmp_path), "sac", 0) == run_dir(tmp_path, "sac", 0)
    assert run_dir(tmp_path, "sac", 0) == tmp_path / "runs" / "sac_seed0"
    for method, seed in ProtocolConfig(out="o", seeds=[0, 12]).runs():
        name, _, number = run_dir("o", method, seed).name.rpartition("_seed")
        assert (name, int(number)) == (method, seed)


def test_layout_constants() -> None:
    """The protocol's env, the keys a finished run's metrics need, the OOD paths' file."""
    assert ENV_ID == "MultiTaskQuad-v0"
    assert METRICS_KEYS == ("method", "seed", "source", "id", "ood_before", "ood_after")
    assert PATHS_FILE == "ood_after_paths.npz"


def test_atomic_write_renames_a_file_written_beside(tmp_path: Path) -> None:
    """``write`` gets a hidden file in the same folder with the same suffix; after the call only
    ``path`` exists, with what was written (numpy's ``savez`` adds no second suffix)."""
    seen: list[Path] = []

    def write(tmp: Path) -> None:
        seen.append(tmp)
        np.savez(tmp, a=np.arange(3))

    path = tmp_path / PATHS_FILE
    atomic_write(path, write)
    (tmp,) = seen
    assert tmp.parent == tmp_path and tmp.suffix == ".npz" and tmp.name.startswith(".")
    assert tmp != path
    assert [p.name for p in tmp_path.iterdir()] == [PATHS_FILE]
    np.testing.assert_array_equal(np.load(path)["a"], [0, 1, 2])


def test_atomic_write_that_fails_keeps_the_old_file(tmp_path: Path) -> None:
    """A write that raises (half done) propagates, leaves the old file as it was and removes
    the partial file."""
    path = tmp_path / "metrics.json"
    path.write_text('{"old": 1}')

    def torn(tmp: Path) -> None:
        tmp.write_text('{"new": ')
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(path, torn)
    assert path.read_text() == '{"old": 1}'
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


def test_write_json_writes_strict_json_with_null_for_nan(tmp_path: Path) -> None:
    """NaN and infinities, nested in dicts, lists and tuples, are written as null, so that a
    strict JSON reader accepts the file; it reads back with ``read_json``."""
    path = tmp_path / "eval.json"
    data = {"a": float("nan"), "b": [1.5, float("inf"), (2, -float("inf"))], "c": {"d": "x"}}
    write_json(path, data)

    def refuse(constant: str) -> None:
        raise AssertionError(f"non-standard JSON constant {constant}")

    expected = {"a": None, "b": [1.5, None, [2, None]], "c": {"d": "x"}}
    assert json.loads(path.read_text(), parse_constant=refuse) == expected
    assert read_json(path, required=("a", "b")) == expected
    # Compact: no indentation and no spaces after the separators (results.json stays small).
    assert path.read_text() == '{"a":null,"b":[1.5,null,[2,null]],"c":{"d":"x"}}'


def test_write_json_of_unserialisable_data_leaves_the_old_file(tmp_path: Path) -> None:
    """Data that is not JSON raises TypeError naming its type before the file is touched."""
    path = tmp_path / "progress.json"
    write_json(path, {"steps": 1})
    with pytest.raises(TypeError, match="set is not JSON serializable"):
        write_json(path, {"steps": {2}})
    assert read_json(path) == {"steps": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["progress.json"]


def test_read_json_gives_none_for_files_it_cannot_trust(tmp_path: Path) -> None:
    """A missing file, a folder, a torn or non-UTF-8 file, JSON that is not an object, and an
    object that lacks a required key all read as None."""
    good = tmp_path / "good.json"
    good.write_text('{"method": "sac", "seed": 0}')
    assert read_json(good) == {"method": "sac", "seed": 0}
    assert read_json(good, required=("method", "seed")) == {"method": "sac", "seed": 0}
    assert read_json(good, required=METRICS_KEYS) is None
    files = {"torn.json": b'{"method": "sa', "list.json": b"[1, 2]", "bytes.json": b"\xff\xfe{"}
    for name, content in files.items():
        (tmp_path / name).write_bytes(content)
        assert read_json(tmp_path / name) is None, name
    assert read_json(tmp_path / "missing.json") is None
    assert read_json(tmp_path) is None
