"""The shared networks of RepMT-SAC and CTRL-SAC (``sb3_repmt.common.policies``): the critic
linear in phi, mu, and the policy base that builds them and their optimizers."""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC

from sb3_repmt.common.networks import EnsembleLinear
from sb3_repmt.common.policies import MU_OUTPUT_INIT_SCALE
from sb3_repmt.ctrl_sac.policies import CTRLPolicy
from sb3_repmt.repmt_sac.policies import RepMTPolicy

BOX = spaces.Box(-np.inf, np.inf, (4,), np.float32)
DICT = spaces.Dict(
    {
        "state": spaces.Box(-np.inf, np.inf, (4,), np.float32),
        "task": spaces.Box(-np.inf, np.inf, (2,), np.float32),
        "reference": spaces.Box(-np.inf, np.inf, (2,), np.float32),
    }
)
ACTIONS = spaces.Box(-1.0, 1.0, (2,), np.float32)
# The toy layout's task key (as MultiTaskQuad-v0's, and the default).
KEYS = dict(task_keys=("task",))


def constant(_: float) -> float:
    return 1e-3


def batch(size: int = 8, seed: int = 0) -> tuple[dict[str, th.Tensor], th.Tensor]:
    """A batch of Dict observations (tasks repeated, as in a multi-task buffer) and actions."""
    rng = np.random.default_rng(seed)
    obs = {
        "state": th.as_tensor(rng.normal(size=(size, 4)), dtype=th.float32),
        "task": th.as_tensor(np.repeat(rng.normal(size=(2, 2)), size // 2, 0), dtype=th.float32),
        "reference": th.as_tensor(rng.normal(size=(size, 2)), dtype=th.float32),
    }
    return obs, th.as_tensor(rng.uniform(-1, 1, (size, 2)), dtype=th.float32)


@pytest.mark.parametrize("independent_phi", [True, False])
def test_q_values_are_inner_products_of_phi_and_the_heads(independent_phi):
    """Each Q_i is <phi_i, w_i> + b_i: recomputed from phi and w by hand."""
    policy = RepMTPolicy(
        DICT,
        ACTIONS,
        constant,
        net_arch=[16],
        feature_dim=8,
        independent_phi=independent_phi,
        **KEYS,
    )
    obs, actions = batch()
    phi = policy.critic.phi(obs, actions)
    assert phi.shape == ((2 if independent_phi else 1), 8, 8)
    q = policy.critic(obs, actions)
    for i, (w_i, b_i) in enumerate(policy.critic.w(obs)):
        phi_i = phi[i if independent_phi else 0]
        assert th.allclose(q[i], (phi_i * w_i).sum(1, keepdim=True) + b_i, atol=1e-6)
    assert isinstance(policy.critic.phi_net[0], EnsembleLinear) is independent_phi


def test_phi_sees_the_state_keys_and_the_heads_only_the_task():
    """Changing the task changes w but not phi; changing the state changes phi but not w."""
    policy = RepMTPolicy(DICT, ACTIONS, constant, net_arch=[16], feature_dim=8, **KEYS)
    obs, actions = batch()
    other_task = {**obs, "task": obs["task"] + 1.0}
    other_state = {**obs, "state": obs["state"] + 1.0}
    critic = policy.critic
    assert th.equal(critic.phi(obs, actions), critic.phi(other_task, actions))
    assert not th.equal(critic.w(obs)[0][0], critic.w(other_task)[0][0])
    assert not th.equal(critic.phi(obs, actions), critic.phi(other_state, actions))
    assert th.equal(critic.w(obs)[0][0], critic.w(other_state)[0][0])


def test_one_key_may_be_given_as_a_string():
    """``task_keys="task"`` names the key "task" (as ``state_keys="state"`` does), not letters."""
    policy = RepMTPolicy(
        DICT, ACTIONS, constant, net_arch=[16], feature_dim=8, state_keys="state", task_keys="task"
    )
    assert policy.task_keys == ("task",)
    assert policy.critic.task_input.keys == ("task",)


def test_heads_once_per_task_give_the_same_values_as_per_row():
    """The heads run once per distinct task of a batch: the same values as on every row."""
    policy = RepMTPolicy(DICT, ACTIONS, constant, net_arch=[16], feature_dim=8, **KEYS)
    obs, _ = batch(size=16)
    for head, (w_i, b_i) in zip(policy.critic.w_heads, policy.critic.w(obs), strict=True):
        w_rows, b_rows = head(obs["task"])
        assert th.allclose(w_i, w_rows) and th.allclose(b_i, b_rows)


def test_ctrl_heads_are_task_agnostic_and_phi_sees_everything():
    """CTRL-SAC: one constant head per critic; phi reads the whole observation (Box too)."""
    for space, dim in ((DICT, 8), (BOX, 4)):
        policy = CTRLPolicy(space, ACTIONS, constant, net_arch=[16], feature_dim=8)
        assert policy.critic.phi_input.output_dim == dim
        assert [tuple(w.shape) for w, _ in policy.critic.w({})] == [(1, 8), (1, 8)]
        assert policy.critic.n_phi == 1  # CTRL's own form: one shared phi


def test_mu_starts_near_zero_and_has_phi_s_widths():
    """mu's output layer starts scaled down (logits <phi, mu> near 0) and mirrors phi's widths."""
    policy = RepMTPolicy(DICT, ACTIONS, constant, net_arch=[32, 16], feature_dim=8, **KEYS)
    linears = [m for m in policy.mu.mu_net if isinstance(m, th.nn.Linear)]
    assert [m.out_features for m in linears] == [32, 16, 8]
    assert linears[-1].weight.abs().max() < 3 * MU_OUTPUT_INIT_SCALE
    assert th.count_nonzero(linears[-1].bias) == 0
    obs, _ = batch()
    assert policy.mu(obs).abs().max() < 0.1


def test_optimizers_split_the_heads_from_the_representation():
    """critic.optimizer holds the heads w only; representation_optimizer phi and mu; the target
    critic starts equal to the critic and stays in eval mode."""
    policy = RepMTPolicy(DICT, ACTIONS, constant, net_arch=[16], feature_dim=8, **KEYS)

    def ids(optimizer: th.optim.Optimizer) -> set[int]:
        return {id(p) for group in optimizer.param_groups for p in group["params"]}

    heads = {id(p) for p in policy.critic.w_heads.parameters()}
    representation = {id(p) for p in (*policy.critic.phi_net.parameters(), *policy.mu.parameters())}
    assert ids(policy.critic.optimizer) == heads
    assert ids(policy.representation_optimizer) == representation
    assert policy.representation_modules() == [policy.critic.phi_net, policy.mu]
    for key, value in policy.critic.state_dict().items():
        assert th.equal(value, policy.critic_target.state_dict()[key])
    assert not policy.critic_target.training


def test_constructor_parameters_rebuild_the_same_policy():
    """What SB3 saves of a policy (its constructor parameters) builds an equal one."""
    policy = RepMTPolicy(
        DICT, ACTIONS, constant, net_arch=[16], feature_dim=8, state_keys=("state",), **KEYS
    )
    params = policy._get_constructor_parameters()
    assert params["state_keys"] == ("state",) and params["task_keys"] == ("task",)
    assert params["feature_dim"] == 8 and params["independent_phi"] is True
    rebuilt = RepMTPolicy(**params)
    assert rebuilt.critic.phi_input.output_dim == policy.critic.phi_input.output_dim == 4


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(feature_dim=0), "feature_dim"),
        (dict(n_critics=0), "n_critics"),
        (dict(net_arch=[16, -1]), "net_arch"),
        (dict(state_keys=("velocity",)), "velocity"),
        (dict(task_keys=()), "task_keys"),
        (dict(state_block_dim=8), "state_block_dim"),
    ],
)
def test_bad_policy_arguments_name_what_was_wrong(kwargs, message):
    """Bad or removed policy arguments raise an error that names them."""
    with pytest.raises((ValueError, TypeError), match=message):
        RepMTPolicy(DICT, ACTIONS, constant, net_arch=[16], **{**KEYS, **kwargs})


def test_repmt_policy_needs_a_dict_observation():
    """A Box observation cannot be split into state and task: one line naming the wrappers
    that make one, and CTRLSAC, which takes it as it is."""
    for kwargs in ({}, KEYS):
        with pytest.raises(ValueError, match=r"spaces\.Dict") as error:
            RepMTPolicy(BOX, ACTIONS, constant, **kwargs)
        message = str(error.value)
        assert "\n" not in message
        for name in ("FlatToMultiTask", "TaskDescriptorWrapper", "CTRLSAC"):
            assert name in message


def test_an_observation_part_the_networks_cannot_take_gets_one_line_and_discrete_is_encoded():
    """A nested Dict or a Text part is refused by the policies and by the algorithms (before
    SB3 wraps the env), naming the part and the accepted spaces; a Discrete part is one-hot
    encoded, as SB3's own policies do."""
    from toy_envs import PointMassTasks

    from sb3_repmt import CTRLSAC, RepMTSAC

    for bad, shown in ((spaces.Dict({"a": BOX}), "Dict"), (spaces.Text(5), "Text")):
        space = spaces.Dict({**DICT.spaces, "mode": bad})
        for policy_class, keys in ((RepMTPolicy, KEYS), (CTRLPolicy, {})):
            with pytest.raises(ValueError, match=rf"part 'mode' is {shown}.*accepted: Box") as e:
                policy_class(space, ACTIONS, constant, net_arch=[16], feature_dim=8, **keys)
            assert "\n" not in str(e.value)
        env = PointMassTasks()
        env.observation_space = spaces.Dict({**env.observation_space.spaces, "mode": bad})
        for algorithm in (RepMTSAC, CTRLSAC):
            with pytest.raises(ValueError, match=rf"{algorithm.__name__}: .*part 'mode'"):
                algorithm(env)
            # what SB3's SAC raises for a nested Dict, so code written for SB3 catches it too
            with pytest.raises(NotImplementedError, match=r"part 'mode'"):
                algorithm(env)
        if shown == "Dict":
            with pytest.raises(NotImplementedError, match="Nested observation spaces"):
                SAC("MultiInputPolicy", env)
    with_mode = spaces.Dict({**DICT.spaces, "mode": spaces.Discrete(3)})
    policy = RepMTPolicy(with_mode, ACTIONS, constant, net_arch=[16], feature_dim=8, **KEYS)
    obs, _ = batch()
    modes = th.tensor([0, 1, 2, 0, 1, 2, 0, 1])
    obs["mode"] = modes.float()
    assert policy.state_keys == ("mode", "reference", "state")
    phi_input = policy.critic.phi_input(obs)
    assert phi_input.shape == (8, 3 + 2 + 4)
    assert th.equal(phi_input[:, :3], th.eye(3)[modes])


def test_an_image_among_phis_inputs_is_refused_where_sac_scales_it_for_its_actor():
    """SAC takes an image part and divides it by 255 for its networks; phi, mu and w would take
    it flattened and unscaled, so an image among their keys is refused in one line, and one left
    to the actor alone is scaled as SAC's."""
    from stable_baselines3.common.torch_layers import NatureCNN
    from toy_envs import PointMassTasks

    from sb3_repmt import CTRLSAC, RepMTSAC

    image = spaces.Box(0, 255, (3, 36, 36), np.uint8)
    env = PointMassTasks()
    env.observation_space = spaces.Dict({**env.observation_space.spaces, "camera": image})
    sac = SAC("MultiInputPolicy", env, buffer_size=10, device="cpu")
    assert sac.policy.normalize_images
    assert isinstance(sac.policy.actor.features_extractor.extractors["camera"], NatureCNN)
    for algorithm in (RepMTSAC, CTRLSAC):
        pattern = r"Policy: the observation part 'camera' \(policy_kwargs\['state_keys'\]\) is an "
        with pytest.raises(ValueError, match=pattern + r"image, .*scales by 1/255") as error:
            algorithm(env, buffer_size=10, device="cpu")
        assert "\n" not in str(error.value)
    with pytest.raises(ValueError, match=r"'camera' \(policy_kwargs\['task_keys'\]\) is an image"):
        RepMTPolicy(
            env.observation_space, ACTIONS, constant, state_keys="state", task_keys="camera"
        )

    # left out of phi's keys, the image reaches the actor only, scaled as SAC's actor scales it
    keys = dict(state_keys=("reference", "state"), task_keys=("task",))
    model = RepMTSAC(env, buffer_size=10, device="cpu", policy_kwargs=keys)
    actor = model.policy.actor
    assert isinstance(actor.features_extractor.extractors["camera"], NatureCNN)
    assert actor.normalize_images and sac.policy.actor.normalize_images  # both divide by 255
    assert "camera" not in model.policy.critic.phi_input.keys
    # normalize_images=False: no network scales the image, and phi may take it
    CTRLSAC(env, buffer_size=10, device="cpu", policy_kwargs=dict(normalize_images=False))


def test_the_default_task_key_is_task_and_without_it_the_error_names_the_env_s_keys():
    """task_keys=None is the key "task"; an observation without one gets one line that lists
    its keys and says what to pass."""
    policy = RepMTPolicy(DICT, ACTIONS, constant, net_arch=[16], feature_dim=8)
    assert policy.task_keys == ("task",) and policy.state_keys == ("reference", "state")
    no_task = spaces.Dict({"goal": DICT["task"], "state": DICT["state"]})
    with pytest.raises(ValueError, match=r"no key 'task', the default task key") as error:
        RepMTPolicy(no_task, ACTIONS, constant, net_arch=[16], feature_dim=8)
    message = str(error.value)
    assert "\n" not in message
    assert "['goal', 'state']" in message
    assert "policy_kwargs=dict(task_keys=(...))" in message


def test_state_keys_none_are_every_key_that_is_not_a_task_key():
    """state_keys=None: phi and mu see every other key, sorted, whatever the order of the
    env's dict; keys given are kept in the order given."""
    policy = RepMTPolicy(DICT, ACTIONS, constant, net_arch=[16], feature_dim=8, **KEYS)
    assert policy.state_keys == ("reference", "state")
    assert policy.critic.phi_input.keys == policy.mu.mu_input.keys == ("reference", "state")
    assert policy.critic.phi_input.output_dim == 6  # reference (2) + state (4), not the task
    assert policy._get_constructor_parameters()["state_keys"] == ("reference", "state")
    # the same keys for a space that keeps another order (an OrderedDict is not sorted)
    boxes = {key: DICT[key] for key in ("task", "state", "reference")}
    unsorted = spaces.Dict(OrderedDict(boxes))
    assert list(unsorted.spaces) == ["task", "state", "reference"]
    other = RepMTPolicy(unsorted, ACTIONS, constant, net_arch=[16], feature_dim=8, **KEYS)
    assert other.state_keys == ("reference", "state")
    # several task keys leave the rest; explicit keys keep their order
    two = RepMTPolicy(DICT, ACTIONS, constant, task_keys=("task", "reference"), net_arch=[16])
    assert two.state_keys == ("state",) and two.task_keys == ("task", "reference")
    given = RepMTPolicy(DICT, ACTIONS, constant, state_keys=("state", "reference"), **KEYS)
    assert given.state_keys == ("state", "reference")


def test_every_key_a_task_key_leaves_phi_no_state():
    with pytest.raises(ValueError, match=r"phi and mu would see no state") as error:
        RepMTPolicy(DICT, ACTIONS, constant, task_keys=("reference", "state", "task"))
    assert "\n" not in str(error.value)
