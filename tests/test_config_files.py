"""Configuration text is read as data: no yaml Python tags, no code in policy_kwargs."""

import pytest
import torch as th
from torch import nn

from sb3_repmt.hyperparams.reader import (
    UnsafeConfigError,
    read_zoo_config,
    safe_load_yaml,
    safe_policy_kwargs,
)
from sb3_repmt.zoo import HYPERPARAMS_DIR, model_settings


def test_the_shipped_and_common_policy_kwargs_evaluate():
    assert safe_policy_kwargs("dict(net_arch=[256, 256], feature_dim=64)") == {
        "net_arch": [256, 256],
        "feature_dim": 64,
    }
    kwargs = safe_policy_kwargs(
        "dict(activation_fn=nn.ReLU, optimizer_class=th.optim.Adam, log_std_init=-3, "
        "net_arch=dict(pi=[64], qf=[400, 300]), optimizer_kwargs={'eps': 1e-5 * 2}, n=2**8)"
    )
    assert kwargs["activation_fn"] is nn.ReLU and kwargs["optimizer_class"] is th.optim.Adam
    assert kwargs["net_arch"] == {"pi": [64], "qf": [400, 300]} and kwargs["n"] == 256
    assert kwargs["log_std_init"] == -3 and kwargs["optimizer_kwargs"]["eps"] == 2e-5
    for path in HYPERPARAMS_DIR.glob("*.yml"):  # every shipped file goes through the reader
        algo, finetune = path.stem.removesuffix("_finetune"), path.stem.endswith("_finetune")
        assert isinstance(model_settings(algo, finetune=finetune)["model_kwargs"], dict)


@pytest.mark.parametrize(
    "text, reason",
    [
        ("__import__('os').system('touch pwned')", "call"),
        ("dict(x=open('f'))", "call"),
        ("dict(**{'a': 1})", "unpacking"),
        ("dict(a=th.load)", "not a network module"),
        ("dict(a=nn.Module.__subclasses__)", "not allowed"),
        ("dict(a=os.system)", "not allowed"),
        ("dict(a=[x for x in range(3)])", "not allowed"),
        ("dict(a=lambda: 1)", "not allowed"),
        ("dict(a=10**10**10)", "too large"),
        ("[1, 2]", "must give a dict"),
        ("dict(a=", "not a Python expression"),
    ],
)
def test_anything_else_is_refused_naming_the_key(text, reason):
    with pytest.raises(UnsafeConfigError, match=reason) as error:
        safe_policy_kwargs(text, "my.yml: MultiTaskQuad-v0: policy_kwargs")
    assert str(error.value).startswith("my.yml: MultiTaskQuad-v0: policy_kwargs")


def test_yaml_python_tags_are_refused(tmp_path):
    marker = tmp_path / "pwned"
    text = f"env_kwargs: !!python/object/apply:os.system ['touch {marker}']\n"
    with pytest.raises(UnsafeConfigError, match="never Python objects"):
        safe_load_yaml(text, "config.yml")
    assert not marker.exists()
    # What rl-zoo3 writes (an OrderedDict of pairs, tuples) is read.
    zoo = tmp_path / "config.yml"
    zoo.write_text(
        "!!python/object/apply:collections.OrderedDict\n"
        "- - - batch_size\n    - 256\n  - - env_kwargs\n    - task_set: ood\n"
        "  - - train_freq\n    - !!python/tuple [1, step]\n"
    )
    assert read_zoo_config(zoo) == {
        "batch_size": 256,
        "env_kwargs": {"task_set": "ood"},
        "train_freq": (1, "step"),
    }
