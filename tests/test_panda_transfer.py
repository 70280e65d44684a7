"""sb3_repmt.harness.panda_tasks and sb3_repmt.harness.panda_transfer (the benchmark): the goal
regions, the fixed suites, fixed-goal resets, the wrapper on PandaReachDense-v3, the push task's
goals and cube starts, the decision rule, and a tiny benchmark end to end (shared pretraining,
skip and resume, the report; the push task)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("panda_gym")

from sb3_repmt.harness import panda_tasks, panda_transfer

ROOT = Path(__file__).resolve().parents[1]


def inside(goals: np.ndarray, region: str) -> bool:
    low, high = panda_tasks.region_box(region)
    return bool(np.all(goals >= low - 1e-6) and np.all(goals <= high + 1e-6))


@pytest.fixture(scope="module")
def envs():
    made = {region: panda_tasks.make_env(region) for region in ("source", "ood")}
    yield made
    for env in made.values():
        env.close()


def test_the_regions_are_the_pre_registered_boxes():
    assert panda_tasks.REGIONS["source"] == ((-0.15, -0.15, 0.0), (0.15, -0.05, 0.3))
    assert panda_tasks.REGIONS["ood"] == ((-0.15, 0.05, 0.0), (0.15, 0.15, 0.3))
    with pytest.raises(ValueError, match=r"unknown goal region 'left'; accepted: \['default'"):
        panda_tasks.make_env("left")


@pytest.mark.parametrize("region", ["source", "ood"])
def test_sampled_goals_lie_in_the_region_and_repeat_with_the_seed(envs, region):
    env = envs[region]
    task = env.unwrapped.task
    low, high = panda_tasks.region_box(region)
    np.testing.assert_array_equal(task.goal_range_low, low)
    np.testing.assert_array_equal(task.goal_range_high, high)
    goals = []
    for i in range(30):
        observation, _ = env.reset(seed=7 if i == 0 else None)
        goals.append(observation["task"])
        np.testing.assert_allclose(task.goal, observation["task"], atol=1e-6)
    goals = np.array(goals)
    assert inside(goals, region)
    assert np.ptp(goals[:, 1]) > 0.03  # spread over the region, not one point
    # panda-gym's own sampler keeps to the region too
    assert inside(np.array([task._sample_goal() for _ in range(30)]), region)
    # the same seed, the same sequence of goals (panda-gym alone reseeds from the OS)
    again = [env.reset(seed=7)[0]["task"]] + [env.reset()[0]["task"] for _ in range(29)]
    np.testing.assert_array_equal(np.array(again), goals)


def test_the_suites_are_fixed_and_inside_their_regions():
    source, ood = panda_tasks.suite_goals("source"), panda_tasks.suite_goals("ood")
    assert source.shape == ood.shape == (10, 3)
    assert inside(source, "source") and inside(ood, "ood")
    np.testing.assert_array_equal(source, panda_tasks.suite_goals("source"))
    np.testing.assert_array_equal(panda_tasks.suite_goals("ood", 3), ood[:3])
    # the goals of seed 2024: a change of the seed or of the draw changes them
    np.testing.assert_allclose(source[0], [-0.1224496, -0.1413165, 0.2681992], atol=1e-6)
    np.testing.assert_allclose(ood[0], [-0.0218807, 0.1060079, 0.0415289], atol=1e-6)
    assert len({tuple(g) for g in np.vstack([source, ood])}) == 20
    with pytest.raises(ValueError, match="suite size must be an integer >= 1"):
        panda_tasks.suite_goals("ood", 0)


def test_a_reset_with_a_goal_places_the_goal_the_marker_and_the_observation(envs):
    env = envs["source"]
    base = env.unwrapped
    goal = panda_tasks.suite_goals("ood")[3]  # an OOD goal, on a source env
    observation, info = env.reset(options={"goal": goal})
    np.testing.assert_array_equal(observation["task"], goal.astype(np.float32))
    np.testing.assert_array_equal(base.task.goal, goal)
    np.testing.assert_allclose(base.sim.get_base_position("target"), goal, atol=1e-6)
    assert not info["is_success"]
    # the reward of the next step is minus the distance to that goal
    _, reward, _, _, _ = env.step(np.zeros(3, np.float32))
    assert reward == pytest.approx(-np.linalg.norm(base.task.get_achieved_goal() - goal), 1e-5)
    raw = panda_tasks.make_env("ood", multitask=False)
    observation, _ = raw.reset(options={"goal": goal})
    np.testing.assert_array_equal(observation["desired_goal"], goal.astype(np.float32))
    with pytest.raises(ValueError, match="needs a goal position of 3 finite numbers"):
        raw.reset(options={"goal": [0.0, 0.1]})
    raw.close()


def test_the_wrapper_gives_a_state_of_9_a_task_of_3_and_refuses_a_goal_moved_mid_episode(envs):
    env = envs["ood"]
    assert env.observation_space["state"].shape == (9,)
    assert env.observation_space["task"].shape == (3,)
    assert env.policy_kwargs() == {"state_keys": ("state",), "task_keys": ("task",)}
    observation, _ = env.reset(seed=0)
    # state: the end effector's position and velocity, then the achieved goal (its position)
    np.testing.assert_array_equal(observation["state"][:3], observation["state"][6:])
    env.unwrapped.task.goal = env.unwrapped.task.goal + 0.05  # tampered with
    with pytest.raises(ValueError, match=r"the task changed at step 1 of the episode") as error:
        env.step(np.zeros(3, np.float32))
    assert "\n" not in str(error.value)


def test_the_flat_and_the_descriptor_wrappers_on_the_panda_env():
    """The other two layouts on the same env: panda's Dict flattened (the goal at known
    indices, as Meta-World's task id) and split by FlatToMultiTask; and panda's Dict with a
    descriptor supplied by a callable (the goal read from the task) by TaskDescriptorWrapper."""
    from gymnasium.spaces.utils import flatten
    from gymnasium.wrappers import FlattenObservation

    from sb3_repmt.wrappers import FlatToMultiTask, TaskDescriptorWrapper

    raw = panda_tasks.make_env("ood", multitask=False)
    space = raw.observation_space
    # where the desired goal lands in the flat vector
    marked = {k: np.zeros(s.shape, np.float32) for k, s in space.spaces.items()}
    marked["desired_goal"] = np.array([1.0, 2.0, 3.0], np.float32)
    goal_at = [int(np.flatnonzero(flatten(space, marked) == v)[0]) for v in (1.0, 2.0, 3.0)]
    flat = FlatToMultiTask(FlattenObservation(raw), task_indices=goal_at)
    assert flat.observation_space["state"].shape == (9,)  # observation 6 + achieved goal 3
    goal = panda_tasks.suite_goals("ood")[0]
    observation, _ = flat.reset(options={"goal": goal})
    np.testing.assert_allclose(observation["task"], goal, atol=1e-6)
    observation, *_ = flat.step(np.zeros(3, np.float32))
    np.testing.assert_allclose(observation["task"], goal, atol=1e-6)
    flat.close()

    raw = panda_tasks.make_env("ood", multitask=False)
    described = TaskDescriptorWrapper(raw, lambda env, info: env.unwrapped.task.goal, task_space=3)
    assert described.state_keys == ("achieved_goal", "desired_goal", "observation")
    observation, _ = described.reset(options={"goal": goal})
    np.testing.assert_allclose(observation["task"], goal, atol=1e-6)
    np.testing.assert_allclose(observation["desired_goal"], goal, atol=1e-6)
    described.close()


def test_the_decision_rule():
    verdict = panda_transfer.verdict_against

    def e(iqm, low, high):
        return {"iqm": iqm, "low": low, "high": high}

    assert verdict(e(80, 70, 90), e(40, 30, 60)) == "helps"
    assert verdict(e(40, 30, 60), e(80, 70, 90)) == "hurts"
    assert verdict(e(80, 60, 90), e(50, 40, 60)) == "even"  # touching intervals overlap
    assert verdict(e(80, None, None), e(50, None, None)) == "undecided"

    def summary(**iqms):
        return {m: {k: {"success": e(*iqms[m])} for k in ("ood_after", "ood_before")} for m in iqms}

    decided = panda_transfer.decisions(
        summary(repmt_sac=(80, 70, 90), sac=(40, 30, 60), tqc=(75, 65, 85))
    )
    assert decided["repmt_sac"]["ood_after"] == {
        "against": {"sac": "helps", "tqc": "even"},
        "overall": "even",
    }
    decided = panda_transfer.decisions(
        summary(repmt_sac=(50, 45, 55), sac=(20, 10, 30), tqc=(90, 80, 95))
    )
    assert decided["repmt_sac"]["ood_before"]["overall"] == "mixed"
    decided = panda_transfer.decisions(
        summary(repmt_sac=(90, 85, 95), sac=(20, 10, 30), tqc=(50, 40, 60))
    )
    assert decided["repmt_sac"]["ood_after"]["overall"] == "helps"
    assert "repmt_sac_trained" not in decided  # no runs of it


SMOKE = [
    *("--seeds", "0", "--pretrain-steps", "300", "--finetune-steps", "200"),
    *("--learning-starts", "100", "--finetune-learning-starts", "100"),
    *("--pretrain-eval-every", "150", "--finetune-eval-every", "100", "--suite-size", "2"),
]


@pytest.mark.slow
def test_the_benchmark_end_to_end_shares_pretraining_skips_and_resumes(tmp_path, capsys):
    out = tmp_path / "bench"
    # repmt_sac_trained pretrains into repmt_sac's folder (nobody pretrained it yet)
    panda_transfer.main(["--out", str(out), "--methods", "repmt_sac_trained", "sac", *SMOKE])
    runs = out / "runs"
    shared = runs / "repmt_sac_seed0"
    assert (shared / "pretrained.zip").is_file() and not (shared / "result.json").exists()
    assert not (runs / "repmt_sac_trained_seed0" / "pretrained.zip").exists()
    trained = json.loads((runs / "repmt_sac_trained_seed0" / "result.json").read_text())
    assert trained["pretrained_by"] == "repmt_sac"
    assert trained["settings"]["recipe"] == "trained_awac"
    assert [row["steps"] for row in trained["curve_pretrain"]] == [150, 300]
    assert [row["steps"] for row in trained["curve_finetune"]] == [0, 100, 200]
    assert trained["curve_finetune"][0]["ood"] == trained["ood_before"]
    for key in ("source", "ood_before", "ood_after"):
        assert len(trained[key]["goal_success"]) == 2
    assert trained["settings"]["suites"]["ood"] == panda_tasks.suite_goals("ood", 2).tolist()
    sac = json.loads((runs / "sac_seed0" / "result.json").read_text())
    assert sac["settings"]["policy"] == "MultiInputPolicy"
    assert sac["settings"]["recipe"] == "trained_sac"
    assert sac["settings"]["gamma"] == 0.95 and sac["settings"]["batch_size"] == 256

    # repmt_sac reuses that pretraining: only its fine-tuning runs
    zip_time = (shared / "pretrained.zip").stat().st_mtime_ns
    panda_transfer.main(["--out", str(out), "--methods", "repmt_sac", *SMOKE])
    assert (shared / "pretrained.zip").stat().st_mtime_ns == zip_time
    frozen = json.loads((shared / "result.json").read_text())
    assert frozen["settings"]["recipe"] == "frozen_awac"
    assert frozen["ood_before"] == trained["ood_before"]
    assert frozen["wall_s"]["pretrain"] == trained["wall_s"]["pretrain"]

    # a rerun skips every finished run
    capsys.readouterr()
    times = {p: p.stat().st_mtime_ns for p in runs.glob("*/result.json")}
    everything = ["--methods", "repmt_sac", "repmt_sac_trained", "sac"]
    panda_transfer.main(["--out", str(out), *everything, *SMOKE])
    assert "3 run(s) done, 0 to run" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in runs.glob("*/result.json")} == times

    # a run lost in fine-tuning resumes from its pretrained.zip, with the same result
    (runs / "sac_seed0" / "result.json").unlink()
    zip_time = (runs / "sac_seed0" / "pretrained.zip").stat().st_mtime_ns
    panda_transfer.main(["--out", str(out), "--methods", "sac", *SMOKE])
    assert (runs / "sac_seed0" / "pretrained.zip").stat().st_mtime_ns == zip_time
    again = json.loads((runs / "sac_seed0" / "result.json").read_text())
    assert again["ood_after"] == sac["ood_after"]  # the same updates: the same numbers

    # the report, and a folder of other budgets is refused
    table = (out / "table.md").read_text()
    for method in ("repmt_sac", "repmt_sac_trained", "sac"):
        assert f"| {method} | 1 |" in table
    assert "Not decided: it needs repmt_sac (or repmt_sac_trained), sac and tqc runs." in table
    results = json.loads((out / "results.json").read_text())
    assert set(results["summary"]) == {"repmt_sac", "repmt_sac_trained", "sac"}
    assert results["summary"]["sac"]["runs"] == 1 and results["decisions"] == {}
    assert (out / "curves.png").stat().st_size > 0
    (out / "table.md").unlink()
    panda_transfer.main(["--out", str(out), "--report-only"])
    assert (out / "table.md").read_text() == table
    with pytest.raises(SystemExit, match=r"made with the budgets .* give the same budgets"):
        panda_transfer.main(["--out", str(out), "--methods", "sac", *SMOKE, "--suite-size", "3"])


@pytest.mark.slow
def test_the_example_runs(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            str(ROOT / "examples" / "panda_reach.py"),
            *("--pretrain-steps", "300", "--finetune-steps", "200"),
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=300,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "OOD suite, zero-shot" in result.stdout
    assert "OOD suite, fine-tuned" in result.stdout
    assert "argv[0]" not in result.stdout  # pybullet's lines are silenced


@pytest.mark.parametrize("task", ["reach", "push"])
def test_episode_replay_puts_a_fresh_env_where_the_recorded_one_was(task):
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(260, 3)).astype(np.float32)
    recorded = panda_tasks.make_env("source", task=task)
    fresh = panda_tasks.make_env("source", task=task)

    def run(env, steps):
        rows = []
        for action in steps:
            observation, reward, terminated, truncated, _ = env.step(action)
            rows.append((observation["state"], observation["task"], reward))
            if terminated or truncated:
                observation, _ = env.reset()
                rows.append((observation["state"], observation["task"], 0.0))
        return rows

    for cut in (23, 137):  # in the first episode, and several episodes later
        recorded.reset(seed=3)
        run(recorded, actions[:cut])
        inner = recorded.env
        assert isinstance(inner, panda_tasks.EpisodeReplay)
        state = inner.get_state()
        outer = {k: v for k, v in vars(recorded).items() if k != "env"}
        expected = run(recorded, actions[cut:])
        if task == "reach":  # another episode under way: replaced whole
            fresh.reset(seed=99)
            run(fresh, actions[:31])
        else:  # the whole history is replayed, on an env made anew (as a checkpoint's is)
            assert inner.history == "all" and len(state["resets"]) > (cut > 50)
            fresh.close()
            fresh = panda_tasks.make_env("source", task=task)
        fresh.env.set_state(state)
        fresh.__dict__.update(outer)  # (a checkpoint restores the outer wrappers' attributes)
        got = run(fresh, actions[cut:])
        assert len(got) == len(expected)
        for (s1, t1, r1), (s2, t2, r2) in zip(got, expected, strict=True):
            assert np.array_equal(s1, s2) and np.array_equal(t1, t2) and r1 == r2
    recorded.close()
    fresh.close()


def test_a_push_env_replayed_from_its_last_episode_alone_moves_the_cube_elsewhere():
    """Why the push task replays every episode: pybullet's contact solver carries state from
    one episode into the next, so the last episode alone, replayed in a fresh world, does not
    put the cube where it was (if this starts to hold, ``history="episode"`` would do)."""
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(260, 3)).astype(np.float32)
    recorded = panda_tasks.make_env("source", task="push")
    recorded.reset(seed=3)
    for action in actions[:137]:
        _, _, terminated, truncated, _ = recorded.step(action)
        if terminated or truncated:
            recorded.reset()
    state = recorded.env.get_state()
    length = state["lengths"][-1]
    last = {"reset": state["resets"][-1], "actions": list(state["actions"][-length:])}
    fresh = panda_tasks.make_env("source", task="push")
    fresh.env.history = "episode"
    fresh.env.set_state(last)
    cube = lambda env: np.array(env.unwrapped.sim.get_base_position("object"))  # noqa: E731
    assert np.abs(cube(fresh) - cube(recorded)).max() > 1e-5
    with pytest.raises(ValueError, match="history must be 'episode' or 'all', got 'some'"):
        panda_tasks.EpisodeReplay(recorded.env.env, "some")
    recorded.close()
    fresh.close()


def test_the_factorial_arms_settings_and_keys():
    m = panda_transfer.METHODS
    assert list(m)[:4] == ["repmt_sac", "repmt_sac_trained", "sac", "tqc"]  # the 12-23 page's
    assert m["repmt_sac_goal_tuned_trained"].pretraining == "repmt_sac_goal_tuned"
    assert m["repmt_sac_goal_tuned_trained"].recipe == "trained_awac"
    assert tuple(k for k in m if k.startswith("repmt_sac")) == panda_transfer.JUDGED
    wrapper = panda_tasks.make_env("source")
    budgets = panda_transfer.Budgets()
    page = panda_transfer.model_settings("repmt_sac", budgets, wrapper)
    assert page["policy_kwargs"]["state_keys"] == ("state",)
    assert page["learning_rate"] == 1e-3 and page["tau"] == 0.05
    goal = panda_transfer.model_settings("repmt_sac_goal", budgets, wrapper)
    assert goal["policy_kwargs"]["state_keys"] == ("state", "task")
    assert goal["policy_kwargs"]["task_keys"] == ("task",)
    assert {k: v for k, v in goal.items() if k != "policy_kwargs"} == {
        k: v for k, v in page.items() if k != "policy_kwargs"
    }
    tuned = panda_transfer.model_settings("sac_tuned", budgets, wrapper)
    assert tuned["learning_rate"] == 3e-4 and tuned["tau"] == 0.005
    assert tuned["policy"] == "MultiInputPolicy" and tuned["gamma"] == 0.95
    wrapper.close()


def _arm(after, before, runs=5):
    def e(iqm, low, high):
        return {"iqm": iqm, "low": low, "high": high}

    return {
        "runs": runs,
        "ood_after": {"success": e(*after)},
        "ood_before": {"success": e(*before)},
    }


def test_the_best_baseline_and_the_extension_rule():
    summary = {
        "sac": _arm((90, 80, 100), (50, 40, 60)),
        "sac_tuned": _arm((90, 80, 100), (70, 60, 80)),  # tie after: the zero-shot IQM decides
        "tqc": _arm((60, 50, 65), (90, 80, 100)),
        "repmt_sac": _arm((85, 70, 95), (10, 0, 20)),  # overlaps the best: 5 more seeds
        "repmt_sac_goal": _arm((40, 30, 50), (10, 0, 20)),  # below, no overlap
        "repmt_sac_tuned": _arm((85, 70, 95), (10, 0, 20), runs=10),  # extended already
    }
    assert panda_transfer.best_baseline(summary) == "sac_tuned"
    assert panda_transfer.extensions(summary) == {"repmt_sac": "sac_tuned"}
    decided = panda_transfer.decisions(summary)
    assert decided["repmt_sac"]["ood_after"]["against"] == {
        "sac": "even",
        "sac_tuned": "even",
        "tqc": "helps",
    }
    assert decided["repmt_sac_goal"]["ood_after"]["overall"] == "even"  # hurts 2, even 1
    del summary["tqc"]
    assert panda_transfer.decisions(summary) == {}  # sac and tqc are required


def test_goal_aware_phi_helps_only_when_it_helps_at_both_settings():
    summary = {
        "repmt_sac": _arm((40, 30, 50), (10, 0, 20)),
        "repmt_sac_goal": _arm((90, 80, 100), (10, 0, 20)),  # helps at the page's settings
        "repmt_sac_tuned": _arm((40, 30, 50), (10, 0, 20)),
        "repmt_sac_goal_tuned": _arm((50, 45, 60), (30, 25, 35)),  # overlaps at the tuned ones
        "repmt_sac_trained": _arm((40, 30, 50), (10, 0, 20)),
        "repmt_sac_goal_trained": _arm((20, 10, 25), (10, 0, 20)),  # reported, not decided on
    }
    keys = panda_transfer.keys_verdicts(summary)
    assert keys["pairs"]["page"]["frozen_awac"] == {
        "arms": ["repmt_sac_goal", "repmt_sac"],
        "ood_after": "helps",
        "ood_before": "even",
    }
    assert keys["pairs"]["page"]["trained_awac"]["ood_after"] == "hurts"
    assert keys["pairs"]["tuned"]["frozen_awac"]["ood_before"] == "helps"
    assert "trained_awac" not in keys["pairs"]["tuned"]  # its arms have not run
    assert keys["goal_aware_helps"] is False  # even at the tuned settings
    summary["repmt_sac_goal_tuned"] = _arm((70, 60, 80), (30, 25, 35))
    assert panda_transfer.keys_verdicts(summary)["goal_aware_helps"] is True
    del summary["repmt_sac_tuned"]
    assert panda_transfer.keys_verdicts(summary)["goal_aware_helps"] is None  # not decided yet
    summary["repmt_sac_tuned"] = _arm((40, None, None), (10, None, None), runs=1)
    assert panda_transfer.keys_verdicts(summary)["goal_aware_helps"] is None  # no interval


def test_the_arms_are_ranked_by_the_push_pages_order():
    summary = {
        "sac": _arm((90, 80, 100), (50, 40, 60)),
        "tqc": _arm((90, 80, 100), (50, 40, 60)),
        "repmt_sac": _arm((95, 85, 100), (10, 0, 20)),  # even after, hurts zero-shot
        "repmt_sac_trained": _arm((85, 75, 95), (55, 45, 65)),  # even, even
        "repmt_sac_goal": _arm((95, 85, 100), (10, 0, 20)),  # ties repmt_sac: table order
        "repmt_sac_goal_trained": _arm((99, 85, 100), (10, 0, 20)),  # higher IQM than both
        "repmt_sac_tuned": _arm((20, 10, 30), (10, 0, 20)),  # hurts after
        "repmt_sac_goal_tuned": _arm((50, 45, 60), (10, None, None), runs=1),  # undecided: out
    }
    decided = panda_transfer.decisions(summary)
    assert panda_transfer.ranked_arms(summary, decided) == [
        "repmt_sac_trained",
        "repmt_sac_goal_trained",
        "repmt_sac",
        "repmt_sac_goal",
        "repmt_sac_tuned",
    ]


def test_the_factorial_rules_are_the_reach_tasks_only():
    summary = {
        "sac": _arm((90, 80, 100), (50, 40, 60)),
        "repmt_sac_goal": _arm((1, 0, 2), (1, 0, 2)),
    }
    assert panda_transfer.is_factorial(summary, [{"method": "sac"}])  # records before push: reach
    assert not panda_transfer.is_factorial(summary, [{"method": "sac", "task": "push"}])
    assert not panda_transfer.is_factorial({"sac": summary["sac"]}, [{"method": "sac"}])


def _pretrain_smoke(out, monkeypatch, every, method="repmt_sac_goal", task="reach"):
    monkeypatch.setattr(panda_transfer, "CHECKPOINT_EVERY", every)
    budgets = panda_transfer.Budgets(
        pretrain_steps=300,
        finetune_steps=200,
        learning_starts=100,
        finetune_learning_starts=100,
        pretrain_eval_every=150,
        finetune_eval_every=100,
        suite_size=2,
    )
    return panda_transfer.ensure_pretrained(out, method, 0, budgets, task), budgets


def _pretrain_killed_at_first_checkpoint(out, budgets, every, method, task):
    """Pretrain ``method`` into ``out`` in a subprocess that SIGKILLs itself (the whole process)
    right after its first checkpoint, at ``every`` steps."""
    code = (
        "import sys; from sb3_repmt.harness import panda_transfer as p; "
        "import os, signal; save = p._save_pretraining_checkpoint\n"
        "def once(*a, **k):\n    save(*a, **k); os.kill(os.getpid(), signal.SIGKILL)\n"
        f"p._save_pretraining_checkpoint = once; p.CHECKPOINT_EVERY = {every}\n"
        f"p.ensure_pretrained(sys.argv[1], {method!r}, 0, p.Budgets(**{budgets.__dict__!r}), "
        f"{task!r})"
    )
    killed = subprocess.run([sys.executable, "-c", code, str(out)], check=False)
    assert killed.returncode == -9


def _without_wall_times(record):
    curve = [{k: v for k, v in row.items() if k != "wall_s"} for row in record["curve_pretrain"]]
    return {**{k: v for k, v in record.items() if k != "wall_s"}, "curve_pretrain": curve}


@pytest.mark.slow
def test_pretraining_in_checkpointed_steps_is_one_learn_call_and_resumes_after_a_kill(
    tmp_path, monkeypatch
):
    one, _ = _pretrain_smoke(tmp_path / "one", monkeypatch, 10**9)
    chunked, budgets = _pretrain_smoke(tmp_path / "chunked", monkeypatch, 120)
    assert _without_wall_times(chunked) == _without_wall_times(one)
    folder = panda_transfer.run_dir(tmp_path / "chunked", "repmt_sac_goal", 0)
    assert not (folder / "checkpoint").exists()  # removed once pretrained

    # killed (SIGKILL, the whole process) after its first checkpoint, then rerun
    out = tmp_path / "killed"
    _pretrain_killed_at_first_checkpoint(out, budgets, 120, "repmt_sac_goal", "reach")
    folder = panda_transfer.run_dir(out, "repmt_sac_goal", 0)
    assert (folder / "checkpoint" / "meta.json").is_file()
    assert not (folder / "pretrain.json").exists()
    resumed, _ = _pretrain_smoke(out, monkeypatch, 120)
    assert _without_wall_times(resumed) == _without_wall_times(one)
    assert (folder / "log_pretrain_resumed_at_120" / "progress.csv").is_file()


@pytest.mark.slow
def test_a_push_pretraining_resumed_after_a_kill_is_the_uninterrupted_one(tmp_path, monkeypatch):
    # killed after a checkpoint at 220 steps, four episodes and 20 steps in: the resumed env
    # replays all of them (the cube's contacts carry over from one episode into the next), the
    # evaluations run on a fresh env per suite (for the same reason), and the run ends as the
    # uninterrupted one did: every evaluation, and the model, parameter for parameter
    import torch as th
    from stable_baselines3 import SAC

    one, budgets = _pretrain_smoke(tmp_path / "one", monkeypatch, 10**9, "sac", "push")
    out = tmp_path / "killed"
    _pretrain_killed_at_first_checkpoint(out, budgets, 220, "sac", "push")
    resumed, _ = _pretrain_smoke(out, monkeypatch, 220, "sac", "push")
    assert resumed["task"] == "push"
    assert _without_wall_times(resumed) == _without_wall_times(one)
    folder = panda_transfer.run_dir(out, "sac", 0)
    assert (folder / "log_pretrain_resumed_at_220" / "progress.csv").is_file()
    models = [
        SAC.load(panda_transfer.run_dir(o, "sac", 0) / "pretrained.zip", device="cpu")
        for o in (tmp_path / "one", out)
    ]
    for a, b in zip(*(m.policy.state_dict().values() for m in models), strict=True):
        assert th.equal(a, b)


# --- the push task ------------------------------------------------------------------------


def test_the_push_regions_split_the_table_along_y_and_each_suite_goal_has_a_cube_start():
    low, high = panda_tasks.region_box("source", "push")
    np.testing.assert_array_equal(low, [-0.15, -0.15, 0.02])
    np.testing.assert_array_equal(high, [0.15, -0.05, 0.02])
    np.testing.assert_array_equal(panda_tasks.region_box("ood", "push")[0], [-0.15, 0.05, 0.02])
    for region in ("source", "ood"):
        goals = panda_tasks.suite_goals(region, task="push")
        objects = panda_tasks.suite_objects(region, task="push")
        assert goals.shape == objects.shape == (10, 3)
        low, high = panda_tasks.region_box(region, "push")
        assert np.all(goals >= low) and np.all(goals <= high)
        assert np.all(goals[:, 2] == 0.02) and np.all(objects[:, 2] == 0.02)  # on the table
        assert np.all(np.abs(objects[:, :2]) <= 0.15)  # panda-gym's own range
        np.testing.assert_array_equal(objects, panda_tasks.suite_objects(region, task="push"))
        np.testing.assert_array_equal(panda_tasks.suite_objects(region, 3, "push"), objects[:3])
    # the push suites are their own draws, not the reach goals moved to the table
    reach = panda_tasks.suite_goals("source")
    assert not np.allclose(panda_tasks.suite_goals("source", task="push")[:, :2], reach[:, :2])
    assert panda_tasks.suite_objects("source") is None  # reach has no object
    with pytest.raises(
        ValueError, match=r"unknown panda task 'slide'; accepted: \['reach', 'push'\]"
    ):
        panda_tasks.suite_goals("source", task="slide")


def test_push_resets_draw_the_goal_then_the_cube_from_the_seeded_generator():
    env = panda_tasks.make_env("ood", task="push")
    base = env.unwrapped
    assert env.observation_space["state"].shape == (21,)  # arm 6, cube 12, achieved goal 3
    assert env.observation_space["task"].shape == (3,)
    starts, goals = [], []
    for i in range(20):
        observation, _ = env.reset(seed=11 if i == 0 else None)
        goals.append(observation["task"])
        starts.append(observation["state"][-3:])  # the achieved goal: the cube's position
        np.testing.assert_allclose(base.sim.get_base_position("object"), starts[-1], atol=1e-6)
    goals, starts = np.array(goals), np.array(starts)
    low, high = panda_tasks.region_box("ood", "push")
    assert np.all(goals >= low - 1e-6) and np.all(goals <= high + 1e-6)
    assert np.all(np.abs(starts[:, :2]) <= 0.15 + 1e-6) and np.ptp(starts[:, 1]) > 0.1
    assert np.any(starts[:, 1] < 0.05)  # the cube also starts outside the goal region
    again = [env.reset(seed=11)[0]] + [env.reset()[0] for _ in range(19)]
    np.testing.assert_array_equal(np.array([o["task"] for o in again]), goals)
    np.testing.assert_array_equal(np.array([o["state"][-3:] for o in again]), starts)
    # panda-gym's own samplers keep to the region (its goal sampler adds the cube's height)
    assert np.all(base.task._sample_goal()[:2] >= low[:2]) and base.task._sample_goal()[2] == 0.02

    # a suite's reset places both; the reward is minus the cube's distance to the goal
    goal = panda_tasks.suite_goals("ood", task="push")[0]
    cube = panda_tasks.suite_objects("ood", task="push")[0]
    observation, info = env.reset(options={"goal": goal, "object": cube})
    np.testing.assert_allclose(observation["state"][-3:], cube, atol=1e-6)
    np.testing.assert_allclose(base.sim.get_base_position("target"), goal, atol=1e-6)
    assert bool(info["is_success"]) == (np.linalg.norm(goal - cube) < 0.05)
    _, reward, _, _, _ = env.step(np.zeros(3, np.float32))
    assert reward == pytest.approx(-np.linalg.norm(base.task.get_achieved_goal() - goal), 1e-5)
    with pytest.raises(ValueError, match="needs an object position of 3 finite numbers"):
        env.reset(options={"goal": goal, "object": [0.0, np.nan, 0.02]})
    env.close()
    reach = panda_tasks.make_env("source")
    with pytest.raises(ValueError, match=r"this task has no object \(reach\)"):
        reach.reset(options={"object": cube})
    reach.close()


def test_a_goal_region_refuses_an_env_of_the_other_task():
    import gymnasium as gym

    with panda_tasks.quiet_stdout():
        import panda_gym  # noqa: F401

        push = gym.make("PandaPushDense-v3")
    with pytest.raises(ValueError, match=r"GoalRegion\(task='reach'\) needs a panda-gym "):
        panda_tasks.GoalRegion(push, "source")
    push.close()


@pytest.mark.slow
def test_the_benchmark_runs_the_push_task_and_keeps_a_folder_to_one_task(tmp_path):
    out = tmp_path / "push"
    panda_transfer.main(["--out", str(out), "--task", "push", "--methods", "sac", *SMOKE])
    result = json.loads((out / "runs" / "sac_seed0" / "result.json").read_text())
    assert result["task"] == "push" and result["settings"]["env"] == "PandaPushDense-v3"
    objects = result["settings"]["suite_objects"]["ood"]
    assert objects == panda_transfer.panda_tasks.suite_objects("ood", 2, "push").tolist()
    assert len(result["ood_after"]["goal_success"]) == 2
    assert (out / "table.md").read_text().startswith("# PandaPushDense-v3: transfer")
    with pytest.raises(SystemExit, match=r"is a run of the push task, not reach: give --task push"):
        panda_transfer.main(["--out", str(out), "--methods", "sac", *SMOKE])
