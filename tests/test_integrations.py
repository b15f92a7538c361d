"""Bring your own policy: the Gymnasium view, SB3 + SuperSuit, TorchRL, Tianshou, and user
planners in ``compare``. Real libraries, no mocks; the ``marl`` extra's tests skip without it.
"""

from __future__ import annotations

import importlib
import json
import re
import sys
import textwrap
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import uanet_swarm
from baselines.harness import compare
from policies import registry
from policies.adapters import AgentwisePolicy, as_policy
from policies.base import FunctionPolicy, PolicyError, checked_actions
from uanet_swarm.cli import main as cli
from uanet_swarm.gym_env import GYM_ENV_ID, UanetGymEnv
from uanet_swarm.wrappers import NumericInfos, SB3View

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SMALL = {"n_nodes": 16, "grid_size": 16, "comm_range": 4.0, "max_steps": 16}
SMALL_FLAGS = [f"--env={k}={v}" for k, v in SMALL.items()]


@pytest.fixture
def user_path(tmp_path, monkeypatch):
    """``tmp_path`` and ``examples/`` importable; sys.path and the registry restored after."""
    monkeypatch.setattr(sys, "path", [str(tmp_path), str(EXAMPLES), *sys.path])
    monkeypatch.setattr(registry, "_BUILTINS", dict(registry._BUILTINS))
    return tmp_path


@pytest.fixture
def torch_threads():
    """The SB3 example runs torch on one thread; give the rest of the suite its own back."""
    torch = pytest.importorskip("torch")
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def example(name: str):
    return importlib.import_module(name)  # examples/ is on sys.path via ``user_path``


@pytest.fixture(autouse=True)
def _sb3_logs_in_tmp(tmp_path, monkeypatch):
    """SB3 makes a log folder per model (default: the system temp dir): keep it in tmp_path."""
    monkeypatch.setenv("SB3_LOGDIR", str(tmp_path / "sb3"))


def write_module(path: Path, name: str, source: str) -> str:
    (path / f"{name}.py").write_text(textwrap.dedent(source))
    importlib.invalidate_caches()
    return name


def run_compare(tmp_path, planners: str, episodes: int, *flags: str) -> dict:
    """``uanet-swarm compare``'s JSON; its exit status is 1 exactly when a run failed."""
    out = tmp_path / "compare.json"
    rc = cli(["compare", "--planners", planners, "--episodes", str(episodes), "--no-progress",
              "--json", str(out), *flags])
    report = json.loads(out.read_text())
    assert rc == int(any(r["errors"] for r in report["summary"]))
    return report


def rows(report: dict) -> dict[str, dict]:
    return {r["planner"]: r for r in report["summary"]}


# --- Gymnasium ---------------------------------------------------------------------------
def test_gymnasium_view_passes_the_checker():
    env = gymnasium.make(GYM_ENV_ID, **SMALL)
    assert isinstance(env.unwrapped, UanetGymEnv)
    check_env(env.unwrapped)
    obs, info = env.reset(seed=3)
    assert obs in env.observation_space and info["outcome"] == "running"
    obs, reward, terminated, truncated, info = env.step(0)
    assert isinstance(reward, float) and isinstance(terminated, bool)


def test_gymnasium_view_plays_the_parallel_envs_episodes():
    gym_env, swarm = UanetGymEnv(**SMALL), uanet_swarm.parallel_env(**SMALL)
    for seed in (7, None, None):  # a seed, then the stream it starts
        obs, info = gym_env.reset(seed=seed)
        swarm_obs, swarm_infos = swarm.reset(seed=seed)
        assert info["seed"] == swarm_infos["uav_0"]["seed"]
        np.testing.assert_array_equal(obs["observation"], swarm_obs["uav_0"]["observation"])


def test_gymnasium_view_says_to_reset_first_and_after_the_end():
    """Stepping a view never reset (or a copy of one) asks for reset() first; stepping
    after the end says the episode has ended."""
    import copy

    env = UanetGymEnv(**SMALL)
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step\(\)"):
        env.step(0)
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step\(\)"):
        copy.deepcopy(env).step(0)
    env.reset(seed=0)
    env.step(0)
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(0)
        done = terminated or truncated
    with pytest.raises(RuntimeError, match="the episode has ended"):
        env.step(0)


@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_gymnasium_view_copied_mid_episode_steps_as_the_original(how):
    """A copy (copy.deepcopy or pickle) of a running view is the same episode at the same
    step, with its own state: both step alike, and stepping the copy leaves the original
    where it was."""
    import copy
    import pickle

    env = UanetGymEnv(**SMALL)
    env.reset(seed=0)  # stays to a timeout: running after three steps
    for _ in range(3):
        env.step(0)
    twin = copy.deepcopy(env) if how == "deepcopy" else pickle.loads(pickle.dumps(env))
    np.testing.assert_array_equal(twin.action_masks(), env.action_masks())
    done = False
    while not done:  # the copy first: the original must not move with it
        action = int(np.flatnonzero(twin.action_masks())[-1])
        got = twin.step(action)
        want = env.step(action)
        np.testing.assert_array_equal(got[0]["observation"], want[0]["observation"])
        assert got[1:4] == want[1:4] and got[4]["fnc"] == want[4]["fnc"]
        done = got[2] or got[3]
    assert twin.reset()[1]["seed"] == env.reset()[1]["seed"]  # the same seed stream


def test_gymnasium_view_is_single_agent():
    with pytest.raises(ValueError, match="n_agents"):
        UanetGymEnv(n_agents=2)


# --- user planners in compare ------------------------------------------------------------
def test_custom_policy_example_runs_in_compare(user_path, capsys):
    custom = example("custom_policy")
    assert custom.main(["--episodes", "3", "--planners", "seek-disconnected,random",
                        "--no-progress", *SMALL_FLAGS]) == 0
    table = capsys.readouterr().out
    assert "seek-disconnected" in table and "random" in table


def test_mission_example_flies_the_task_while_connected(user_path, capsys):
    """examples/mission.py: the mission alone always reaches its goal, DVIN alone (it
    stays while connected) is the most connected, and DVIN with the mission as its task
    (Algorithm 1, line 12) lies between them on both."""
    mission = example("mission")
    assert mission.main(["--episodes", "6"]) == 0
    out = capsys.readouterr().out
    rows = {line[:20].strip(): [float(x) for x in line[20:].split()]
            for line in out.splitlines()[1:4]}
    assert list(rows) == ["mission", "dvin-tf", "dvin-tf + mission"]
    (m_conn, m_goal, m_crash), (d_conn, d_goal, _), (b_conn, b_goal, b_crash) = rows.values()
    assert m_goal == 100.0 and d_goal < b_goal <= 100.0
    assert m_conn <= b_conn <= d_conn and m_crash == b_crash == 0.0
    assert "6 continuous-mode test episodes from seed 0, threshold 0.8" in out
    for bad, message in ((["--distance", "0"], "must be >= 1 and --seed >= 0, got 100, 0 and 0"),
                         (["--seed", "-1"], "got 100, 10 and -1"),
                         (["--threshold", "1.5"], "threshold"),
                         (["--threshold", "nan"], "threshold"),
                         (["--distance", "21"], "at most 20 king moves")):
        with pytest.raises(SystemExit):  # a usage error, before any episode
            mission.main(bad)
        assert message in capsys.readouterr().err


def test_module_class_planner_runs_in_compare(user_path):
    report = run_compare(user_path, "custom_policy:SeekDisconnected,random", 4,
                         "--env=n_agents=2", *SMALL_FLAGS)
    seek = rows(report)["seek-disconnected"]
    assert seek["episodes"] == 4 and seek["errors"] == 0
    assert seek["crashes"] == 0  # it only takes moves the action mask allows


BAD_PLANNERS = """
    from policies import Policy
    from policies.adapters import AgentwisePolicy


    class OffTheGrid(Policy):
        name = "off-the-grid"

        def act(self, observations, infos):
            return {a: 9 for a in observations}


    class Raises(Policy):
        name = "raises"

        def act(self, observations, infos):
            raise RuntimeError("my model is not loaded")


    class LosesAnAgent(Policy):
        name = "loses-an-agent"

        def act(self, observations, infos):
            return {a: 0 for a in sorted(observations)[1:]}


    class InventsAnAgent(Policy):
        name = "invents-an-agent"

        def act(self, observations, infos):
            return {**{a: 0 for a in observations}, "uav_7": 0}


    def _lookup(observation, info):
        raise KeyError("no such cell")


    agentwise_raises = AgentwisePolicy(_lookup, name="agentwise-raises")
"""


def test_record_and_demo_report_a_failing_planner_in_one_line(user_path, capsys):
    write_module(user_path, "bad_planners", BAD_PLANNERS)
    kept = user_path / "kept.gif"
    kept.write_bytes(b"an earlier video")
    for command in ("record", "demo"):
        assert cli([command, "--policy", "bad_planners:OffTheGrid", "--out", str(kept)]) == 1
        err = capsys.readouterr().err
        assert f"uanet-swarm {command}: error: policy 'off-the-grid'" in err
        assert "Traceback" not in err and kept.read_bytes() == b"an earlier video"


def test_bad_planners_are_recorded_as_their_failures(user_path):
    write_module(user_path, "bad_planners", BAD_PLANNERS)
    planners = ["bad_planners:OffTheGrid", "bad_planners:Raises", "bad_planners:LosesAnAgent",
                "bad_planners:InventsAnAgent", "bad_planners:agentwise_raises", "random"]
    report = run_compare(user_path, ",".join(planners), 2, "--env=n_agents=2", *SMALL_FLAGS)
    summary = rows(report)
    assert summary["random"]["errors"] == 0
    errors = {}
    for record in report["episodes"]:
        if record["planner"] != "random":
            assert record["outcome"] == "error", record
            errors.setdefault(record["planner"], record["error"])
    assert "'off-the-grid'" in errors["off-the-grid"]
    assert "invalid action 9 for agent 'uav_0'" in errors["off-the-grid"]
    assert "'raises'" in errors["raises"] and "my model is not loaded" in errors["raises"]
    assert "'loses-an-agent'" in errors["loses-an-agent"] and "uav_0" in errors["loses-an-agent"]
    assert "uav_7" in errors["invents-an-agent"]
    assert "'agentwise-raises'" in errors["agentwise-raises"]
    assert "agent 'uav_0'" in errors["agentwise-raises"]


def test_callables_plug_in():
    env = uanet_swarm.parallel_env(n_agents=2, **SMALL)
    observations, infos = env.reset(seed=1)
    stay = AgentwisePolicy(lambda obs: 0, name="stay")
    assert checked_actions(stay, observations, infos) == {"uav_0": 0, "uav_1": 0}
    assert isinstance(as_policy(lambda obs, infos: {a: 0 for a in obs}), FunctionPolicy)
    assert as_policy(stay) is stay
    # keyword-only parameters are not positional: these take the observations alone
    seen = []
    only_obs = FunctionPolicy(lambda obs, *, verbose=False: seen.append(verbose) or
                              {a: 0 for a in obs})
    assert checked_actions(only_obs, observations, infos) == {"uav_0": 0, "uav_1": 0}
    assert seen == [False]
    assert checked_actions(AgentwisePolicy(lambda obs, *, verbose=False: 0), observations,
                           infos) == {"uav_0": 0, "uav_1": 0}
    with pytest.raises(TypeError, match="cannot make a policy from int"):
        as_policy(42)
    with pytest.raises(PolicyError, match="'stay'.*'uav_0'"):
        checked_actions(AgentwisePolicy(lambda obs, info: "N", name="stay"), observations,
                        infos)



@pytest.mark.parametrize("bad", [5, ""])
def test_adapters_refuse_a_bad_name(bad):
    for make in (lambda: as_policy(lambda obs: {}, name=bad),
                 lambda: AgentwisePolicy(lambda obs: 0, name=bad),
                 lambda: FunctionPolicy(lambda obs: {}, name=bad)):
        with pytest.raises(ValueError, match=re.escape(f"name must be a non-empty str, got "
                                                       f"{bad!r}")):
            make()


def test_function_wrappers_refuse_what_they_cannot_call():
    for wrap in (FunctionPolicy, AgentwisePolicy):
        with pytest.raises(ValueError, match=rf"{wrap.__name__} needs a callable .* got 3 "
                                             r"\(int\)"):
            wrap(3)


def test_a_factory_is_called_with_or_without_options(tmp_path, monkeypatch):
    """``module:f[...]`` (``[]`` for no options) calls the factory ``f``, and so does
    ``module:f`` when ``f`` cannot take a positional argument (no parameters, keyword-only
    ones, ``**options``, a partial of a class); any other function given without
    brackets is the policy itself, and one that answers with a planner is told to use
    brackets."""
    (tmp_path / "factories.py").write_text(
        "from policies.base import Policy\n"
        "class North(Policy):\n"
        "    def __init__(self, move=1):\n"
        "        self.move = move\n"
        "    def act(self, observations, infos):\n"
        "        return {a: self.move for a in observations}\n"
        "def make(move=1):\n"
        "    return North(move)\n"
        "def make_north():\n"
        "    return North(2)\n"
        "def plain(observations):\n"
        "    return {a: 3 for a in observations}\n"
        "def defaults(observations=None, infos=None):\n"
        "    return {a: 4 for a in observations}\n"
        "def keywords(*, move=6):\n"
        "    return North(move)\n"
        "def anything(**options):\n"
        "    return North(**options)\n"
        "import functools\n"
        "bound = functools.partial(North, move=7)\n"
        "class Maker:\n"
        "    def __call__(self, **options):\n"
        "        return North(**options)\n"
        "maker = Maker()\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    for spec, move in (("factories:make[]", 1), ("factories:make[move=5]", 5),
                       ("factories:make_north", 2), ("factories:keywords", 6),
                       ("factories:anything", 1), ("factories:bound", 7),
                       ("factories:maker", 1), ("factories:maker[move=8]", 8)):
        made = registry.make_policy(spec)
        assert (type(made).__name__, made.move) == ("North", move), spec
    for spec in ("factories:plain", "factories:defaults", "factories:make"):
        assert isinstance(registry.make_policy(spec), FunctionPolicy), spec
    env = uanet_swarm.parallel_env(**SMALL)  # make(move=1) given without brackets
    obs, infos = env.reset(seed=0)
    with pytest.raises(PolicyError, match=r"returned a planner \(North\) instead of actions"
                                          r".*module:f\[\]"):
        checked_actions(registry.make_policy("factories:make"), obs, infos)


@pytest.mark.parametrize("bad", [5, None, ["dvin"]])
def test_planner_specs_must_be_strings(bad):
    for read in (registry.make_policy, registry.split_specs):
        with pytest.raises(ValueError, match=re.escape(f"got {bad!r} ({type(bad).__name__})")):
            read(bad)

@pytest.mark.parametrize("text, position", [("greedy,,random", 2), ("greedy,", 2),
                                             (",greedy", 1), ("", 1)])
def test_an_empty_planner_in_a_list_is_refused_with_its_position(text, position):
    with pytest.raises(ValueError, match=re.escape(f"planners {text!r}: planner {position} "
                                                   "is empty")):
        registry.split_specs(text)
    assert registry.split_specs("greedy, nsga2[pop_size=8,n_gen=2]") == [
        "greedy", "nsga2[pop_size=8,n_gen=2]"]


@pytest.mark.parametrize(("text", "match"), [
    ("nsga2[pop_size=[4,8]],dvin", "nested"), ("nsga2[pop_size=4", "not closed"),
    ("nsga2]pop_size=4[", "unbalanced")])
def test_brackets_in_a_planner_list_must_pair_up_one_deep(text, match):
    with pytest.raises(ValueError, match=match):
        registry.split_specs(text)


# --- Stable-Baselines3 through SuperSuit ---------------------------------------------------
def test_sb3_view_keeps_crashed_agents_until_the_episode_ends(user_path):
    pytest.importorskip("supersuit")
    env = SB3View(uanet_swarm.parallel_env(n_agents=3, **SMALL))
    for seed in range(50):  # an episode in which uav_0 can blunder off the map/onto an obstacle
        observations, _ = env.reset(seed=seed)
        mask = env.unwrapped.world.action_mask()[0, 0]
        if not mask.all():
            break
    assert observations["uav_0"].shape == env.observation_space("uav_0").shape
    # the dict some wrappers read holds the same Box (not the env's Dict spaces)
    assert env.observation_spaces == {a: env.observation_space(a) for a in env.possible_agents}
    assert all(env.observation_spaces[a].contains(o) for a, o in observations.items())
    blunder = int(np.flatnonzero(mask == 0)[0])
    obs, rew, term, trunc, info = env.step({"uav_0": blunder, "uav_1": 0, "uav_2": 0})
    assert rew["uav_0"] == -1.0 and "uav_0" not in env.unwrapped.agents
    while env.agents:  # the episode goes on: every slot is there, uav_0's black
        assert set(obs) == set(env.possible_agents)
        assert not any(term.values()) and not any(trunc.values())
        obs, rew, term, trunc, info = env.step(dict.fromkeys(env.possible_agents, 0))
        assert rew["uav_0"] == 0.0 and not obs["uav_0"].any()
    assert all(term[a] or trunc[a] for a in env.possible_agents)  # one end for all slots


def test_sb3_vector_env_keeps_the_ended_episodes_infos(user_path):
    """At an episode's end SB3 sees that episode's infos (outcome, step), not the next
    episode's reset infos that SuperSuit's auto-reset would merge over them."""
    pytest.importorskip("supersuit")
    sb3_example = example("train_sb3_ppo")
    venv = sb3_example.make_vec_env(sb3_example.Args(copies=1))
    venv.reset()
    ended = []
    for _ in range(3 * 20):
        _, _, dones, infos = venv.step(np.zeros(venv.num_envs, int))
        ended += [info for done, info in zip(dones, infos) if done]
    assert ended and all(i["outcome"] in ("success", "timeout", "crash") for i in ended)
    assert all(i["step"] >= 1 and "terminal_observation" in i for i in ended)
    venv.close()


def test_sb3_ppo_trains_through_supersuit_and_plays_in_compare(user_path, torch_threads):
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("supersuit")
    from policies.adapters import SB3Policy

    model_path = user_path / "ppo.zip"
    args = example("train_sb3_ppo").main(["--steps", "3000", "--out", str(model_path)])
    assert model_path.exists()
    assert isinstance(as_policy(SB3Policy.load(model_path).model), SB3Policy)
    write_module(user_path, "my_ppo", f"""
        from policies.adapters import SB3Policy
        policy = SB3Policy.load({str(model_path)!r}, name="ppo")
    """)
    flags = [f"--env=n_agents={args.n_agents}", *SMALL_FLAGS]
    ppo = rows(run_compare(user_path, "my_ppo:policy,random", 4, *flags))["ppo"]
    assert ppo["episodes"] == 4 and ppo["errors"] == 0
    assert ppo["crashes"] == 0  # SB3Policy masks the moves that would crash

    # the model on a map it was not trained for: a clear failure per episode, no crash
    other = [f"--env=n_agents={args.n_agents}", "--env=grid_size=12", "--env=n_nodes=16"]
    report = run_compare(user_path, "my_ppo:policy", 2, *other)
    assert rows(report)["ppo"]["errors"] == 2
    assert "'ppo'" in report["episodes"][0]["error"]


def test_sb3_load_names_a_missing_file_and_an_unknown_algorithm(tmp_path):
    pytest.importorskip("stable_baselines3")
    from policies.adapters import SB3Policy

    with pytest.raises(FileNotFoundError, match=r"no SB3 model at '.*nope.zip'"):
        SB3Policy.load(tmp_path / "nope.zip")
    (tmp_path / "m.zip").write_bytes(b"")
    with pytest.raises(ValueError, match=r"unknown SB3 algorithm 'XYZ'; known: \[.*'PPO'"):
        SB3Policy.load(tmp_path / "m.zip", algorithm="XYZ")


def test_maskable_ppo_on_the_gymnasium_view_plays_as_a_planner(torch_threads):
    pytest.importorskip("sb3_contrib")
    import torch
    from sb3_contrib import MaskablePPO

    from policies.adapters import SB3Policy, as_policy

    torch.set_num_threads(1)
    env = gymnasium.make(GYM_ENV_ID, **SMALL)  # MaskablePPO reads env.action_masks()
    model = MaskablePPO("MultiInputPolicy", env, n_steps=128, batch_size=64, n_epochs=2,
                        seed=0, device="cpu")
    model.learn(256)
    policy = as_policy(model, name="maskable-ppo")  # trained on the whole Dict: fed it
    assert isinstance(policy, SB3Policy) and policy.obs_key is None
    assert SB3Policy(model, obs_key="observation").obs_key == "observation"
    results = compare([policy], episodes=3, seed=0, env_overrides=SMALL)
    assert [e.outcome for e in results.episodes if e.outcome in ("error", "crash")] == []



def test_sb3_view_refuses_missing_and_unknown_agents_before_stepping():
    env = SB3View(uanet_swarm.parallel_env(n_agents=2, **SMALL))
    env.reset(seed=0)
    world = env.unwrapped.world
    for actions, message in [({"uav_0": 0}, "no action for live agent 'uav_1'"),
                             ({"uav_0": 0, "uav_1": 0, "uav_9": 0}, "unknown agent 'uav_9'"),
                             ([0, 0], "actions must be a dict")]:
        with pytest.raises(ValueError, match=re.escape(message)):
            env.step(actions)
        assert world.t == 0 and env.agents == ["uav_0", "uav_1"]
    env.step({"uav_0": 0, "uav_1": 0})
    assert world.t == 1


def sb3_models():
    """Untrained PPO models on the Dict observation and on its ``"observation"`` Box."""
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    dict_env = UanetGymEnv(**SMALL)
    box = dict_env.observation_space["observation"]
    box_env = gymnasium.wrappers.TransformObservation(dict_env, lambda o: o["observation"],
                                                      box)
    return (PPO("MultiInputPolicy", dict_env, n_steps=64, batch_size=64, device="cpu"),
            PPO("MlpPolicy", box_env, n_steps=64, batch_size=64, device="cpu"))


def test_sb3_policy_refuses_bad_arguments(torch_threads):
    from policies.adapters import SB3Policy

    on_dict, on_box = sb3_models()
    with pytest.raises(ValueError, match=r"\['observation', 'action_mask'\], got 'bogus'"):
        SB3Policy(on_dict, obs_key="bogus")
    with pytest.raises(ValueError, match=r"\['observation', 'action_mask'\], got 'bogus'"):
        SB3Policy(on_box, obs_key="bogus")
    with pytest.raises(ValueError, match="obs_key=None .* observation_space is Box"):
        SB3Policy(on_box, obs_key=None)
    for flag in ("deterministic", "use_mask"):
        with pytest.raises(ValueError, match=f"{flag} must be a bool, got 'no'"):
            SB3Policy(on_box, **{flag: "no"})
    for bad in (5, ""):
        with pytest.raises(ValueError, match=f"name must be a non-empty str, got {bad!r}"):
            SB3Policy(on_box, name=bad)
    with pytest.raises(ValueError, match="name must be a non-empty str, got 5"):
        as_policy(on_box, name=5)
    assert SB3Policy(on_dict).obs_key is None and SB3Policy(on_box).obs_key == "observation"
    assert SB3Policy(on_dict, obs_key="action_mask").obs_key == "action_mask"

@pytest.mark.parametrize("name, argv, needle", [
    ("torchrl_rollout", ["--steps", "0"], "--steps must be >= 1"),
    ("torchrl_rollout", ["--n-agents", "0"], "invalid n_agents=0"),
    ("train_sb3_ppo", ["--copies", "0"], "got --copies 0"),
    ("train_sb3_ppo", ["--steps", "0"], "got --steps 0"),
    ("train_sb3_ppo", ["--n-nodes", "1"], "invalid n_nodes=1"),
])
def test_the_examples_refuse_bad_arguments_by_name(user_path, capsys, name, argv, needle):
    with pytest.raises(SystemExit) as stop:
        example(name).main(argv)
    assert stop.value.code == 2 and needle in capsys.readouterr().err
    assert not (user_path / "runs").exists()


# --- TorchRL -------------------------------------------------------------------------------
@pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested:UserWarning")
def test_torchrl_rollout_through_pettingzoo_wrapper(user_path):
    pytest.importorskip("torchrl")
    torchrl_example = example("torchrl_rollout")
    k, steps, group = 3, 30, torchrl_example.GROUP
    data, actor = torchrl_example.rollout(steps, seed=0, n_agents=k, **SMALL)
    g, c = SMALL["grid_size"], 4
    assert data.batch_size == (steps,)
    expected = {
        (group, "observation", "observation"): (steps, k, c, g, g),
        (group, "action_mask"): (steps, k, 9),
        (group, "mask"): (steps, k),
        (group, "action"): (steps, k),
        ("next", group, "reward"): (steps, k, 1),
        ("next", group, "done"): (steps, k, 1),
        ("next", group, "info", "fnc"): (steps, k),
        ("next", group, "info", "outcome"): (steps, k),
        ("next", group, "info", "nc"): (steps, k, SMALL["n_nodes"]),
        ("next", "done"): (steps, 1),
    }
    for key, shape in expected.items():
        assert tuple(data[key].shape) == shape, key
    chosen = data[group, "action_mask"].gather(-1, data[group, "action"].unsqueeze(-1))
    assert chosen.all()  # the masked head never picks a forbidden move
    assert data["next", "done"].any()  # episodes end and the wrapper resets

    # the same actor as a planner, on the bare ParallelEnv, in the harness
    from policies.adapters import TorchRLPolicy

    assert isinstance(as_policy(actor), TorchRLPolicy)

    results = compare([TorchRLPolicy(actor, name="torchrl-mlp")], episodes=3, seed=0,
                      env_overrides={"n_agents": k, **SMALL})
    assert [e.outcome for e in results.episodes if e.outcome in ("error", "crash")] == []


@pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested:UserWarning")
def test_torchrl_wrapper_returns_the_global_state(user_path):
    pytest.importorskip("torchrl")
    import torch
    from torchrl.envs import PettingZooWrapper

    swarm = NumericInfos(uanet_swarm.parallel_env(n_agents=2, **SMALL))
    wrapped = PettingZooWrapper(swarm, use_mask=True, done_on_any=False, seed=4,
                                categorical_actions=True, return_state=True)
    td = wrapped.reset()
    assert torch.equal(td["state"], torch.from_numpy(swarm.unwrapped.state()))
    td = wrapped.rand_step(td)
    assert torch.equal(td["next", "state"], torch.from_numpy(swarm.unwrapped.state()))
    assert tuple(td["state"].shape) == (4, SMALL["grid_size"], SMALL["grid_size"])


@pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested:UserWarning")
def test_torchrl_policy_sees_what_the_wrapper_gives(user_path):
    pytest.importorskip("torchrl")
    import torch
    from torchrl.envs import PettingZooWrapper

    from policies.adapters import TorchRLPolicy

    group = example("torchrl_rollout").GROUP
    swarm = NumericInfos(uanet_swarm.parallel_env(n_agents=2, **SMALL))
    wrapped = PettingZooWrapper(swarm, use_mask=True, done_on_any=False, seed=4)
    td = wrapped.reset()
    seen = {}

    def spy(tensordict):
        seen.update({key: tensordict[key].clone() for key in tensordict.keys(True, True)})
        tensordict[group, "action"] = torch.zeros(2, dtype=torch.int64)
        return tensordict

    bare = uanet_swarm.parallel_env(n_agents=2, **SMALL)
    observations, infos = bare.reset(options={"episode": swarm.unwrapped.episode})
    policy = TorchRLPolicy(spy)
    policy.reset(bare)
    assert policy.act(observations, infos) == {"uav_0": 0, "uav_1": 0}
    for key in [(group, "observation", "observation"), (group, "action_mask"), (group, "mask")]:
        assert torch.equal(seen[key], td[key]), key



def test_torchrl_policy_refuses_bad_arguments():
    pytest.importorskip("torchrl")
    from torchrl.envs.utils import ExplorationType

    from policies.adapters import TorchRLPolicy

    def module(td):
        return td

    for bad in ("bogus", None):
        with pytest.raises(ValueError, match=rf"exploration types \[.*'random'.*\], got "
                                             rf"{re.escape(repr(bad))}"):
            TorchRLPolicy(module, exploration=bad)
    for bad in ("uav_0", [], ["uav_0", "uav_0"], ["uav_0", 1], 3):
        with pytest.raises(ValueError, match=re.escape(f"agents must be a non-empty sequence "
                                                       f"of distinct agent names (str), got "
                                                       f"{bad!r}")):
            TorchRLPolicy(module, agents=bad)
    for bad in (5, ""):
        with pytest.raises(ValueError, match=f"group must be a non-empty str, got {bad!r}"):
            TorchRLPolicy(module, group=bad)
    from tensordict.nn import TensorDictModule

    reads_uav = TensorDictModule(lambda x: x, in_keys=[("uav", "observation", "observation")],
                                 out_keys=[("uav", "action")])
    with pytest.raises(ValueError, match=r"group 'nope' is not what the module reads: its "
                                         r"in_keys are under \['uav'\]"):
        TorchRLPolicy(reads_uav, group="nope")
    assert TorchRLPolicy(reads_uav).group == "uav"
    assert TorchRLPolicy(module, exploration="RANDOM").exploration == "random"
    assert TorchRLPolicy(module, exploration=ExplorationType.MODE).exploration == "mode"


def test_torchrl_policy_keeps_the_agents_it_was_given():
    pytest.importorskip("torchrl")
    import torch

    from policies.adapters import TorchRLPolicy

    def module(td):
        td["uav", "action"] = torch.tensor([1, 2])
        return td

    env = uanet_swarm.parallel_env(n_agents=2, **SMALL)
    observations, infos = env.reset(seed=1)
    given = TorchRLPolicy(module, agents=("uav_1", "uav_0"))
    given.reset(env)
    assert given.agents == ["uav_1", "uav_0"]
    assert given.act(observations, infos) == {"uav_1": 1, "uav_0": 2}
    default = TorchRLPolicy(module)
    default.reset(env)
    assert default.act(observations, infos) == {"uav_0": 1, "uav_1": 2}
    stranger = TorchRLPolicy(module, agents=["uav_0", "uav_7"])
    with pytest.raises(ValueError, match=r"agents \['uav_7'\] are not the env's"):
        stranger.reset(env)

# --- Tianshou --------------------------------------------------------------------------------
def test_tianshou_pettingzoo_env_through_the_aec_env():
    pytest.importorskip("tianshou")
    from tianshou.env import PettingZooEnv

    env = PettingZooEnv(uanet_swarm.env(n_agents=2, **SMALL))
    obs, info = env.reset(seed=2)
    assert obs["agent_id"] == "uav_0" and len(obs["mask"]) == 9
    assert np.shape(obs["obs"]) == (4, SMALL["grid_size"], SMALL["grid_size"])
    rng = np.random.default_rng(0)
    for _ in range(2 * SMALL["max_steps"]):
        obs, rewards, terminated, truncated, info = env.step(
            int(rng.choice(np.flatnonzero(obs["mask"]))))
        assert len(rewards) == 2
        if terminated or truncated:
            break
    assert terminated or truncated


def test_sb3_view_truncates_an_episode_cut_at_max_steps():
    """An episode that reaches the step limit is truncated, not terminated (SB3 then
    bootstraps from its last observation), with ``TimeLimit.truncated`` in its infos."""
    env = SB3View(uanet_swarm.parallel_env(mobility="synthetic", max_steps=3,
                                           obstacle_density=0.0, n_nodes=40,
                                           comm_range=1.0))
    env.reset(seed=0)
    steps = 0
    while env.agents:
        _, _, term, trunc, info = env.step({a: 0 for a in env.agents})
        steps += 1
    assert steps == 3 and all(trunc.values()) and not any(term.values())
    assert all(i["TimeLimit.truncated"] for i in info.values())


def test_gymnasium_view_keeps_its_stream_after_a_failed_reset():
    """A seedless reset that fails leaves the view's seed stream as it was: the next one
    plays the episode it would have played without the failure."""
    from uanet_swarm.mobility.synthetic import SyntheticMobility

    class Flaky:
        max_speed = 1

        def __init__(self):
            self.inner, self.fail = SyntheticMobility(), False

        def episode(self, *args):
            if self.fail:
                raise ValueError("mobility down")
            return self.inner.episode(*args)

    def next_observation(fail_once: bool) -> np.ndarray:
        mobility = Flaky()
        env = UanetGymEnv(mobility=mobility)
        env.reset(seed=3)
        if fail_once:
            mobility.fail = True
            with pytest.raises(ValueError, match="mobility down"):
                env.reset()
            mobility.fail = False
        return env.reset()[0]["observation"]

    np.testing.assert_array_equal(next_observation(False), next_observation(True))


def test_torchrl_adapter_lines_up_actions_with_agents_when_one_has_crashed():
    """The module sees every agent's row; a crashed agent's (uav_0 here) is all zeros
    with an all-True action mask and ``mask`` False, and its answer row is skipped, so
    uav_1 gets row 1. ``exploration`` sets the module's exploration type."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("torchrl")
    from torchrl.envs.utils import ExplorationType, exploration_type

    from policies.adapters import TorchRLPolicy

    env = uanet_swarm.parallel_env(n_agents=2, **SMALL)
    obs, infos = env.reset(seed=1)
    seen = {}

    def module(td):
        seen.update({key: td[key].clone() for key in td.keys(True, True)})
        seen["exploration"] = exploration_type()
        td["uav", "action"] = torch.tensor([3, 4])
        return td

    policy = TorchRLPolicy(module)
    policy.reset(env)
    assert policy.act({"uav_1": obs["uav_1"]}, {"uav_1": infos["uav_1"]}) == {"uav_1": 4}
    assert seen["uav", "mask"].tolist() == [False, True]
    assert seen["uav", "action_mask"][0].all()
    assert not seen["uav", "observation", "observation"][0].any()
    for name, kind in (("random", ExplorationType.RANDOM),
                       ("deterministic", ExplorationType.DETERMINISTIC)):
        policy = TorchRLPolicy(module, exploration=name)
        policy.reset(env)
        assert policy.act(obs, infos) == {"uav_0": 3, "uav_1": 4}
        assert seen["exploration"] == kind


def test_sb3_adapter_samples_when_not_deterministic_and_keeps_to_the_mask():
    """``deterministic=False`` samples the policy's distribution (over the moves the mask
    allows); ``True`` is its most probable move; unmasked, the flag goes to ``predict``."""
    pytest.importorskip("stable_baselines3")
    import torch
    from stable_baselines3 import PPO

    from policies.adapters import SB3Policy

    env = uanet_swarm.parallel_env(**SMALL)
    obs, infos = env.reset(seed=1)

    class Box(gymnasium.Env):
        observation_space = env.observation_space("uav_0")["observation"]
        action_space = gymnasium.spaces.Discrete(9)

    torch.manual_seed(0)
    model = PPO("MlpPolicy", Box(), n_steps=8, batch_size=8, device="cpu", seed=0)
    sampled = {SB3Policy(model, deterministic=False).act(obs, infos)["uav_0"]
               for _ in range(60)}
    assert len({SB3Policy(model).act(obs, infos)["uav_0"] for _ in range(10)}) == 1
    assert len(sampled) > 1 and all(obs["uav_0"]["action_mask"][a] for a in sampled)

    class Fake:
        observation_space = Box.observation_space

        def __init__(self):
            self.calls = []

        def predict(self, observation, deterministic=True):
            self.calls.append(deterministic)
            return np.zeros(len(observation), int), None

    for flag in (True, False):
        fake = Fake()
        SB3Policy(fake, use_mask=False, deterministic=flag).act(obs, infos)
        assert fake.calls == [flag]

    # a value-based model: its epsilon-greedy over the allowed moves, as SB3's predict
    from stable_baselines3 import DQN

    dqn = DQN("MlpPolicy", Box(), device="cpu", seed=0, learning_starts=0)
    dqn.exploration_rate = 0.5
    greedy = {SB3Policy(dqn).act(obs, infos)["uav_0"] for _ in range(10)}
    explored = {SB3Policy(dqn, deterministic=False).act(obs, infos)["uav_0"]
                for _ in range(60)}
    assert len(greedy) == 1 and greedy < explored
    assert all(obs["uav_0"]["action_mask"][a] for a in explored)
    for use_mask in (True, False):  # SB3's predict samples the (seeded) action space
        runs = [[(e.outcome, e.steps, e.final_fnc) for e in compare(
            [SB3Policy(dqn, deterministic=False, use_mask=use_mask)], episodes=4,
            env_overrides=SMALL).episodes] for _ in range(2)]
        assert runs[0] == runs[1], use_mask


def test_callables_get_the_infos_however_they_take_them():
    """A function of (observations, infos), of ``*args`` or positional-only gets the
    infos; an agent-wise one gets its own agent's; ``policy(obs, infos)`` is ``act``; an
    answer that is not a dict is a PolicyError naming the planner and the type."""
    from policies.base import n_positional_args

    env = uanet_swarm.parallel_env(n_agents=2, **SMALL)
    obs, infos = env.reset(seed=1)
    seen = []

    def positional_only(o, i, /):
        seen.append(i)
        return {a: 0 for a in o}

    for function in (lambda o, i: seen.append(i) or {a: 0 for a in o},
                     lambda *args: seen.append(args[1]) or {a: 0 for a in args[0]},
                     positional_only):
        assert n_positional_args(function) == 2
        seen.clear()
        policy = FunctionPolicy(function)
        assert checked_actions(policy, obs, infos) == {"uav_0": 0, "uav_1": 0}
        assert policy(obs, infos) == {"uav_0": 0, "uav_1": 0}
        assert seen == [infos, infos] and seen[0] is infos
    own = {}
    checked_actions(AgentwisePolicy(lambda o, info: own.setdefault(id(o), info) and 0),
                    obs, infos)
    assert all(own[id(obs[a])] is infos[a] for a in obs)
    for bad, kind in ((0, "int"), (("uav_0", "uav_1"), "tuple")):
        with pytest.raises(PolicyError, match=f"policy 'bad' returned {kind}, expected a dict"):
            checked_actions(FunctionPolicy(lambda o, i, b=bad: b, name="bad"), obs, infos)


def test_torchrl_modules_and_one_hot_answers_are_understood():
    torch = pytest.importorskip("torch")
    pytest.importorskip("torchrl")
    from tensordict.nn import TensorDictModule

    from policies.adapters import TorchRLPolicy

    module = TensorDictModule(torch.nn.Identity(), in_keys=["x"], out_keys=["y"])
    assert isinstance(as_policy(module), TorchRLPolicy)
    env = uanet_swarm.parallel_env(n_agents=2, **SMALL)
    obs, infos = env.reset(seed=1)

    def one_hot(td):
        td["uav", "action"] = torch.nn.functional.one_hot(torch.tensor([2, 7]), 9)
        return td

    policy = TorchRLPolicy(one_hot)
    policy.reset(env)
    assert policy.act(obs, infos) == {"uav_0": 2, "uav_1": 7}
