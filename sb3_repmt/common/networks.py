"""Network building blocks shared by RepMT-SAC and CTRL-SAC.

``ObsKeys`` picks the observation keys a network sees (phi and mu see the state, w sees the task
descriptor); ``mlp`` builds the fully connected trunks, ``ensemble_mlp`` several independent
trunks evaluated as one batched network (one phi per twin critic).
"""

import itertools
from collections.abc import Sequence

import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_flattened_obs_dim, preprocess_obs
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn
from torch.nn import functional as F


def check_observation_keys(
    observation_space: spaces.Space,
    keys: Sequence[str],
    argument: str,
    owner: str,
) -> tuple[str, ...]:
    """
    Check that ``keys`` name sub-spaces of a Dict observation space (a clear error otherwise,
    for another kind of space too).

    :param observation_space: the observation space of the environment
    :param keys: the keys to look for
    :param argument: the ``policy_kwargs`` entry the keys came from (for the error message)
    :param owner: the class that needs the keys (for the error message)
    :return: the keys as a tuple
    """
    if isinstance(keys, str):
        keys = (keys,)
    keys = tuple(keys)
    if len(keys) == 0:
        raise ValueError(
            f"{owner}: policy_kwargs['{argument}'] must name at least one observation key"
        )
    if not isinstance(observation_space, spaces.Dict):
        raise ValueError(
            f"{owner}: policy_kwargs['{argument}'] selects keys of a Dict observation space; "
            f"got {type(observation_space).__name__}"
        )
    available = list(observation_space.spaces)
    missing = [key for key in keys if key not in observation_space.spaces]
    if missing:
        raise ValueError(
            f"{owner}: the observation keys {missing} given by policy_kwargs['{argument}'] "
            f"are not in the observation space. Available keys: {available}. "
            f"Pass policy_kwargs=dict({argument}=(...)) with keys of your environment."
        )
    return keys


class ObsKeys(nn.Module):
    """
    Select keys of an observation, preprocess them as SB3 does and concatenate them flat.

    :param observation_space: the observation space (Dict, or Box when ``keys`` is None)
    :param keys: the keys to select, in order; None selects the whole observation
    """

    def __init__(self, observation_space: spaces.Space, keys: Sequence[str] | None = None):
        super().__init__()
        if keys is None and isinstance(observation_space, spaces.Dict):
            keys = tuple(observation_space.spaces)
        self.keys = None if keys is None else tuple(keys)
        if self.keys is None:
            self._spaces: dict[str, spaces.Space] = {}
            self._whole_space = observation_space
            self.output_dim = get_flattened_obs_dim(observation_space)
        else:
            assert isinstance(observation_space, spaces.Dict)
            self._spaces = {key: observation_space[key] for key in self.keys}
            self.output_dim = sum(get_flattened_obs_dim(space) for space in self._spaces.values())

    def forward(self, obs: PyTorchObs) -> th.Tensor:
        if self.keys is None:
            assert isinstance(obs, th.Tensor)
            return preprocess_obs(obs, self._whole_space, normalize_images=False).flatten(1)  # type: ignore[union-attr]
        assert isinstance(obs, dict)
        parts = [
            preprocess_obs(obs[key], space, normalize_images=False).flatten(1)  # type: ignore[union-attr]
            for key, space in self._spaces.items()
        ]
        return parts[0] if len(parts) == 1 else th.cat(parts, dim=1)

    def extra_repr(self) -> str:
        return f"keys={self.keys}, output_dim={self.output_dim}"


def hidden_layers(widths: Sequence[int], activation_fn: type[nn.Module]) -> list[nn.Module]:
    """``Linear(widths[k], widths[k + 1])`` + activation for each consecutive pair of ``widths``
    (SB3's ``create_mlp`` without its output layer)."""
    layers: list[nn.Module] = []
    for width_in, width_out in itertools.pairwise(widths):
        layers.extend((nn.Linear(width_in, width_out), activation_fn()))
    return layers


def mlp(
    input_dim: int,
    output_dim: int,
    net_arch: Sequence[int],
    activation_fn: type[nn.Module] = nn.ReLU,
    output_module: nn.Module | None = None,
) -> nn.Sequential:
    """
    A fully connected network ``input_dim -> net_arch... -> output_dim``.

    :param input_dim: input size
    :param output_dim: output size
    :param net_arch: widths of the hidden layers
    :param activation_fn: activation after each hidden layer
    :param output_module: optional module applied to the output (e.g. LayerNorm, Tanh)
    :return: the network
    """
    widths = [input_dim, *net_arch]
    layers = hidden_layers(widths, activation_fn)
    layers.append(nn.Linear(widths[-1], output_dim))
    if output_module is not None:
        layers.append(output_module)
    return nn.Sequential(*layers)


def last_linear(net: nn.Sequential) -> nn.Linear:
    """The output layer of a network built by :func:`mlp`."""
    return [module for module in net if isinstance(module, nn.Linear)][-1]


class EnsembleLinear(nn.Module):
    """
    ``n`` independent linear layers evaluated as one batched matrix product.

    Input (B, in) (the same input for every member) or (n, B, in); output (n, B, out). Each
    member is initialised as ``nn.Linear`` would be, independently of the others.

    :param n: number of members
    :param in_features: input size
    :param out_features: output size
    """

    def __init__(self, n: int, in_features: int, out_features: int):
        super().__init__()
        self.n, self.in_features, self.out_features = n, in_features, out_features
        self.weight = nn.Parameter(th.empty(n, in_features, out_features))
        self.bias = nn.Parameter(th.empty(n, 1, out_features))
        for k in range(n):
            member = nn.Linear(in_features, out_features)
            with th.no_grad():
                self.weight[k].copy_(member.weight.T)
                self.bias[k, 0].copy_(member.bias)

    def forward(self, x: th.Tensor) -> th.Tensor:
        if x.dim() == 2:
            # One input for all members: a single (B, in) x (in, n * out) product.
            weight = self.weight.permute(1, 0, 2).reshape(self.in_features, -1)
            out = (x @ weight).view(x.shape[0], self.n, self.out_features).transpose(0, 1)
            return out + self.bias
        return th.baddbmm(self.bias, x, self.weight)

    def extra_repr(self) -> str:
        return f"n={self.n}, in_features={self.in_features}, out_features={self.out_features}"


class EnsembleLayerNorm(nn.Module):
    """LayerNorm over the last dimension with a separate affine map per ensemble member.

    :param n: number of members
    :param dim: normalised size
    """

    def __init__(self, n: int, dim: int):
        super().__init__()
        self.dim = dim
        self.weight = nn.Parameter(th.ones(n, 1, dim))
        self.bias = nn.Parameter(th.zeros(n, 1, dim))

    def forward(self, x: th.Tensor) -> th.Tensor:
        return F.layer_norm(x, (self.dim,)) * self.weight + self.bias


def ensemble_mlp(
    n: int,
    input_dim: int,
    output_dim: int,
    net_arch: Sequence[int],
    activation_fn: type[nn.Module] = nn.ReLU,
    layer_norm_output: bool = False,
) -> nn.Sequential:
    """
    ``n`` independent MLPs ``input_dim -> net_arch... -> output_dim`` as one batched network.

    The input is (B, input_dim) or (n, B, input_dim); the output (n, B, output_dim).

    :param n: number of members
    :param input_dim: input size
    :param output_dim: output size
    :param net_arch: widths of the hidden layers
    :param activation_fn: activation after each hidden layer
    :param layer_norm_output: LayerNorm the output (one affine map per member)
    :return: the network
    """
    widths = [input_dim, *net_arch]
    layers: list[nn.Module] = []
    for width_in, width_out in itertools.pairwise(widths):
        layers.extend((EnsembleLinear(n, width_in, width_out), activation_fn()))
    layers.append(EnsembleLinear(n, widths[-1], output_dim))
    if layer_norm_output:
        layers.append(EnsembleLayerNorm(n, output_dim))
    return nn.Sequential(*layers)


def unique_rows(x: th.Tensor, max_fraction: float = 0.5) -> tuple[th.Tensor, th.Tensor | None]:
    """
    The distinct rows of a batch, so that a network of them runs once per distinct row.

    A multi-task batch repeats a few task descriptors (MultiTaskQuad-v0's source set has three),
    and a network of the task alone then computes the same rows many times. Rows are told apart
    by a projection on a fixed vector (one 1-d ``unique``, much faster on CPU than
    ``th.unique(dim=0)``), and the result is checked exactly, so two different rows are never
    merged: if the projections collide, or more than ``max_fraction`` of the rows are distinct,
    there is nothing to gain and ``(x, None)`` is returned.

    :param x: a batch of shape (B, n)
    :param max_fraction: the largest share of distinct rows for which the rows are deduplicated
    :return: ``(rows, inverse)`` with ``rows[inverse]`` equal to ``x``, or ``(x, None)``
    """
    if x.dim() != 2 or x.shape[0] < 2:
        return x, None
    weights = th.linspace(1.0, 2.0, x.shape[1], dtype=th.float64, device=x.device)
    keys, inverse = th.unique(x.detach().double() @ weights, return_inverse=True)
    if keys.shape[0] > max_fraction * x.shape[0]:
        return x, None
    first = th.empty(keys.shape[0], dtype=th.long, device=x.device)
    first.scatter_(0, inverse, th.arange(x.shape[0], device=x.device))
    rows = x.index_select(0, first)
    if not th.equal(rows.index_select(0, inverse), x):  # a collision of the projections
        return x, None
    return rows, inverse


def expand_rows(x: th.Tensor, inverse: th.Tensor | None) -> th.Tensor:
    """The rows of a network's output on :func:`unique_rows`, copied back to every row of the
    batch (``x`` itself when ``inverse`` is None)."""
    return x if inverse is None else x.index_select(0, inverse)
