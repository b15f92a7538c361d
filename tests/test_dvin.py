"""DVIN: the VI module is value iteration, gradients, learning, reproducibility, checkpoints."""

from __future__ import annotations

import copy
import json
import math
import os
import re
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import policies.dvin as dvin_module
from policies.base import Policy
from policies.dvin import (
    DVIN,
    CheckpointError,
    DVINConfig,
    DVINPolicy,
    load_checkpoint,
    model_input,
    move_kernels,
    observe_for,
    read_checkpoint,
    save_checkpoint,
)
from policies.train import TrainConfig, evaluate, load_training_checkpoint, read_log, train
from uanet_swarm import EnvConfig, World
from uanet_swarm.core import ACTION_DELTAS

torch.set_num_threads(2)

GAMMA = 0.9
CRASH = -1.0  # DVINConfig.out_of_map_value
#: A small scenario so that training tests run in seconds.
TINY_ENV = {"grid_size": 10, "n_nodes": 8, "comm_range": 3.0, "max_steps": 8}


def classical_value_iteration(reward: np.ndarray, gamma: float, k: int) -> np.ndarray:
    """Eqs. 1-3 on the grid MDP, independently of torch: 9 deterministic moves, reward
    R(s') of the cell reached; a move off the map earns the crash reward and ends."""
    g = reward.shape[0]
    value = np.zeros_like(reward)
    for _ in range(k):
        q = np.empty((len(ACTION_DELTAS), g, g))
        for a, (dr, dc) in enumerate(ACTION_DELTAS):
            for r in range(g):
                for c in range(g):
                    nr, nc = r + dr, c + dc
                    inside = 0 <= nr < g and 0 <= nc < g
                    # Eq. 1 with P(s'|s,a) = 1 for the move's cell
                    q[a, r, c] = reward[nr, nc] + gamma * value[nr, nc] if inside else CRASH
        value = q.max(axis=0)  # Eq. 2
    return value


def hand_set_model(k: int) -> DVIN:
    model = DVIN(DVINConfig(vi_iterations=k))
    with torch.no_grad():
        model.vi.weight.copy_(move_kernels(GAMMA))
    return model


@pytest.mark.parametrize("grad", [False, True], ids=["inference", "training"])
def test_vi_module_equals_classical_value_iteration(grad):
    rng = np.random.default_rng(0)
    g, k = 9, 12
    reward = rng.normal(-0.2, 0.5, (g, g))
    reward[2, 6] = 3.0  # a known goal
    model = hand_set_model(k)
    r = torch.tensor(reward[None, None], dtype=torch.float32, requires_grad=grad)
    with torch.set_grad_enabled(grad):
        v = model.value_iteration(r)[0, 0].detach().numpy()
    np.testing.assert_allclose(v, classical_value_iteration(reward, GAMMA, k), atol=1e-4)


@pytest.mark.skipif(dvin_module._compiled_backups is None, reason="needs numba")
@pytest.mark.parametrize("weights", ["shipped", "random"])
def test_compiled_backups_match_the_torch_loop(weights, monkeypatch):
    """Inference's compiled VI loop against the torch loop it replaces (training's forward),
    on real reward maps: the same values (to the bit on this project's machines, where it
    sums in MKL's order; ``benchmarks/bench_backups.py`` prints that check) and decisions;
    a NaN propagates as in ``torch.amax``."""
    compiled_backups = dvin_module._compiled_backups
    policy = DVINPolicy(threads=None)
    model = policy.model
    if weights == "random":
        torch.manual_seed(0)
        model = DVIN(policy.config)
    world = World.from_seeds(EnvConfig(split="test"), range(20))
    x = model_input(observe_for(world, model.config)[:, 0], model.config, 1.0)
    cells = torch.as_tensor(world.agent_pos[:, 0])
    with torch.no_grad():
        compiled = model.value_iteration(model.reward_map(x))
        q_compiled = model.action_values(compiled[:, 0], cells)
        monkeypatch.setattr(dvin_module, "_compiled_backups", None)
        loop = model.value_iteration(model.reward_map(x))
        q_loop = model.action_values(loop[:, 0], cells)
    torch.testing.assert_close(compiled, loop, rtol=0, atol=2e-6)
    assert torch.equal(q_compiled.argmax(1), q_loop.argmax(1))
    q_reward = np.zeros((9, 1, 4, 4), np.float32)
    q_reward[3, 0, 1, 2] = np.nan
    value = compiled_backups(q_reward, np.full((9, 9), 0.1, np.float32), 2)
    want = torch.amax(torch.from_numpy(q_reward[:, 0]), 0)  # one backup from V = 0 ...
    assert np.isnan(value[0, 1, 2]) and torch.isnan(want[1, 2])
    assert np.isnan(value).sum() > 1  # ... and the second spreads it to the neighbours
    import numba

    with pytest.raises(numba.core.errors.TypingError):  # float32 only, never a silent cast
        compiled_backups(q_reward.astype(np.float64), np.full((9, 9), 0.1), 2)


def test_move_kernels_give_each_action_its_own_cell():
    """Q(s, a) = R(s') + gamma V(s') with s' = s + ACTION_DELTAS[a], action by action (V
    alone would not notice mirrored or permuted taps)."""
    rng = np.random.default_rng(1)
    reward, value = rng.normal(size=(2, 7, 7))
    stack = torch.tensor(np.stack([reward, value])[None], dtype=torch.float64)
    q = F.conv2d(stack, move_kernels(GAMMA).double(), padding=1)[0].numpy()
    for a, (dr, dc) in enumerate(ACTION_DELTAS):
        for r in range(1, 6):
            for c in range(1, 6):
                want = reward[r + dr, c + dc] + GAMMA * value[r + dr, c + dc]
                assert q[a, r, c] == pytest.approx(want, abs=1e-6), (a, r, c)  # float32 gamma


def test_action_values_read_poss_and_value_off_map_cells():
    model = DVIN(DVINConfig(out_of_map_value=-7.0))
    value = torch.arange(16.0).view(1, 4, 4)
    q = model.action_values(value, torch.tensor([[0, 3]]))[0]  # north-east corner
    for a, (dr, dc) in enumerate(ACTION_DELTAS):
        r, c = dr, 3 + dc
        expected = value[0, r, c] if 0 <= r < 4 and 0 <= c < 4 else -7.0
        assert q[a] == expected


def test_hand_written_backward_matches_autograd():
    torch.manual_seed(0)
    model = DVIN(DVINConfig(vi_iterations=6)).double()
    reward = torch.randn(3, 1, 7, 7, dtype=torch.float64, requires_grad=True)
    out = model.value_iteration(reward)
    go = torch.randn_like(out)
    got = torch.autograd.grad(out, (reward, model.vi.weight), go)

    w = model.vi.weight
    q_reward = F.conv2d(F.pad(reward, (1, 1, 1, 1), value=CRASH), w[:, :1])
    value = torch.zeros_like(reward)
    for _ in range(6):
        value = torch.amax(q_reward + F.conv2d(value, w[:, 1:], padding=1), 1, keepdim=True)
    want = torch.autograd.grad(value, (reward, w), go)
    torch.testing.assert_close(out, value)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b)


def test_gradients_reach_every_parameter():
    torch.manual_seed(0)
    config = DVINConfig(vi_iterations=5, hidden_channels=8, history=2, fnc_field=True,
                        coords=True)
    model = DVIN(config)
    x = torch.rand(4, config.in_channels, 10, 10)
    q = model.q_values(x, torch.tensor([[0, 0], [5, 5], [9, 2], [3, 9]]))
    (q ** 2).sum().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def tiny_config(**changes) -> TrainConfig:
    values = dict(dvin=DVINConfig(vi_iterations=10, hidden_channels=16, fnc_field=True),
                  epochs=1, episodes_per_epoch=32, batch_worlds=16, train_episodes=32,
                  eval_episodes=0, env=TINY_ENV, threads=2, seed=1)
    values.update(changes)
    return TrainConfig(**values)


@pytest.mark.parametrize("targets,time_expanded,gain", [
    ("returns", False, 0.15), ("oracle", False, 0.15), ("imitation", False, 0.15),
    ("returns", True, 0.1)])
def test_short_training_on_tiny_episode_set_improves_success(tmp_path, targets,
                                                             time_expanded, gain):
    """The paper's episodic returns, Q regressed on the EM's Q* of all 9 actions, and
    imitation of the EM's optimal actions; the time-expanded module from random init
    too (measured: +12.5 points)."""
    dvin = DVINConfig(vi_iterations=8 if time_expanded else 10, hidden_channels=16,
                      fnc_field=True, time_expanded=time_expanded)
    config = tiny_config(epochs=6, episodes_per_epoch=64, targets=targets, dvin=dvin)
    env = config.env_config("train")
    torch.manual_seed(config.seed)
    episodes = range(config.train_episodes)
    before = evaluate(DVINPolicy(model=DVIN(config.dvin)), env, episodes).success_rate
    model = train(config, tmp_path, progress=False)
    after = evaluate(DVINPolicy(model=model), env, episodes).success_rate
    assert after >= before + gain, (before, after)


def _weights(model: DVIN) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in model.state_dict().items()}


def _scripted_evaluation(monkeypatch, run: Path, rates: list[float]) -> None:
    """``train``'s held-out evaluation replaced by ``rates[epoch]`` (the epoch read off
    the run's log.csv, which gets its row after the evaluation)."""
    import csv

    import policies.train as train_module

    def evaluation(policy, config, seeds, batch_worlds=100):
        log = run / "log.csv"
        epoch = len(list(csv.DictReader(log.open()))) if log.exists() else 0
        return train_module.Evaluation(rates[epoch], -0.5, 3.0, {"timeout": len(seeds)},
                                       np.zeros(len(seeds), bool))

    monkeypatch.setattr(train_module, "evaluate", evaluation)


def _best_epoch(run: Path) -> int:
    return json.loads(read_checkpoint(run / "best.safetensors")[1]["epoch"])


def _log_column(run: Path, column: str) -> list[str]:
    import csv

    return [row[column] for row in csv.DictReader((run / "log.csv").open())]


SMALL_TRAIN = dict(dvin=DVINConfig(vi_iterations=3, hidden_channels=4), episodes_per_epoch=8,
                   batch_worlds=4, train_episodes=8, eval_episodes=2, threads=1)


def test_best_is_the_first_epoch_of_the_best_held_out_rate_across_resumes(tmp_path,
                                                                         monkeypatch):
    """best.safetensors: the epoch of the highest evaluation success, the first of equal
    ones; a resumed run remembers the rates logged before it (a worse epoch after the
    resume does not replace best); log.csv counts the episodes trained so far."""
    run = tmp_path / "tie"
    _scripted_evaluation(monkeypatch, run, [0.5, 0.5, 0.25])
    train(tiny_config(epochs=3, **SMALL_TRAIN), run, progress=False)
    assert _best_epoch(run) == 0
    assert _log_column(run, "episodes") == ["8", "16", "24"]
    assert _log_column(run, "eval_success_rate") == ["0.5", "0.5", "0.25"]
    run = tmp_path / "resumed"
    _scripted_evaluation(monkeypatch, run, [0.5, 0.25, 0.25])
    train(tiny_config(epochs=1, **SMALL_TRAIN), run, progress=False)
    train(tiny_config(epochs=3, **SMALL_TRAIN), run, resume=True, progress=False)
    assert _best_epoch(run) == 0 and _log_column(run, "epoch") == ["1", "2", "3"]


def test_a_resume_drops_log_rows_after_its_checkpoints_epoch(tmp_path, monkeypatch):
    """A run whose last checkpoint is older than its log (epoch 2's row written, its
    checkpoint lost) resumes from the checkpoint with one row per epoch."""
    run = tmp_path / "run"
    _scripted_evaluation(monkeypatch, run, [0.5, 0.25, 0.25])
    train(tiny_config(epochs=1, **SMALL_TRAIN), run, progress=False)
    epoch_1 = (run / "checkpoint.safetensors").read_bytes()
    train(tiny_config(epochs=2, **SMALL_TRAIN), run, resume=True, progress=False)
    (run / "checkpoint.safetensors").write_bytes(epoch_1)
    train(tiny_config(epochs=2, **SMALL_TRAIN), run, resume=True, progress=False)
    assert _log_column(run, "epoch") == ["1", "2"]


def test_a_resume_refuses_a_log_that_is_not_its_runs(tmp_path):
    """The best held-out success so far comes from the log: a missing, cut or edited
    log.csv is refused on resume, naming it, and no file changes; the epochs done are the
    checkpoint's, not the log's (which may hold one row more)."""
    from policies.train import completed_epochs

    run = tmp_path / "run"
    train(tiny_config(epochs=1), run, progress=False)
    epoch_1 = (run / "checkpoint.safetensors").read_bytes()
    train(tiny_config(epochs=2), run, resume=True, progress=False)
    assert completed_epochs(run) == 2 and completed_epochs(tmp_path / "none") == 0
    log = (run / "log.csv").read_text()
    header, first, second = log.strip().splitlines()
    edited = second.split(",")
    edited[3] = str(float(edited[3]) + 1.0)  # the loss of epoch 2
    for text, match in [
            (None, "no training log at .*log.csv: a resume needs the run's log.csv"),
            (header + "\n", r"has 0 row\(s\), the checkpoint .* is of epoch 2"),
            (f"{header}\n{first}\n", r"has 1 row\(s\)"),
            (f"{header}\n{first}\n{','.join(edited)}\n", "row 2 is not the one the checkpoint")]:
        if text is None:
            (run / "log.csv").unlink()
        else:
            (run / "log.csv").write_text(text)
        before = {f.name: f.read_bytes() for f in run.iterdir()}
        with pytest.raises((ValueError, FileNotFoundError), match=match):
            train(tiny_config(epochs=3), run, resume=True, progress=False)
        assert {f.name: f.read_bytes() for f in run.iterdir()} == before
    (run / "log.csv").write_text(log)
    (run / "checkpoint.safetensors").write_bytes(epoch_1)  # epoch 2's checkpoint lost
    assert completed_epochs(run) == 1  # with two log rows


def test_seeded_run_is_reproducible_and_resumes_exactly(tmp_path):
    torch.manual_seed(tiny_config().seed)
    initial = _weights(DVIN(tiny_config().dvin))  # train()'s seeded initial model
    one = _weights(train(tiny_config(epochs=2), tmp_path / "a", progress=False))
    two = _weights(train(tiny_config(epochs=2), tmp_path / "b", progress=False))
    train(tiny_config(epochs=1), tmp_path / "c", progress=False)
    first_row = (tmp_path / "c" / "log.csv").read_text().splitlines()[1]
    resumed = _weights(train(tiny_config(epochs=2), tmp_path / "c", resume=True,
                             progress=False))
    assert any(not torch.equal(initial[k], one[k]) for k in one)  # training changed it
    for key in one:
        assert torch.equal(one[key], two[key]), key
        assert torch.equal(one[key], resumed[key]), key
    rows = (tmp_path / "c" / "log.csv").read_text().strip().splitlines()
    assert len(rows) == 3  # header + 2 epochs, no duplicate after resume
    # epoch 1 was not run again (its row, timing included, is the first run's), and
    # epoch 2 continued from its state: the same losses and rewards as the straight run
    assert rows[1] == first_row
    straight = (tmp_path / "a" / "log.csv").read_text().strip().splitlines()
    assert rows[2].rsplit(",", 1)[0] == straight[2].rsplit(",", 1)[0]  # all but seconds
    before = {f.name: f.read_bytes() for f in (tmp_path / "c").iterdir()}
    with pytest.raises(ValueError, match="already holds a run"):  # no silent overwrite
        train(tiny_config(epochs=2), tmp_path / "c", progress=False)
    with pytest.raises(ValueError, match=r"lr=0\.01 \(now 0\.001\).*dvin\.history=0 \(now 1\)"):
        other = tiny_config(epochs=3, lr=0.001)
        train(replace(other, dvin=replace(other.dvin, history=1)), tmp_path / "c",
              resume=True, progress=False)
    assert {f.name: f.read_bytes() for f in (tmp_path / "c").iterdir()} == before


def test_saved_weights_round_trip(tmp_path):
    model = DVIN(DVINConfig(hidden_channels=8, history=1))
    save_checkpoint(tmp_path / "w.safetensors", model)
    loaded, meta = load_checkpoint(tmp_path / "w.safetensors")
    assert loaded.config == model.config and json.loads(meta["dvin_config"])["history"] == 1
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value)


def test_a_crash_mid_write_leaves_the_last_good_checkpoint(tmp_path, monkeypatch):
    import safetensors.torch

    path = tmp_path / "w.safetensors"
    save_checkpoint(path, DVIN(DVINConfig(hidden_channels=8)))
    good = path.read_bytes()

    def crash(tensors, filename, metadata=None):  # half a file on disk, then the crash
        with open(filename, "wb") as f:
            f.write(b"\x00" * 1000)
        raise KeyboardInterrupt

    monkeypatch.setattr(safetensors.torch, "save_file", crash)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, DVIN(DVINConfig(hidden_channels=8, history=1)))
    assert path.read_bytes() == good and DVINPolicy(path).config.history == 0
    assert [f.name for f in tmp_path.iterdir()] == ["w.safetensors"]  # no temp file left


@pytest.mark.filterwarnings("ignore:.*version 1 checkpoint:UserWarning")  # the shape fixture
def test_corrupted_or_foreign_checkpoints_are_refused(tmp_path):
    from safetensors.torch import save_file

    good = tmp_path / "good.safetensors"
    model = DVIN(DVINConfig(hidden_channels=8))
    save_checkpoint(good, model)
    data = good.read_bytes()

    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(data[: len(data) // 2])
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"\x00not a checkpoint" * 10)
    foreign = tmp_path / "foreign.safetensors"
    save_file({"weight": torch.zeros(3)}, str(foreign), metadata={"format": "pt"})
    wrong_shape = tmp_path / "shape.safetensors"
    tensors = {f"model.{k}": v for k, v in model.state_dict().items()}
    tensors["model.reward.weight"] = torch.zeros(2, 8, 1, 1)
    save_file(tensors, str(wrong_shape), metadata={"format": "uanet-swarm-dvin", "version": "1",
                                                   "dvin_config": json.dumps({"hidden_channels":
                                                                              8})})
    flipped = tmp_path / "flipped.safetensors"  # one bit of the last weight: still parses
    flipped.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    edited = tmp_path / "edited.safetensors"  # the header's config, same length: parses
    assert data.count(b'\\"temperature\\": 1.0') == 1
    edited.write_bytes(data.replace(b'\\"temperature\\": 1.0', b'\\"temperature\\": 9.0'))
    tensors_good, metadata = read_checkpoint(good)  # the digest of a good file matches
    unsigned = tmp_path / "unsigned.safetensors"  # version 2 without its digest
    save_file(tensors_good, str(unsigned), metadata={k: v for k, v in metadata.items()
                                                    if k != "sha256"})
    legacy = tmp_path / "legacy.safetensors"  # version 1 (before the digest): loads
    save_file(tensors_good, str(legacy), metadata={**metadata, "version": "1", "sha256": ""})
    with pytest.warns(UserWarning, match="version 1 checkpoint.*without its SHA-256 check"):
        assert DVINPolicy(legacy).config == model.config
    with pytest.raises(ValueError, match="sha256"):
        save_checkpoint(tmp_path / "x.safetensors", model, metadata={"sha256": "0" * 64})
    # correctly signed files that only the later checks can refuse
    signed = {"future": lambda t, m: m.update(version="99"),
              "nan": lambda t, m: t["model.vi.weight"].view(-1)[0].fill_(float("nan")),
              "missing": lambda t, m: t.pop("model.reward.bias"),
              "extra": lambda t, m: t.update({"model.junk": torch.zeros(2)})}
    for name, edit in signed.items():
        (tmp_path / f"{name}.safetensors").write_bytes(data)
        _rewrite(tmp_path / f"{name}.safetensors", edit)
    # a valid file whose header length starts with the pickle byte 0x80 (safetensors
    # reads a header led by spaces) is no pickle
    size = int.from_bytes(data[:8], "little")
    header = data[8:8 + size].strip()
    pad = (128 - (len(header) % 256)) % 256
    spaced = tmp_path / "spaced.safetensors"
    spaced.write_bytes((len(header) + pad).to_bytes(8, "little") + b" " * pad + header
                       + data[8 + size:])
    assert spaced.read_bytes()[0] == 0x80
    assert read_checkpoint(spaced)[1]["sha256"] == read_checkpoint(good)[1]["sha256"]
    padded = (len(header) + pad).to_bytes(8, "little") + header + b" " * pad  # as writers
    cut = tmp_path / "cut_padded.safetensors"  # pad; cut short: damaged, no pickle
    cut.write_bytes((padded + data[8 + size:])[:len(header) // 2])
    assert cut.read_bytes()[0] == 0x80
    with pytest.raises(CheckpointError, match="corrupted or truncated"):
        read_checkpoint(cut)
    pickled = tmp_path / "model.pt"  # torch.save's zip: named as such, never unpickled
    torch.save(model.state_dict(), pickled)
    bare = tmp_path / "model.pkl"
    bare.write_bytes(b"\x80\x04" + b"\x00" * 20)
    for bad, match in ((truncated, "corrupted"), (garbage, "corrupted"),
                       (pickled, r"torch/pickle file \(torch.save\)"),
                       (bare, r"torch/pickle file"),
                       (foreign, "not a DVIN checkpoint"), (wrong_shape, "shape"),
                       (flipped, "SHA-256"), (edited, "SHA-256"), (unsigned, "SHA-256"),
                       (tmp_path / "future.safetensors", "unsupported DVIN checkpoint version "
                                                         "'99'"),
                       (tmp_path / "nan.safetensors", "vi.weight has non-finite values"),
                       (tmp_path / "missing.safetensors", "do not match"),
                       (tmp_path / "extra.safetensors", "do not match")):
        with pytest.raises(CheckpointError, match=match):
            DVINPolicy(bad)


def _adam_state(optimizer: torch.optim.Optimizer) -> dict:
    state = copy.deepcopy(optimizer.state_dict())
    return {"groups": state["param_groups"],
            "state": {i: {k: v.clone() for k, v in s.items()} for i, s in state["state"].items()}}


def _same_state(a: dict, b: dict) -> bool:
    return a["groups"] == b["groups"] and a["state"].keys() == b["state"].keys() and all(
        torch.equal(a["state"][i][k], b["state"][i][k]) for i in a["state"]
        for k in a["state"][i])


def test_a_bad_training_checkpoint_leaves_model_and_adam_state_untouched(tmp_path):
    """``load_training_checkpoint`` refuses each bad file at its own stage (the file, the
    training metadata, the model's shapes, Adam's groups) before anything is restored."""
    from policies.train import save_training_checkpoint

    config = tiny_config()

    def stepped(model: DVIN, params: list | None = None) -> torch.optim.Optimizer:
        optimizer = torch.optim.Adam(params or model.parameters())
        model(torch.rand(2, model.config.in_channels, 8, 8)).sum().backward()
        optimizer.step()  # so that Adam has state to lose
        return optimizer

    torch.manual_seed(0)
    source = DVIN(DVINConfig(hidden_channels=8))
    good = tmp_path / "good.safetensors"
    save_training_checkpoint(good, source, stepped(source), config, epoch=3)
    saved = _weights(source)
    data = good.read_bytes()
    flipped = tmp_path / "flipped.safetensors"
    flipped.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    weights_only = tmp_path / "weights.safetensors"
    save_checkpoint(weights_only, source)
    narrow = DVIN(DVINConfig(hidden_channels=4))  # a valid file, other shapes
    wrong_shape = tmp_path / "shape.safetensors"
    save_training_checkpoint(wrong_shape, narrow, stepped(narrow), config, epoch=0)
    fewer = tmp_path / "fewer.safetensors"  # same model, Adam over a subset of it
    save_training_checkpoint(fewer, source, stepped(source, [source.vi.weight]), config, 0)

    torch.manual_seed(1)
    target = DVIN(DVINConfig(hidden_channels=8))
    optimizer = stepped(target)
    weights, adam = _weights(target), _adam_state(optimizer)
    for bad, match in ((flipped, "SHA-256"), (weights_only, "not a training checkpoint"),
                       (wrong_shape, "shape"), (fewer, "does not fit this optimizer")):
        with pytest.raises(CheckpointError, match=match):
            load_training_checkpoint(bad, target, optimizer)
        assert all(torch.equal(weights[k], v) for k, v in target.state_dict().items()), bad
        assert _same_state(adam, _adam_state(optimizer)), bad
    # the good file restores both (the control: the checks above are not vacuous)
    assert load_training_checkpoint(good, target, optimizer)["epoch"] == 3
    assert all(torch.equal(saved[k], v) for k, v in target.state_dict().items())
    assert not _same_state(adam, _adam_state(optimizer))


def test_a_resume_from_a_corrupted_checkpoint_changes_no_file(tmp_path):
    train(tiny_config(), tmp_path / "run", progress=False)
    ckpt = tmp_path / "run" / "checkpoint.safetensors"
    data = ckpt.read_bytes()
    ckpt.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    before = {f.name: f.read_bytes() for f in (tmp_path / "run").iterdir()}
    with pytest.raises(CheckpointError, match="SHA-256"):
        train(tiny_config(epochs=2), tmp_path / "run", resume=True, progress=False)
    assert {f.name: f.read_bytes() for f in (tmp_path / "run").iterdir()} == before


def test_policy_acts_in_the_pettingzoo_env_with_any_observation_channels():
    import uanet_swarm

    model = DVIN(DVINConfig(vi_iterations=4, hidden_channels=8, history=1, fnc_field=True))
    policy = DVINPolicy(model=model)
    env = uanet_swarm.parallel_env(n_agents=2, **TINY_ENV)  # the env shows 4 channels only
    observations, infos = env.reset(seed=5)
    policy.reset(env)
    while env.agents:
        actions = policy.act(observations, infos)
        assert set(actions) == set(env.agents)
        for agent, action in actions.items():
            assert observations[agent]["action_mask"][action] == 1  # never crashes
        observations, _, _, _, infos = env.step(actions)


def test_shipped_weights_load():
    from policies.dvin import CHECKPOINT_VERSION, DEFAULT_WEIGHTS, FORECAST_WEIGHTS

    policy = DVINPolicy()
    assert policy.config.vi_iterations == 40
    for path in (DEFAULT_WEIGHTS, FORECAST_WEIGHTS):  # the version checked by a digest
        assert read_checkpoint(path)[1]["version"] == CHECKPOINT_VERSION


def test_bad_training_targets_are_refused():
    with pytest.raises(ValueError, match="targets='bogus'"):
        tiny_config(targets="bogus")
    with pytest.raises(ValueError, match="n_agents=1"):
        tiny_config(targets="oracle", n_agents=2)
    with pytest.raises(ValueError, match="fnc_shaping=1.0"):
        tiny_config(targets="oracle", fnc_shaping=1.0)


def test_coordinate_channels():
    config = DVINConfig(vi_iterations=3, hidden_channels=4, fnc_field=True, coords=True)
    assert config.in_channels == 4 + 2 + 2 and config.env_channels == 5
    obs = np.random.default_rng(0).random((3, config.env_channels, 6, 6)).astype(np.float32)
    x = model_input(obs, config, threshold=1.0)
    assert x.shape == (3, 8, 6, 6)
    np.testing.assert_allclose(x[1, -2, :, 0].numpy(), np.linspace(0, 1, 6))  # row
    np.testing.assert_allclose(x[2, -1, 5, :].numpy(), np.linspace(0, 1, 6))  # column
    relay = DVIN(DVINConfig(vi_iterations=3, hidden_channels=4, fnc_field=True, coords=True,
                            init="relay"))
    assert relay.hidden.weight[0, 4, 1, 1] == 1.0  # the relay channel, before coordinates
    with pytest.raises(ValueError, match="coords=1"):
        DVINConfig(coords=1)


def test_lookahead_channels_are_read_and_replay_makes_the_policy_privileged(tmp_path):
    import uanet_swarm

    config = DVINConfig(vi_iterations=3, hidden_channels=4, fnc_field=True, lookahead=(2, 4))
    assert config.env_channels == 4 + 1 + 2 and config.in_channels == 4 + 2 * 3
    model = DVIN(config)
    save_checkpoint(tmp_path / "w.safetensors", model)
    loaded, _ = load_checkpoint(tmp_path / "w.safetensors")
    assert loaded.config.lookahead == (2, 4)  # a tuple again after the JSON round trip
    policy = DVINPolicy(model=loaded)
    assert not policy.privileged
    env = uanet_swarm.parallel_env(**TINY_ENV)  # the env shows none of these channels
    observations, infos = env.reset(seed=1)
    policy.reset(env)
    while env.agents:
        observations, _, _, _, infos = env.step(policy.act(observations, infos))
    replay = DVINPolicy(model=DVIN(DVINConfig(vi_iterations=3, hidden_channels=4,
                                              lookahead=(1,), lookahead_source="replay")))
    assert replay.privileged
    with pytest.raises(ValueError, match="lookahead"):
        DVINConfig(lookahead=(0,))
    with pytest.raises(ValueError, match="lookahead_source"):
        DVINConfig(lookahead=(1,), lookahead_source="future")
    with pytest.raises(ValueError, match="needs lookahead"):
        DVINConfig(lookahead_source="replay")
    # Same channel count, other meaning: a forecast model in an env that shows the
    # replay's truth gets its own (forecast) channels rebuilt, so it never reads the future.
    seen = []
    policy.decide = lambda obs, *args: seen.append(obs) or np.zeros(len(obs), np.int64)
    env = uanet_swarm.parallel_env(fnc_field_channel=True, lookahead=(2, 4),
                                   lookahead_source="replay", **TINY_ENV)
    observations, infos = env.reset(seed=1)
    policy.reset(env)
    env.step({"uav_0": 0})
    observations, _, _, _, infos = env.step({"uav_0": 0})
    policy.act(observations, infos)
    want = observe_for(env.world, policy.config)[0, 0]
    np.testing.assert_array_equal(seen[-1][0], want)
    assert not np.array_equal(want, observations["uav_0"]["observation"])


# --- the time-expanded VI module (not in the paper; docs/dvin.md) ----------------------
def time_expanded_oracle_model(horizon: int, source: str = "replay") -> DVIN:
    """The relay prior with the env's own rewards; with the true future, the EM's Q*."""
    return DVIN(DVINConfig(vi_iterations=horizon, hidden_channels=4, fnc_field=True,
                           time_expanded=True, lookahead=tuple(range(1, horizon + 1)),
                           lookahead_source=source, init="relay", prior_discount=0.99,
                           prior_fnc_weight=0.0))


def test_time_expanded_module_with_the_true_future_is_the_exhaustive_backward_induction():
    """Hand-set weights (rewards of the env, the grid's moves, discount 0.99) and the
    replay's future as look-ahead channels: Q_1 at every cell equals the exhaustive
    method's Q*_0 (``optimal_action_values``, tested against enumeration), at every step
    of the episode, and in one batch mixing every step (each sample cut at its own
    steps left, as in training); by the max-pool backups of inference and by the matrix
    backups that gradients take."""
    from baselines.exhaustive import optimal_action_values
    from uanet_swarm import EnvConfig, World

    env = EnvConfig(split="test", **{**TINY_ENV, "max_steps": 6}, fnc_field_channel=True,
                    lookahead=tuple(range(1, 7)), lookahead_source="replay")
    model = time_expanded_oracle_model(6).eval()
    world = World.from_seeds(env, range(24))
    rng = np.random.default_rng(0)
    inputs, lefts, wants = [], [], []
    while not world.done.all():
        live = ~world.done
        want = optimal_action_values(world, 0.99)[:, 0]  # (B, 9, G, G)
        x = model_input(observe_for(world, model.config)[:, 0], model.config, env.threshold)
        left = torch.full((24,), env.max_steps - world.t)
        with torch.no_grad():
            got = model.time_value_iteration(x, left)
        np.testing.assert_allclose(got.numpy()[live], want[live], atol=1e-5)
        matrix = model.time_value_iteration(x, left).detach()  # gradients on
        np.testing.assert_allclose(matrix.numpy()[live], want[live], atol=1e-5)
        inputs.append(x[live]), lefts.append(left[live]), wants.append(want[live])
        world.step(rng.integers(0, 9, (24, 1)))
    assert world.success.any()  # the episodes are not all trivial
    with torch.no_grad():
        mixed = model.time_value_iteration(torch.cat(inputs), torch.cat(lefts))
    assert len(set(torch.cat(lefts).tolist())) == env.max_steps
    np.testing.assert_allclose(mixed.numpy(), np.concatenate(wants), atol=1e-5)


def test_max_pool_backups_equal_the_matrix_backups_bit_for_bit():
    """VI kernels that are the grid's moves back up by a 3x3 max-pool at inference
    (``_pooled_backups``); with gradients on, or any other kernels, the (9 actions x 9
    taps) matrix backups run. Same Q_1 bit for bit, for every horizon and steps left
    (0 included), in one pass or in the passes of a large batch; and the compiled
    max-pool loop is the torch one to the bit."""
    from unittest import mock

    from policies.dvin import _move_discount

    torch.manual_seed(3)
    config = DVINConfig(vi_iterations=7, hidden_channels=5, history=1, fnc_field=True,
                        time_expanded=True, lookahead=(2, 5), relay_forecast=0.3)
    model = DVIN(config).eval()
    with torch.no_grad():
        model.vi.weight.copy_(move_kernels(0.93))
    x = torch.rand(150, config.in_channels, 11, 11)
    cells = torch.randint(0, 11, (150, 2))
    for left in (None, torch.arange(150) % 9):
        with torch.no_grad():
            assert model._move_gamma() is not None and model._pass_size() > 16
            pooled = model.time_value_iteration(x, left), model.q_values(x, cells, left)
        with torch.no_grad(), mock.patch.object(dvin_module, "_compiled_pooling", None):
            torch_pooled = model.time_value_iteration(x, left), model.q_values(x, cells, left)
        assert model._move_gamma() is None  # gradients on: the matrix path
        matrix = model.time_value_iteration(x, left), model.q_values(x, cells, left)
        for a, b, c in zip(pooled, matrix, torch_pooled):
            assert torch.equal(a, b.detach()) and torch.equal(a, c)
    moves = move_kernels(0.93)
    assert float(_move_discount(moves)) == pytest.approx(0.93)
    for bad in (torch.zeros_like(moves), moves[:, :1]):
        assert _move_discount(bad) is None
    # a weight off the move's tap, an R weight other than 1, one action's own gamma
    for index in ((0, 1, 0, 0), (4, 0, 2, 2), (8, 1, 0, 0)):
        near = moves.clone()
        near[index] += 0.01
        assert _move_discount(near) is None


def test_time_expanded_policy_is_told_the_steps_left_by_the_env_and_the_world():
    import uanet_swarm
    from uanet_swarm import World

    policy = DVINPolicy(model=DVIN(DVINConfig(vi_iterations=8, hidden_channels=3,
                                              fnc_field=True, time_expanded=True)))
    seen = []
    decide = policy.decide
    policy.decide = lambda *args: seen.append(args[4]) or decide(*args)
    env = uanet_swarm.parallel_env(**TINY_ENV)
    observations, infos = env.reset(seed=2)
    policy.reset(env)
    steps = 0
    while env.agents:
        observations, _, _, _, infos = env.step(policy.act(observations, infos))
        steps += 1
    assert [int(s[0]) for s in seen] == list(range(TINY_ENV["max_steps"], 0, -1))[:steps]
    env = uanet_swarm.parallel_env(**TINY_ENV, fnc_field_channel=True)
    observations, infos = env.reset(seed=0)
    policy.env = type("NoWorld", (), {"config": env.config})()  # infos' step instead
    policy.act(observations, {a: {**info, "step": 3} for a, info in infos.items()})
    assert seen[-1].tolist() == [TINY_ENV["max_steps"] - 3]
    world = World.from_seeds(env.config.replace(fnc_field_channel=True), [0, 1])
    world.step(np.zeros((2, 1), np.int64))
    policy.act_world(world)
    assert seen[-1].tolist() == [TINY_ENV["max_steps"] - 1] * 2


def test_time_expanded_module_field_per_step_gradients_and_validation():
    config = DVINConfig(vi_iterations=6, hidden_channels=8, history=1, fnc_field=True,
                        time_expanded=True, lookahead=(4, 2), coords=True)
    # step j reads the field of the largest step <= j: present (0), t+2 (ch 2), t+4 (ch 1)
    assert [config.field_of_step(j) for j in range(1, 7)] == [0, 2, 2, 1, 1, 1]
    torch.manual_seed(0)
    model = DVIN(config)
    x = torch.rand(4, config.in_channels, 10, 10)
    q = model.q_values(x, torch.tensor([[0, 0], [5, 5], [9, 2], [3, 9]]),
                       torch.tensor([6, 3, 1, 5]))
    (q ** 2).sum().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    with torch.no_grad():  # one step left: only the next step's map counts
        one = model.q_values(x, torch.tensor([[5, 5]] * 4), torch.ones(4, dtype=torch.long))
        solo = DVIN(DVINConfig(**{**config.__dict__, "vi_iterations": 1}))
        solo.load_state_dict(model.state_dict())
        torch.testing.assert_close(one, solo.q_values(x, torch.tensor([[5, 5]] * 4)))
    with pytest.raises(ValueError, match="time_expanded"):
        DVINConfig(time_expanded=True)  # no FNC field to build reward maps from
    with pytest.raises(ValueError, match="hidden_channels"):
        DVINConfig(time_expanded=True, fnc_field=True, init="relay", hidden_channels=2)


def test_time_expanded_inference_shortcut_equals_the_per_step_maps():
    """With no step term (``hidden_ahead`` = 0) inference builds each field's maps once;
    it gives the per-step maps the training path builds, for any order of look-ahead
    steps and any horizon."""
    torch.manual_seed(1)
    x = torch.rand(3, 16, 9, 9)
    cells = torch.tensor([[0, 0], [4, 4], [8, 3]])
    for lookahead in ((4, 2), (4, 3, 2, 1), (2, 1)):
        config = DVINConfig(vi_iterations=6, hidden_channels=8, history=1, fnc_field=True,
                            time_expanded=True, lookahead=lookahead)
        model = DVIN(config)
        xs = x[:, :config.in_channels]
        for ahead in (0.0, 0.5):
            for left in (torch.tensor([6, 4, 2]), torch.tensor([2, 1, 2])):
                with torch.no_grad():
                    model.hidden_ahead.fill_(ahead)
                    assert model.shares_step_maps() == (ahead == 0)
                    horizon = int(left.max())
                    fast = model.step_maps(xs, horizon), model.q_values(xs, cells, left)
                assert not model.shares_step_maps()  # gradients on: every step's map
                slow = model.step_maps(xs, horizon), model.q_values(xs, cells, left)
                for a, b in zip((*fast[0], fast[1]), (*slow[0], slow[1])):
                    torch.testing.assert_close(a, b.detach())
        with torch.no_grad():
            model.hidden_ahead.zero_()
            rewards = model.step_maps(xs, 2)[0]
        assert not torch.equal(rewards[:, 0], rewards[:, 1])  # steps 1, 2: other fields


def test_time_expanded_policy_trains_saves_and_acts_in_the_env(tmp_path):
    import uanet_swarm

    config = tiny_config(dvin=DVINConfig(vi_iterations=8, hidden_channels=6, fnc_field=True,
                                         time_expanded=True, lookahead=(1, 2),
                                         init="relay", prior_discount=0.99),
                         episodes_per_epoch=32, lr=1e-3)
    model = train(config, tmp_path, progress=False)
    loaded, _ = load_checkpoint(tmp_path / "checkpoint.safetensors")
    for key, value in model.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[key], value)
    policy = DVINPolicy(model=loaded)
    env = uanet_swarm.parallel_env(**TINY_ENV)
    observations, infos = env.reset(seed=3)
    policy.reset(env)
    while env.agents:
        actions = policy.act(observations, infos)
        for agent, action in actions.items():
            assert observations[agent]["action_mask"][action] == 1
        observations, _, _, _, infos = env.step(actions)


def test_reward_map_targets_are_the_env_rewards_the_true_future_prior_computes():
    """``targets="rewards"`` regresses R_j, C_j on the env's reward maps of the steps
    ahead. The relay prior fed the replay's true future computes exactly those maps, so
    its loss is 0, and a forecast-fed prior's is not."""
    from policies.train import q_learning_loss, rollout
    from uanet_swarm import EnvConfig, World

    env = EnvConfig(split="test", **{**TINY_ENV, "max_steps": 6}, fnc_field_channel=True,
                    lookahead=tuple(range(1, 7)), lookahead_source="replay")
    losses = {}
    for source in ("replay", "forecast"):
        model = time_expanded_oracle_model(6, source)
        world = World.from_seeds(env.replace(lookahead_source=source), range(16))
        data = rollout(model, world, 0.2, 0.99, np.random.default_rng(0), reward_maps=True)
        assert data.reward_maps[0].shape == (len(data.actions), 6, 10, 10)
        # step j of a sample exists only while j <= the steps left at that sample
        valid = data.reward_maps[2]
        j = torch.arange(1, 7)[None]
        assert torch.equal(valid, j <= data.steps_left[:, None])
        assert set(data.steps_left.tolist()) > {6, 1}  # samples from many steps
        losses[source] = q_learning_loss(model, data, n_episodes=16)
    assert losses["replay"] < 1e-9 < losses["forecast"]
    with pytest.raises(ValueError, match="time-expanded"):
        tiny_config(targets="rewards")


def test_reward_maps_hold_the_rewards_the_env_pays():
    """Independently of the prior: with gamma = 0 a sample's return is the reward the env
    paid for its move, which step 1 of its reward map must hold at the cell reached."""
    from policies.train import rollout
    from uanet_swarm import EnvConfig, World
    from uanet_swarm.core import ACTION_DELTAS

    env = EnvConfig(split="test", **{**TINY_ENV, "max_steps": 6}, fnc_field_channel=True,
                    lookahead=tuple(range(1, 7)), lookahead_source="replay")
    world = World.from_seeds(env, range(24))
    data = rollout(time_expanded_oracle_model(6), world, 0.5, 0.0, np.random.default_rng(1),
                   reward_maps=True)
    rewards = data.reward_maps[0][:, 0]  # (N, G, G): arriving after the sample's step
    reached = data.cells.numpy() + ACTION_DELTAS[data.actions.numpy()]
    inside = ((reached >= 0) & (reached < 10)).all(axis=1)
    assert inside.sum() > 50 and (~inside).any()  # off the map: a crash, not in the maps
    got = rewards[np.flatnonzero(inside), reached[inside, 0], reached[inside, 1]]
    torch.testing.assert_close(got, data.returns[inside].float())
    assert {round(v, 6) for v in got.tolist()} >= {env.reward_step, env.reward_success}


def test_dvin_te_is_in_the_registry_and_the_true_future_makes_it_privileged():
    from policies.dvin import TimeExpandedDVINPolicy
    from policies.registry import make_policy

    policy = make_policy("dvin-te")
    assert policy.name == "dvin-te" and not policy.privileged
    assert policy.config.time_expanded and policy.config.lookahead == (1, 2, 3, 4)
    assert TimeExpandedDVINPolicy(2, source="replay").privileged
    assert TimeExpandedDVINPolicy(0).config.lookahead == ()  # the present field only


def test_imitation_loss_is_cross_entropy_to_the_oracles_optimal_actions():
    from policies.train import _imitation_loss

    q = torch.tensor([[0.0, 1.0, 0.0], [2.0, 2.0, 2.0], [0.5, 0.0, 0.0]])
    q_star = torch.tensor([[1.0, 1.0, 0.0],  # two optimal actions: half each
                           [3.0, 3.0, 3.0],  # every action optimal: no information, skipped
                           [0.0, -1.0, -1.0]])
    tau = 0.5
    logp = torch.log_softmax(q / tau, dim=1)
    want = -(0.5 * logp[0, 0] + 0.5 * logp[0, 1]) - logp[2, 0]
    torch.testing.assert_close(_imitation_loss(q, q_star, tau), want)
    with pytest.raises(ValueError, match="imitation_tau=0"):
        tiny_config(imitation_tau=0)


def _forecast_model(weight: float = 0.5, logit: float | None = None) -> DVIN:
    from policies.dvin import time_expanded_prior

    torch.manual_seed(0)
    model = time_expanded_prior(2, horizon=6, history=1, relay_forecast=weight)
    if logit is not None:  # a forecast that says sigmoid(logit) everywhere
        with torch.no_grad():
            for layer in model.forecaster:
                if isinstance(layer, torch.nn.Conv2d):
                    layer.weight.zero_()
            model.forecaster[-1].bias.fill_(logit)
    return model


def _forecast_inputs(model: DVIN, n: int = 6):
    from uanet_swarm import EnvConfig, World

    env = EnvConfig(split="test", **{**TINY_ENV, "max_steps": 6}, **model.config.env_settings())
    world = World.from_seeds(env, range(n))
    obs = observe_for(world, model.config)[:, 0]
    return model_input(obs, model.config, env.threshold), world


def test_relay_forecast_enters_the_step_maps_as_a_relay_probability():
    """``R_j + q (1 - R_j)`` and ``C_j (1 - q)`` with ``q = lambda sigmoid(logit)`` on free
    cells, nothing on obstacles; a forecast of 0 is the prior exactly, actions included."""
    from policies.dvin import time_expanded_prior

    prior = time_expanded_prior(2, horizon=6, history=1)
    x, world = _forecast_inputs(prior)
    r0, c0 = prior.step_maps(x, 6)
    model = _forecast_model(0.5, logit=0.0)  # q = 0.5 * 0.5 on every free cell
    r, c = model.step_maps(x, 6)
    free = torch.as_tensor(~world.obstacles)[:, None]
    q = 0.25 * free
    torch.testing.assert_close(r, r0 + q * (1 - r0))
    torch.testing.assert_close(c, c0 * (1 - q))
    assert torch.equal(r[~free.expand_as(r)], r0[~free.expand_as(r)])  # obstacles: -1
    silent = _forecast_model(0.5, logit=-1e4)
    cells = torch.as_tensor(world.agent_pos[:, 0])
    left = torch.full((len(x),), 6)
    assert torch.equal(silent.q_values(x, cells, left), prior.q_values(x, cells, left))
    with pytest.raises(ValueError, match="relay_forecast"):
        DVINConfig(fnc_field=True, relay_forecast=0.1)  # not time-expanded
    with pytest.raises(ValueError, match="relay_forecast"):
        DVINConfig(fnc_field=True, time_expanded=True, relay_forecast=1.5)
    with pytest.raises(ValueError, match="no relay forecast"):
        prior.relay_logits(x)


def test_relay_forecast_targets_are_the_replays_relay_maps():
    """The samples' targets are the FNC field of the replay's true positions after each
    step ahead at or above the threshold, computed here from the trajectories."""
    from policies.train import relay_forecast_data, train_relay_forecast
    from uanet_swarm import EnvConfig, World
    from uanet_swarm.connectivity import fnc_field

    model = _forecast_model()  # K = 6 steps ahead; the tiny episodes have 8 steps
    x, target, valid = relay_forecast_data(model.config, [3, 4], 8,
                                           np.random.default_rng(0), env=TINY_ENV)
    assert x.shape[0] == 16 and x.dtype == torch.float16  # every step of 2 episodes
    env = EnvConfig(**TINY_ENV, continuous=True, **model.config.env_settings())
    for i, seed in enumerate([3, 4]):
        world = World.from_seeds(env, [seed])
        future = world.trajectories[0, 1:]  # the replayed nodes after steps 1..8
        field = fnc_field(future, env.link_model, env.grid_size) >= env.threshold - 1e-9
        for t in range(8):  # rows by step, then by episode
            maps, n = target[2 * t + i], min(6, 8 - t)
            assert torch.equal(maps[:n], torch.as_tensor(field[t:t + n]))
            assert not maps[n:].any() and valid[2 * t + i].sum() == n
    assert target.any()  # some relay cells in these episodes
    # the agent moving by the model's decisions: the same targets, its own cells move
    moved = relay_forecast_data(model.config, [3, 4], 8, np.random.default_rng(0),
                                env=TINY_ENV, mover=DVINPolicy(model=model, threads=None))
    assert torch.equal(moved[1], target) and torch.equal(moved[2], valid)
    assert not torch.equal(moved[0][:, 3], x[:, 3])  # channel 3: the agent's cell
    with pytest.raises(ValueError, match="agent_moves"):
        train_relay_forecast(model, [3], agent_moves="random", env=TINY_ENV)
    for steps in (0, 9):  # more sampled steps than the episode has
        with pytest.raises(ValueError, match=rf"steps must be in 1..8 .*got {steps}"):
            relay_forecast_data(model.config, [3], steps, np.random.default_rng(0),
                                env=TINY_ENV)


def test_relay_forecast_training_fits_only_the_forecast_and_lowers_its_loss():
    from policies.train import relay_forecast_data, relay_forecast_loss, train_relay_forecast

    model = _forecast_model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    held_out = relay_forecast_data(model.config, range(100, 108), 3, np.random.default_rng(1),
                                   env=TINY_ENV)
    with torch.no_grad():
        start = relay_forecast_loss(model, held_out[0].float(), *held_out[1:]).item()
    losses = train_relay_forecast(model, range(24), steps=3, epochs=4, lr=3e-3,
                                  env=TINY_ENV, progress=False)
    with torch.no_grad():
        end = relay_forecast_loss(model, held_out[0].float(), *held_out[1:]).item()
    assert losses[-1] < losses[0] and end < start
    for key, value in model.state_dict().items():
        assert key.startswith("forecaster.") or torch.equal(value, before[key]), key


@pytest.mark.parametrize("agent_moves", ["stay", "policy"])
def test_relay_forecast_training_resumes_bit_for_bit(tmp_path, agent_moves):
    """A run stopped after its first epoch and resumed (a fresh model built as the first
    was) ends with the tensors and losses of one run straight through: the samples are
    drawn with the initial model, Adam's state and torch's generator come back."""
    from policies.train import train_relay_forecast

    run = {"steps": 3, "lr": 3e-3, "env": TINY_ENV, "progress": False,
           "agent_moves": agent_moves}
    straight = _forecast_model()
    losses = train_relay_forecast(straight, range(12), epochs=3, **run)
    ckpt = tmp_path / "f.checkpoint.safetensors"
    first = train_relay_forecast(_forecast_model(), range(12), epochs=1, checkpoint=ckpt,
                                 **run)
    assert first == losses[:1] and ckpt.exists()
    resumed = _forecast_model()
    assert train_relay_forecast(resumed, range(12), epochs=3, checkpoint=ckpt, resume=True,
                                **run) == losses
    for key, value in straight.state_dict().items():
        assert torch.equal(value, resumed.state_dict()[key]), key


def test_relay_forecast_checkpoint_refusals_change_nothing(tmp_path, monkeypatch):
    """A fresh run does not overwrite an unfinished one; a resume with other settings or
    model, fewer epochs than done, a missing, foreign or damaged file is refused by name
    before any sample is drawn, and the checkpoint and model stay as they were."""
    from policies.dvin import save_checkpoint
    from policies.train import train_relay_forecast

    run = {"steps": 2, "env": TINY_ENV, "progress": False}
    ckpt = tmp_path / "f.checkpoint.safetensors"
    train_relay_forecast(_forecast_model(), range(4), epochs=2, checkpoint=ckpt, **run)
    kept = ckpt.read_bytes()
    model = _forecast_model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    foreign = tmp_path / "weights.safetensors"
    save_checkpoint(foreign, model)
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(kept[:len(kept) // 2])
    cases = [
        ({"checkpoint": ckpt}, ValueError, "holds an unfinished relay-forecast run"),
        ({"checkpoint": ckpt, "resume": True, "lr": 0.5}, ValueError,
         r"other settings.*lr=0\.001 \(now 0\.5\)"),
        ({"checkpoint": ckpt, "resume": True, "seed": 1}, ValueError, r"seed=0 \(now 1\)"),
        ({"checkpoint": ckpt, "resume": True, "epochs": 1}, ValueError,
         "has done 2 epochs; resume with --epochs >= 2, got 1"),
        ({"checkpoint": tmp_path / "none.safetensors", "resume": True},
         FileNotFoundError, "nothing to resume"),
        ({"checkpoint": foreign, "resume": True}, CheckpointError,
         "not a relay-forecast checkpoint"),
        ({"checkpoint": cut, "resume": True}, CheckpointError, "not a readable safetensors"),
        ({"resume": True}, ValueError, "needs the checkpoint"),
    ]
    for kwargs, error, message in cases:
        with pytest.raises(error, match=message):
            train_relay_forecast(model, range(4), **{"epochs": 2, **run, **kwargs})
    with pytest.raises(ValueError, match=r"trained another model.*\(relay_forecast=0\.5 "
                                         r"\(now 0\.25\)\)"):
        train_relay_forecast(_forecast_model(weight=0.25), range(4), epochs=2,
                             checkpoint=ckpt, resume=True, **run)
    assert ckpt.read_bytes() == kept
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key]), key
    # edited and signed again (the digest is no secret): the state itself is checked
    tensors, metadata = read_checkpoint(ckpt)

    def signed(name, edit):
        (tmp_path / name).write_bytes(kept)
        _rewrite(tmp_path / name, edit)
        return tmp_path / name

    groups = json.loads(metadata["param_groups"])
    edits = [
        (signed("rng.safetensors", lambda t, m: t.update(
            {"rng.torch": torch.zeros_like(t["rng.torch"])})), "its state does not load"),
        (signed("lr.safetensors", lambda t, m: m.update(
            param_groups=json.dumps([{**groups[0], "lr": 0.5}]))),
         r"Adam's settings are not this run's: lr=0\.5 \(now 0\.001\)"),
        (signed("cut.safetensors", lambda t, m: m.update(
            losses=json.dumps(json.loads(m["losses"])[:1]))),
         r"at step 2\.0, expected .* after 1 updates \(1 epochs of 1\)"),
        (signed("noadam.safetensors", lambda t, m: [
            t.pop(k) for k in list(t) if k.startswith("optim.")]),
         r"Adam state \[\] at step None"),
    ]
    for path, message in edits:
        with pytest.raises(CheckpointError, match=message):
            train_relay_forecast(model, range(4), epochs=3, checkpoint=path, resume=True,
                                 **run)
    assert ckpt.read_bytes() == kept
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key]), key
    # the CLI's view of a checkpoint without a command line (written by the library):
    # the resume says so in the note, and still takes the run's settings
    from uanet_swarm.cli import build_parser
    from uanet_swarm.commands.train_forecast import _resumed_settings

    argv = ["train-forecast", "--out", str(tmp_path / "f.safetensors"), "--resume"]
    args = build_parser().parse_args(argv)
    args.argv = argv
    env, note = _resumed_settings(args, ckpt, {}, {"command": "this resume"})
    assert note == {"command": "unknown: the checkpoint does not record it",
                    "resumed": ["this resume"]}
    assert (env, args.steps, args.epochs, args.episodes) == (TINY_ENV, 2, 2, 4)
    # as many epochs as done (a run that died before its weights were written): the
    # stored state, no samples drawn, nothing trained
    import policies.train as train_module

    def no_samples(*args, **kwargs):
        raise AssertionError("samples drawn")

    monkeypatch.setattr(train_module, "relay_forecast_data", no_samples)
    assert train_relay_forecast(model, range(4), epochs=2, checkpoint=ckpt, resume=True,
                                **run) == json.loads(metadata["losses"])
    assert torch.equal(model.state_dict()["forecaster.0.weight"],
                       tensors["model.forecaster.0.weight"])


def test_cli_train_forecast_resumes_an_interrupted_run(tmp_path, monkeypatch, capsys):
    """The CLI keeps OUT.checkpoint.safetensors while it trains; a run stopped in its
    second epoch is finished by --resume with the weights of a run straight through,
    and the checkpoint is removed once the weights are written."""
    import policies.train as train_module
    from uanet_swarm.cli import main

    flags = ["--episodes", "2", "--steps", "1", "--epochs", "2", "--hidden", "2",
             "--lookahead", "1", "--no-progress"]
    straight = tmp_path / "straight.safetensors"
    assert main(["train-forecast", "--out", str(straight), *flags]) == 0
    assert not (tmp_path / "straight.checkpoint.safetensors").exists()
    out = tmp_path / "f.safetensors"

    real_save, calls = train_module.save_checkpoint, []

    def crash_in_epoch_2(*args, **kwargs):  # Ctrl-C once the first epoch is checkpointed
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        real_save(*args, **kwargs)

    with monkeypatch.context() as m:
        m.setattr(train_module, "save_checkpoint", crash_in_epoch_2)
        assert main(["train-forecast", "--out", str(out), *flags]) == 130  # Ctrl-C
    ckpt = tmp_path / "f.checkpoint.safetensors"
    assert ckpt.exists() and not out.exists()
    assert main(["train-forecast", "--out", str(out), *flags]) == 2  # not over it
    assert "unfinished relay-forecast run" in capsys.readouterr().err
    # a checkpoint that does not record --epochs (written before it did): asked for
    kept = ckpt.read_bytes()
    _rewrite(ckpt, lambda t, m: [m.pop(k) for k in ("epochs", "note")])
    assert main(["train-forecast", "--out", str(out), "--resume"]) == 2
    assert "does not record the run's --epochs" in capsys.readouterr().err
    ckpt.write_bytes(kept)
    assert main(["train-forecast", "--out", str(straight), "--resume"]) == 2  # finished
    assert "nothing to resume: no" in capsys.readouterr().err  # (not "exists: --force")
    assert main(["train-forecast", "--out", str(out), "--resume", "--lr", "0.01"]) == 2
    assert "lr=0.001 (now 0.01)" in capsys.readouterr().err  # a typed setting is checked
    # the others come from the checkpoint: --out and --resume are enough
    assert main(["train-forecast", "--out", str(out), "--resume", "--no-progress"]) == 0
    assert not ckpt.exists()
    want, got = read_checkpoint(straight)[0], read_checkpoint(out)[0]
    assert want.keys() == got.keys() and all(torch.equal(want[k], got[k]) for k in want)
    sidecar = json.loads(out.with_suffix(".json").read_text())  # the settings, not only
    assert sidecar["settings"] == {**json.loads(straight.with_suffix(".json").read_text())[
        "settings"]} and sidecar["settings"]["episodes"] == 2  # the short command
    assert sidecar["command"].endswith(" ".join(flags))  # the first run's command line
    assert len(sidecar["resumed"]) == 1 and "--resume" in sidecar["resumed"][0]


def test_dvin_tf_ships_trained_weights_and_acts_in_the_env():
    from policies.dvin import DEFAULT_WEIGHTS, FORECAST_WEIGHTS, ForecastDVINPolicy
    from policies.registry import make_policy
    from uanet_swarm import parallel_env

    policy = make_policy("dvin-tf")
    assert isinstance(policy, ForecastDVINPolicy) and not policy.privileged
    assert FORECAST_WEIGHTS.exists()
    cfg = policy.config  # as docs/dvin.md describes it
    assert (cfg.relay_forecast, cfg.forecast_hidden, cfg.history, cfg.lookahead,
            cfg.prior_fnc_weight, cfg.vi_iterations) == (0.01, 16, 2, (1, 2, 3, 4), 0.004, 20)
    with pytest.raises(CheckpointError, match="relay forecast"):
        ForecastDVINPolicy(DEFAULT_WEIGHTS)  # the paper's DVIN is no dvin-tf
    assert policy.metadata["command"].startswith("uanet-swarm train-forecast")
    env = parallel_env(split="test")
    obs, infos = env.reset(seed=1)
    policy.reset(env)
    actions = policy.act(obs, infos)
    assert set(actions) == {"uav_0"} and 0 <= actions["uav_0"] < 9


def test_cli_choices_are_the_library_constants():
    """The CLI spells out the torch-side choices (it parses without importing torch)."""
    import argparse

    from policies.dvin import INITS
    from policies.train import AGENT_MOVES, TARGETS
    from uanet_swarm.cli import build_parser

    def choices(parser: argparse.ArgumentParser, *path: str) -> tuple[str, ...]:
        *commands, option = path
        for name in commands:
            sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
            parser = sub.choices[name]
        return tuple(next(a for a in parser._actions if option in a.option_strings).choices)

    parser = build_parser()
    assert choices(parser, "train", "--targets") == TARGETS
    assert choices(parser, "train", "--init") == INITS
    assert choices(parser, "train-forecast", "--agent-moves") == AGENT_MOVES


def test_name_at_weights_specs_load_a_trained_dvin(tmp_path):
    from policies.dvin import DEFAULT_WEIGHTS, FORECAST_WEIGHTS, ForecastDVINPolicy
    from policies.registry import make_policy

    mine = make_policy(f"dvin@{DEFAULT_WEIGHTS}")
    assert isinstance(mine, DVINPolicy) and mine.name == f"dvin@{DEFAULT_WEIGHTS}"
    shipped = make_policy("dvin")
    for key, value in shipped.model.state_dict().items():
        assert torch.equal(value, mine.model.state_dict()[key]), key
    assert isinstance(make_policy(f"dvin-tf@{FORECAST_WEIGHTS}"), ForecastDVINPolicy)
    for spec, match in [("dvin-te@x.safetensors", "takes no weights"),
                        ("greedy@x", "takes no weights"), ("dvin@", "no weights file"),
                        ("nosuch@x", "unknown planner")]:
        with pytest.raises(ValueError, match=match):
            make_policy(spec)
    with pytest.raises(FileNotFoundError, match="nope.safetensors"):
        make_policy("dvin@nope.safetensors")
    run = tmp_path / "run"
    run.mkdir()
    with pytest.raises(FileNotFoundError, match=re.escape(
            f"{run}: a folder, not a weights file (a train run's folder holds best")):
        make_policy(f"dvin@{run}")
    shutil.copy(DEFAULT_WEIGHTS, run / "best.safetensors")
    with pytest.raises(FileNotFoundError, match=re.escape(
            f"it holds best.safetensors: e.g. {run / 'best.safetensors'}")):
        make_policy(f"dvin@{run}")
    with pytest.raises(CheckpointError, match="relay forecast"):
        make_policy(f"dvin-tf@{DEFAULT_WEIGHTS}")


def test_fnc_shaping_changes_each_return_by_minus_c_fnc_only():
    """Potential-based shaping (Phi = FNC, 0 once an agent's episode is over): the shaped
    return of every step is the env's return minus c * FNC of that step, crashes and
    successes included, so shaping cannot make a crash pay."""
    from policies.train import rollout
    from uanet_swarm.config import EnvConfig
    from uanet_swarm.world import World

    model = DVIN(DVINConfig(vi_iterations=5, hidden_channels=8, fnc_field=True))
    c, gamma = 2.0, 0.99
    cfg = EnvConfig(split="train", n_agents=2, **TINY_ENV)
    seeds = range(24)
    plain = rollout(model, World.from_seeds(cfg, seeds), 0.5, gamma, np.random.default_rng(3))
    shaped_world = World.from_seeds(cfg, seeds)
    fnc0 = shaped_world.fnc.copy()
    shaped = rollout(model, shaped_world, 0.5, gamma, np.random.default_rng(3), fnc_shaping=c)
    assert torch.equal(plain.actions, shaped.actions)  # shaping does not change the play
    outcomes = set(shaped_world.outcome())
    assert "crash" in outcomes or (~shaped_world.alive).any()  # crashes are covered
    # replay the sampled actions: samples come step by step, in (world, agent) order of
    # the agents still acting, so each one's own step's FNC is read off the replay
    replay, fnc_of_sample, i = World.from_seeds(cfg, seeds), [], 0
    np.testing.assert_array_equal(replay.fnc, fnc0)
    while not replay.done.all():
        acting = replay.alive & ~replay.done[:, None]
        w, _ = np.nonzero(acting)
        actions = np.zeros(acting.shape, np.int64)
        actions[acting] = plain.actions[i:i + w.size].numpy()
        fnc_of_sample.append(replay.fnc[w])
        replay.step(actions)
        i += w.size
    assert i == len(plain.returns) and replay.t > 2  # every sample, over several steps
    expected = plain.returns - c * torch.as_tensor(np.concatenate(fnc_of_sample),
                                                   dtype=torch.float32)
    assert torch.allclose(shaped.returns, expected, atol=1e-5)


def test_evaluate_reports_an_agents_reward_whatever_the_number_of_agents():
    from uanet_swarm.config import EnvConfig
    from uanet_swarm.world import World

    class Stay:
        def act_world(self, world):
            return np.zeros((world.batch_size, world.config.n_agents), np.int64)

    for k in (1, 3):
        cfg = EnvConfig(split="test", n_agents=k, **TINY_ENV)
        world, per_agent = World.from_seeds(cfg, range(30)), 0.0
        while not world.done.all():
            r, _, _ = world.step(Stay().act_world(world))
            per_agent += r  # (B, k)
        ev = evaluate(Stay(), cfg, range(30), batch_worlds=7)
        assert ev.mean_reward == pytest.approx(per_agent.mean())
        assert ev.success_rate == pytest.approx(world.success.mean())


def test_resume_compares_settings_as_the_checkpoint_stores_them(tmp_path):
    from uanet_swarm.connectivity import DiskLinks

    small = {"dvin": DVINConfig(vi_iterations=5, hidden_channels=8, fnc_field=True,
                                lookahead=(2,)),  # a tuple here, a list in the JSON
             "episodes_per_epoch": 16, "train_episodes": 16}
    train(tiny_config(**small), tmp_path, progress=False)
    train(tiny_config(**small, epochs=2), tmp_path, resume=True, progress=False)
    assert len((tmp_path / "log.csv").read_text().strip().splitlines()) == 3
    with pytest.raises(ValueError, match="links=DiskLinks.*not a plain value"):
        tiny_config(env={**TINY_ENV, "links": DiskLinks(3.0)})  # could not be resumed
    with pytest.raises(ValueError, match=r"\['history', 'n_agents'\] are set by"):
        tiny_config(env={**TINY_ENV, "n_agents": 3, "history": 2})  # not silently replaced


@pytest.mark.parametrize("tau", [1e-40, 1e-3, 1.0, 1e3, 1e5])
def test_run_time_action_is_the_best_allowed_one_whatever_the_temperature(tau):
    from policies.dvin import action_probabilities, select_actions

    q = torch.tensor([[0.5, 0.50001, 0.1, 0.9, 0, 0, 0, 0, 0]])
    mask = np.array([[1, 1, 1, 0, 1, 1, 1, 1, 1]])  # the best value's move is forbidden
    config = DVINConfig(temperature=tau)
    assert select_actions(q, np.array([False]), config, mask=mask).tolist() == [1]
    # Algorithm 1, line 2: at the threshold an agent stays, at run time and in training
    assert select_actions(q, np.array([True]), config, mask=mask).tolist() == [0]
    both = torch.cat([q, q])
    explore = select_actions(both, np.array([True, False]), config, epsilon=1.0,
                             rng=np.random.default_rng(0))
    assert explore[0] == 0
    probs = action_probabilities(q, config, mask)
    assert torch.isfinite(probs).all() and probs[0, 3] == 0
    assert probs.sum().item() == pytest.approx(1.0)


def test_softmax_temperature_and_epsilon_greedy_act_as_eqs_8_and_9_say():
    """Eq. 8: p(a) / p(b) = exp((q_a - q_b) / tau); a boxed-in agent (every move masked)
    may still stay. Eq. 9: a share epsilon of the actions is drawn uniformly over all
    nine, so about epsilon * 8/9 of them are not the greedy one."""
    from policies.dvin import action_probabilities, select_actions

    q = torch.tensor([[1.0, 0, 0, 0, 0, 0, 0, 0, 0]])
    for tau in (0.5, 2.0):
        p = action_probabilities(q, DVINConfig(temperature=tau))[0]
        assert (p[0] / p[1]).item() == pytest.approx(np.exp(1 / tau), rel=1e-5)
    boxed_in = np.zeros((1, 9), np.int8)
    assert action_probabilities(q[:, [1, 0, 2, 3, 4, 5, 6, 7, 8]], DVINConfig(),
                                boxed_in)[0].tolist() == [1.0] + [0.0] * 8
    n = 20_000
    greedy = torch.zeros((n, 9))
    greedy[:, 3] = 1.0
    for epsilon in (0.2, 0.6):
        acts = select_actions(greedy, np.zeros(n, bool), DVINConfig(), epsilon=epsilon,
                              rng=np.random.default_rng(0))
        assert (acts != 3).mean() == pytest.approx(epsilon * 8 / 9, abs=0.015)
        assert set(acts.tolist()) == set(range(9))


def test_episodic_returns_are_the_discounted_sums_of_the_rewards_after_each_step():
    """Eq. 12 by hand: rewards -0.05, -0.05, 1 (success), then 0 after the episode's end;
    a second agent crashes at once."""
    from policies.train import episodic_returns

    rewards = np.array([[-0.05, -1.0], [-0.05, 0.0], [1.0, 0.0], [0.0, 0.0]])
    want = [[-0.05 + 0.9 * (-0.05) + 0.81 * 1.0, -1.0], [-0.05 + 0.9 * 1.0, 0.0],
            [1.0, 0.0], [0.0, 0.0]]
    np.testing.assert_allclose(episodic_returns(rewards, 0.9), want, rtol=0, atol=1e-12)


# --- bad input is refused before anything changes ---------------------------------------
def _tree(folder) -> dict:
    return {str(f.relative_to(folder)): f.read_bytes() for f in sorted(folder.rglob("*"))
            if f.is_file()}


def test_an_export_path_that_is_its_own_sidecar_or_the_runs_own_file_is_refused(
        tmp_path, capsys):
    from policies.train import check_weights_path, save_weights
    from uanet_swarm.cli import main

    model = DVIN(DVINConfig(hidden_channels=8))
    for bad in ("w.json", "w", "w.pt"):
        with pytest.raises(ValueError, match=f"{bad}.*must end in .safetensors"):
            save_weights(tmp_path / bad, model, {})
    assert list(tmp_path.iterdir()) == []  # nothing written
    save_weights(tmp_path / "w.safetensors", model, {"command": "x", "eval": float("nan")})
    loaded, metadata = load_checkpoint(tmp_path / "w.safetensors")  # the control
    assert loaded.config == model.config and metadata["eval"] == "null"

    def strict(token):
        raise ValueError(f"not strict JSON: {token}")

    sidecar = json.loads((tmp_path / "w.json").read_text(), parse_constant=strict)
    assert sidecar["command"] == "x" and sidecar["eval"] is None  # NaN (no evaluation): null
    run = tmp_path / "run"
    before = _tree(tmp_path)
    for argv, match in (
            (["train", "--export", str(tmp_path / "W.json")], "W.json' must end in"),
            (["train", "--export", str(run / "checkpoint.safetensors")],
             "run/checkpoint.safetensors' is the run's resumable checkpoint"),
            (["train", "--export", str(run / "best.safetensors")],  # refused before training
             "run/best.safetensors' is the run's best weights (the file exported)"),
            (["train", "--export", str(tmp_path / "w.safetensors")],  # finished weights
             "w.safetensors exists: choose another path, or --force to replace it"),
            (["train-forecast", "--episodes", "1"], "run' must end in .safetensors")):
        # refused up front: the run would take seconds and write run/
        assert main([*argv, "--out", str(run), "--epochs", "1", "--no-progress"]) == 2
        assert match in capsys.readouterr().err
        assert _tree(tmp_path) == before and not run.exists()
    forecast = ["train-forecast", "--out", str(tmp_path / "w.safetensors"), "--episodes", "2",
                "--steps", "1", "--epochs", "1", "--hidden", "2", "--lookahead", "1",
                "--no-progress"]
    assert main(forecast) == 2 and _tree(tmp_path) == before  # not over finished weights
    assert "w.safetensors exists: choose another path, or --force" in capsys.readouterr().err
    assert main([*forecast, "--force"]) == 0  # replaced on purpose
    assert load_checkpoint(tmp_path / "w.safetensors")[0].config.relay_forecast > 0
    (tmp_path / "link.safetensors").symlink_to(run / "checkpoint.safetensors")
    with pytest.raises(ValueError, match="resumable checkpoint"):  # a link to it too
        check_weights_path(tmp_path / "link.safetensors", run)
    assert check_weights_path(run / "other.safetensors", run).name == "other.safetensors"


@pytest.mark.parametrize("argv, match", [
    (["train", "--lr", "inf"], "TrainConfig.lr (--lr)=inf"),
    (["train", "--lr", "nan"], "TrainConfig.lr (--lr)=nan"),
    (["train", "--fnc-shaping", "inf"], "fnc_shaping (--fnc-shaping)=inf"),
    (["train", "--gamma", "nan"], "gamma (--gamma)=nan"),
    (["train", "--max-grad-norm", "nan"], "max_grad_norm (--max-grad-norm)=nan"),
    (["train", "--fnc-field", "--init", "relay", "--prior-discount", "nan"],
     "DVINConfig.prior_discount (--prior-discount)=nan"),
    (["train", "--fnc-field", "--init", "relay", "--prior-discount", "inf"],
     "DVINConfig.prior_discount (--prior-discount)=inf"),
    (["train-forecast", "--lr", "inf"], "--lr must be a finite number > 0, got inf"),
    (["train-forecast", "--fnc-weight", "nan"], "prior_fnc_weight=nan"),
])
def test_non_finite_settings_are_refused_before_any_work(tmp_path, capsys, argv, match):
    from uanet_swarm.cli import main

    small = (["--out", str(tmp_path / "w.safetensors"), "--episodes", "2", "--epochs", "1"]
             if argv[0] == "train-forecast" else
             ["--out", str(tmp_path / "run"), "--epochs", "1", "--episodes-per-epoch", "2",
              "--eval-episodes", "0", "--vi-iterations", "2", "--hidden-channels", "4"])
    assert main([*argv, *small, "--no-progress"]) == 2  # seconds if it were not refused
    assert match in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_train_config_floats_must_be_finite_numbers_but_no_clipping_is_allowed():
    for name in ("gamma", "epsilon", "lr", "imitation_tau", "fnc_shaping", "max_grad_norm"):
        for bad in (math.nan, "0.1", True, None):
            with pytest.raises(ValueError, match=f"TrainConfig.{name}="):
                tiny_config(**{name: bad})
    for name in ("lr", "imitation_tau", "fnc_shaping"):
        with pytest.raises(ValueError, match=f"TrainConfig.{name}=inf"):
            tiny_config(**{name: math.inf})
    assert tiny_config(max_grad_norm=math.inf).max_grad_norm == math.inf  # no clipping
    for bad in (1.5, -0.1):  # a probability
        with pytest.raises(ValueError, match=f"TrainConfig.epsilon={bad}"):
            tiny_config(epsilon=bad)
    from policies.dvin import time_expanded_prior
    from policies.train import train_relay_forecast

    with pytest.raises(ValueError, match="lr=inf"):  # before its samples are drawn
        train_relay_forecast(time_expanded_prior(relay_forecast=0.01), range(1),
                             lr=math.inf, progress=False)


def test_time_expanded_planners_take_their_options_and_refuse_weights_of_another_kind(
        tmp_path):
    """The hand-set prior plans with the grid's moves at discount 0.99; ``dvin-te[...]``
    options reach its reward map; ``dvin-tf`` refuses time-expanded weights that have no
    relay forecast (they would play as ``dvin-te`` under its name)."""
    from policies.dvin import ForecastDVINPolicy, time_expanded_prior
    from policies.registry import make_policy

    prior = time_expanded_prior()
    assert prior.config.prior_discount == 0.99
    assert torch.equal(prior.vi.weight, move_kernels(0.99))
    te = make_policy("dvin-te[fnc_weight=0.01]")
    assert te.config.prior_fnc_weight == 0.01
    assert te.model.reward.weight[0, 2, 0, 0].item() == pytest.approx(-0.01)
    assert make_policy("dvin-te").config.prior_fnc_weight != 0.01
    path = tmp_path / "te.safetensors"
    save_checkpoint(path, prior)  # relay_forecast = 0
    with pytest.raises(CheckpointError, match="relay forecast"):
        ForecastDVINPolicy(path)


def test_a_diverged_model_is_never_saved_over_the_last_good_checkpoint(tmp_path):
    from policies.train import save_weights

    path = tmp_path / "w.safetensors"
    model = DVIN(DVINConfig(hidden_channels=8))
    save_checkpoint(path, model)
    good = path.read_bytes()
    with torch.no_grad():
        model.reward.bias.fill_(float("nan"))
    with pytest.raises(ValueError, match="diverged: tensor model.reward.bias has non-finite"):
        save_checkpoint(path, model)
    with pytest.raises(ValueError, match="diverged: tensor optim.0.exp_avg has non-finite"):
        save_checkpoint(path, DVIN(DVINConfig(hidden_channels=8)),
                        {"optim.0.exp_avg": torch.tensor([1.0, math.inf])})
    with pytest.raises(ValueError, match="diverged"):
        save_weights(path, model, {})
    assert path.read_bytes() == good and sorted(f.name for f in tmp_path.iterdir()) == [
        "w.safetensors"]


def test_a_diverging_run_stops_with_the_last_good_epoch_kept(tmp_path, monkeypatch):
    """An epoch that ends with non-finite weights writes no log row and no checkpoint."""
    import policies.train as train_module

    train(tiny_config(), tmp_path, progress=False)
    before = _tree(tmp_path)
    real_step = torch.optim.Adam.step

    def diverge(self, *args, **kwargs):
        out = real_step(self, *args, **kwargs)
        with torch.no_grad():
            self.param_groups[0]["params"][0].fill_(float("inf"))
        return out

    monkeypatch.setattr(torch.optim.Adam, "step", diverge)
    with pytest.raises(ValueError, match=r"diverged in epoch 2: tensor model\..* non-finite.*"
                                         "checkpoint.safetensors"):
        train_module.train(tiny_config(epochs=2), tmp_path, resume=True, progress=False)
    assert _tree(tmp_path) == before


def _rewrite(path, edit) -> None:
    """Rewrite the checkpoint at ``path`` with its tensors and metadata changed in place by
    ``edit(tensors, metadata)``, and a correct SHA-256 (only the checks can refuse it)."""
    from safetensors.torch import save_file

    from policies.dvin import checkpoint_digest

    tensors, metadata = read_checkpoint(path)
    edit(tensors, metadata)
    metadata["sha256"] = checkpoint_digest(tensors, metadata)
    save_file(tensors, str(path), metadata=metadata)


def _training_checkpoint(path, model, optimizer, epoch=0, edit=None):
    """A training checkpoint of ``model`` and ``optimizer``, its optimizer tensors and
    metadata changed by ``edit(tensors, metadata)``, with a correct SHA-256."""
    from policies.train import save_training_checkpoint

    save_training_checkpoint(path, model, optimizer, tiny_config(), epoch)
    if edit is not None:
        _rewrite(path, edit)
    return path


def test_a_bad_optimizer_state_or_epoch_is_refused_before_anything_changes(tmp_path):
    torch.manual_seed(0)
    source = DVIN(DVINConfig(hidden_channels=8))
    optimizer = torch.optim.Adam(source.parameters())
    source(torch.rand(2, source.config.in_channels, 8, 8)).sum().backward()
    optimizer.step()
    first = next(k for k in read_checkpoint(_training_checkpoint(
        tmp_path / "probe.safetensors", source, optimizer))[0] if k.endswith(".exp_avg"))
    idx = first.split(".")[1]

    def setting(key, value):
        return lambda t, m: m.update({key: json.dumps(value)})

    def groups(change):
        def edit(t, m):
            g = json.loads(m["param_groups"])
            change(g[0])
            m["param_groups"] = json.dumps(g)
        return edit

    cases = {
        "step NaN": (lambda t, m: t.update({f"optim.{idx}.step": torch.tensor(math.nan)}),
                     f"parameter {idx}: step"),
        "step -1": (lambda t, m: t.update({f"optim.{idx}.step": torch.tensor(-1.0)}),
                    "step"),
        "step 1.5": (lambda t, m: t.update({f"optim.{idx}.step": torch.tensor(1.5)}),
                     "whole number"),
        "exp_avg shape": (lambda t, m: t.update({first: torch.zeros(3)}), "exp_avg has shape"),
        "exp_avg dtype": (lambda t, m: t.update({first: t[first].double()}), "float64"),
        "exp_avg inf": (lambda t, m: t[first].view(-1).__setitem__(0, math.inf),
                        "exp_avg has non-finite"),
        "bad name": (lambda t, m: t.update({"optim.x.y": torch.zeros(1)}),
                     "bad optimizer tensor name 'optim.x.y'"),
        "no name": (lambda t, m: t.update({"optim.0": torch.zeros(1)}), "'optim.0'"),
        "no param": (lambda t, m: t.update({"optim.99.step": torch.tensor(1.0)}),
                     "parameter 99"),
        "missing slot": (lambda t, m: t.pop(first), "expected \\['exp_avg'"),
        "extra slot": (lambda t, m: t.update({f"optim.{idx}.junk": torch.zeros(1)}), "junk"),
        "stray tensor": (lambda t, m: t.update({"junk": torch.zeros(1)}), "unexpected tensor"),
        "epoch -5": (setting("epoch", -5), "epoch -5"),
        "epoch 1.7": (setting("epoch", 1.7), "epoch 1.7"),
        "epoch true": (setting("epoch", True), "epoch True"),
        "lr nan": (groups(lambda g: g.update(lr=math.nan)), "setting lr=nan"),
        "lr str": (groups(lambda g: g.update(lr="0.1")), "setting lr='0.1'"),
        "betas": (groups(lambda g: g.update(betas=[0.9])), "setting betas"),
        "groups": (setting("param_groups", {"params": []}), "param_groups must be"),
    }
    torch.manual_seed(1)
    target = DVIN(DVINConfig(hidden_channels=8))
    target_opt = torch.optim.Adam(target.parameters())
    weights, adam = _weights(target), _adam_state(target_opt)
    for name, (edit, match) in cases.items():
        bad = _training_checkpoint(tmp_path / f"{name}.safetensors", source, optimizer,
                                   3, edit)
        with pytest.raises(CheckpointError, match=f"{bad.name}.*{match}"):
            load_training_checkpoint(bad, target, target_opt)
        assert all(torch.equal(weights[k], v) for k, v in target.state_dict().items()), name
        assert _same_state(adam, _adam_state(target_opt)), name
    good = _training_checkpoint(tmp_path / "good.safetensors", source, optimizer, 3)
    assert load_training_checkpoint(good, target, target_opt)["epoch"] == 3  # the control


def test_a_resume_with_a_bad_epoch_or_log_changes_no_file(tmp_path):
    from policies.train import CSV_FIELDS

    run = tmp_path / "run"
    train(tiny_config(), run, progress=False)
    train(tiny_config(epochs=2), run, resume=True, progress=False)
    ckpt, log = run / "checkpoint.safetensors", run / "log.csv"
    good_ckpt, good_log = ckpt.read_bytes(), log.read_text()
    _rewrite(ckpt, lambda t, m: m.update(epoch="-5"))  # with a correct digest
    before = _tree(run)
    with pytest.raises(CheckpointError, match="checkpoint.safetensors: bad training "
                                              "checkpoint epoch -5"):
        train(tiny_config(epochs=3), run, resume=True, progress=False)
    assert _tree(run) == before  # log.csv's rows are all there
    ckpt.write_bytes(good_ckpt)
    header, *rows = good_log.splitlines()
    assert header.split(",") == list(CSV_FIELDS)
    drop = CSV_FIELDS.index("eval_success_rate")
    no_column = [",".join(c for i, c in enumerate(r.split(",")) if i != drop)
                 for r in [header, *rows]]
    cells = rows[0].split(",")
    cells[CSV_FIELDS.index("loss")] = "abc"
    not_a_number = [header, ",".join(cells), *rows[1:]]
    for lines, match in ((no_column, "no column.*eval_success_rate"), (not_a_number, "abc")):
        log.write_text("\n".join(lines) + "\n")
        before = _tree(run)
        with pytest.raises(ValueError, match=rf"log\.csv: not a training log.*{match}"):
            train(tiny_config(epochs=3), run, resume=True, progress=False)
        assert _tree(run) == before, match


@pytest.mark.parametrize("field, value, match", [
    ("out_of_map_value", "y", "finite real"), ("out_of_map_value", math.nan, "finite real"),
    ("prior_discount", math.nan, "finite real"), ("prior_discount", 1.5, r"\[0, 1\]"),
    ("temperature", math.inf, "finite real"), ("relay_forecast", "0.1", "finite real"),
    ("prior_fnc_weight", None, "finite real"), ("respect_action_mask", "maybe", "bool"),
    ("respect_action_mask", 1, "bool"), ("fnc_field", 1, "bool"),
    ("vi_iterations", 10_001, "<= 10000"), ("hidden_channels", 4097, "<= 4096"),
    ("hidden_kernel", 11, "<= 9"), ("history", 65, "<= 64"), ("forecast_hidden", 1025, "<= 1024"),
    ("lookahead", tuple(range(1, 66)), "<= 64 steps"), ("vi_iterations", True, "an int"),
    ("init", ["relay"], "a str"),
])
def test_every_dvin_config_field_is_type_and_range_checked_also_in_a_checkpoint(
        tmp_path, field, value, match):
    with pytest.raises(ValueError, match=f"DVINConfig.{field}=.*{match}"):
        DVINConfig(**{field: value})
    path = tmp_path / "w.safetensors"  # a checkpoint with a correct digest
    save_checkpoint(path, DVIN(DVINConfig(hidden_channels=8)))

    def edit(tensors, metadata):
        config = json.loads(metadata["dvin_config"])
        config[field] = list(value) if isinstance(value, tuple) else value
        metadata["dvin_config"] = json.dumps(config)

    _rewrite(path, edit)
    with pytest.raises(CheckpointError, match=f"w.safetensors: bad .*dvin_config.*{field}"):
        load_checkpoint(path)
    assert DVINConfig(out_of_map_value=-1, prior_discount=np.float32(0.5)).history == 0


def test_checkpoint_tensors_must_have_the_models_dtype(tmp_path):
    path = tmp_path / "w.safetensors"
    for dtype in (torch.float64, torch.int64, torch.float16):
        save_checkpoint(path, DVIN(DVINConfig(hidden_channels=8)))
        _rewrite(path, lambda t, m, d=dtype: t.update(
            {"model.vi.weight": t["model.vi.weight"].to(d)}))
        with pytest.raises(CheckpointError, match=f"w.safetensors: tensor vi.weight has "
                                                  f"dtype {dtype}, expected torch.float32"):
            load_checkpoint(path)


def test_dvin_policy_threads_and_options_are_checked_before_anything_changes():
    from policies.registry import make_policy

    model = DVIN(DVINConfig(hidden_channels=8))
    threads = torch.get_num_threads()
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match=f"threads={bad!r}"):
            DVINPolicy(model=model, threads=bad)
    with pytest.raises(ValueError, match="threads=0"):
        make_policy("dvin[threads=0]")
    with pytest.raises(ValueError, match="respect_action_mask='maybe'"):
        make_policy("dvin[respect_action_mask=maybe]")
    assert torch.get_num_threads() == threads
    assert DVINPolicy(model=model, threads=None).config.respect_action_mask is True


def test_configs_take_numpy_scalars_as_python_numbers():
    """As EnvConfig does: numpy ints and floats (e.g. from a sweep's np.arange) are taken
    and stored as Python numbers, so the config still goes into a checkpoint's JSON."""
    dvin = DVINConfig(vi_iterations=np.int64(12), temperature=np.float32(0.5))
    assert type(dvin.vi_iterations) is int and type(dvin.temperature) is float
    assert json.loads(json.dumps(dvin.__dict__, default=list))["vi_iterations"] == 12
    cfg = TrainConfig(epochs=np.int32(2), lr=np.float64(1e-3), dvin=dvin)
    assert type(cfg.epochs) is int and type(cfg.lr) is float
    with pytest.raises(ValueError, match=r"vi_iterations=np.True_: must be an int"):
        DVINConfig(vi_iterations=np.bool_(True))
    from policies.dvin import DEFAULT_WEIGHTS

    assert DVINPolicy(threads=np.int64(1)).config == load_checkpoint(DEFAULT_WEIGHTS)[0].config


def test_dvin_policy_refuses_bad_weights_and_models_before_any_setting(tmp_path):
    """An empty or non-path ``weights`` used to load the shipped model silently; a model
    that is not a DVIN failed on ``.config``; ``dvin-tf`` refused foreign weights only
    after setting torch's threads."""
    from policies.dvin import ForecastDVINPolicy

    for weights in ("", 0, 123, False):
        with pytest.raises(ValueError, match=rf"invalid DVINPolicy weights={weights!r}"):
            DVINPolicy(weights)
    with pytest.raises(ValueError, match="invalid DVINPolicy model='x'"):
        DVINPolicy(model="x")
    with pytest.raises(ValueError, match="weights or a model, not both"):
        DVINPolicy("w.safetensors", model=DVIN(DVINConfig(vi_iterations=2)))
    path = tmp_path / "plain.safetensors"
    save_checkpoint(path, DVIN(DVINConfig(vi_iterations=2)))
    threads = torch.get_num_threads()
    with pytest.raises(CheckpointError,
                       match=r"not a time-expanded DVIN with a relay.*as dvin@FILE"):
        ForecastDVINPolicy(path, threads=threads + 1)
    assert torch.get_num_threads() == threads
    with pytest.raises(ValueError, match=r"DVINConfig fields must be a dict, got None"):
        DVINConfig.from_dict(None)


def test_dvin_config_stores_lookahead_as_the_env_does(tmp_path):
    """``lookahead=2`` and numpy steps passed the check but were kept as given: the model
    then failed on ``len`` and a checkpoint on JSON. They are stored as a tuple of ints."""
    for given in (2, [2], (np.int64(2),)):
        config = DVINConfig(vi_iterations=2, hidden_channels=3, fnc_field=True,
                            lookahead=given)
        assert config.lookahead == (2,) and type(config.lookahead[0]) is int
        save_checkpoint(tmp_path / "la.safetensors", DVIN(config))
        assert load_checkpoint(tmp_path / "la.safetensors")[0].config == config


def test_decide_refuses_arguments_that_do_not_fit_the_observations():
    from uanet_swarm import EnvConfig, World

    policy = DVINPolicy()
    world = World.from_seeds(EnvConfig(split="test"), [0, 1])
    obs, mask = observe_for(world, policy.config)[:, 0], world.action_mask()[:, 0]
    good = {"obs": obs, "fnc": world.fnc, "threshold": 1.0, "mask": mask,
            "steps_left": np.array([20, 20])}
    assert policy.decide(**good).shape == (2,)
    for change, message in (({"fnc": world.fnc[:1]}, r"fnc must be numbers of shape \(2,\)"),
                            ({"threshold": math.nan}, "threshold must be a finite number"),
                            ({"mask": mask[:, :5]}, r"mask must be .* shape \(2, 9\).*\(2, 5\)"),
                            ({"steps_left": np.array([1.5, 2.0])}, "steps_left must be ints"),
                            ({"steps_left": np.array([3])}, r"steps_left .*got int64 \(1,\)"),
                            ({"obs": obs[0]}, r"obs must be \(N, C, G, G\)")):
        with pytest.raises(ValueError, match=message):
            policy.decide(**{**good, **change})


def test_save_checkpoint_refuses_extra_tensors_that_shadow_the_model(tmp_path):
    model, path = DVIN(DVINConfig(vi_iterations=2)), tmp_path / "c.safetensors"
    for extra in ({"model.vi.weight": torch.zeros(9, 2, 3, 3)}, {"step": 3}):
        with pytest.raises(ValueError, match=r"extra tensor .* not written"):
            save_checkpoint(path, model, extra)
        assert not path.exists()


def test_training_entry_points_refuse_bad_arguments_before_any_work(tmp_path):
    """``train`` with a dict config or ``resume="no"``, ``evaluate`` and
    ``train_relay_forecast`` with bad seeds or sizes, ``save_weights`` with no info or a
    folder for its sidecar, and exporting a checkpoint onto itself: refused by name,
    before any folder, file or torch seed changes."""
    from policies.dvin import time_expanded_prior
    from policies.train import export_weights, save_weights, train_relay_forecast
    from uanet_swarm import EnvConfig, World

    run = tmp_path / "run"
    for config, resume, message in (({"epochs": 1}, False, "must be a TrainConfig"),
                                    (TrainConfig(), "no", "resume must be True or False")):
        with pytest.raises(ValueError, match=message):
            train(config, run, resume=resume)
        assert not run.exists()
    policy = DVINPolicy(model=DVIN(DVINConfig(vi_iterations=2)))
    for seeds, message in (([1.7], "got 1.7"), (["3"], "got '3'"), ([True], "got True"),
                           ([], "at least one episode"), ("12", "a sequence of ints")):
        with pytest.raises(ValueError, match=rf"evaluate seed.*{message}"):
            evaluate(policy, EnvConfig(**TINY_ENV), seeds)
    with pytest.raises(ValueError, match="seed must be a non-negative int, got 1.7"):
        World.from_seeds(EnvConfig(**TINY_ENV), [0, 1.7])  # was played as seed 1
    with pytest.raises(ValueError, match="evaluate batch_worlds must be >= 1, got 0"):
        evaluate(policy, EnvConfig(**TINY_ENV), [0], batch_worlds=0)
    model = time_expanded_prior(relay_forecast=0.3)  # its random forecast drawn first
    torch.manual_seed(123)
    state = torch.get_rng_state()
    for bad, message in (({"seeds": []}, "seeds must name at least one"),
                         ({"batch": 0}, "batch must be >= 1, got 0"),
                         ({"epochs": -1}, "epochs must be >= 1, got -1"),
                         ({"steps": 1.5}, "steps must be an int, got 1.5"),
                         ({"seed": -1}, "seed must be a non-negative int, got -1")):
        with pytest.raises(ValueError, match=f"train_relay_forecast {message}"):
            train_relay_forecast(model, **{"seeds": [0], **bad}, env=TINY_ENV,
                                 progress=False)
        assert torch.equal(torch.get_rng_state(), state)
    weights = tmp_path / "w.safetensors"
    with pytest.raises(ValueError, match="weights info must be a dict, got None"):
        save_weights(weights, policy.model, None)
    (tmp_path / "w.json").mkdir()
    with pytest.raises(IsADirectoryError, match="w.json' is a directory"):
        save_weights(weights, policy.model, {})
    assert not weights.exists()
    ckpt = tmp_path / "checkpoint.safetensors"
    save_checkpoint(ckpt, policy.model)
    before = ckpt.read_bytes()
    with pytest.raises(ValueError, match="is the checkpoint .* being exported"):
        export_weights(ckpt, tmp_path / "." / "checkpoint.safetensors")
    assert ckpt.read_bytes() == before


def test_cli_training_commands_take_the_scenario_from_env(tmp_path, monkeypatch, capsys):
    """train, train-forecast and sweep take --env: train keeps it in its config (a resume
    with another --env is refused by name), train-forecast hands it to its samples;
    settings each command fixes itself are refused by name, before any work."""
    import policies.train as train_module
    from uanet_swarm.cli import main

    run = tmp_path / "run"
    small = ["--out", str(run), "--epochs", "1", "--episodes-per-epoch", "2",
             "--eval-episodes", "0", "--vi-iterations", "2", "--hidden-channels", "4",
             "--env", "grid_size=12", "--env", "n_nodes=10", "--env", "comm_range=4",
             "--no-progress"]
    assert main(["train", *small]) == 0
    saved = json.loads(read_checkpoint(run / "checkpoint.safetensors")[1]["train_config"])
    assert saved["env"] == {"grid_size": 12, "n_nodes": 10, "comm_range": 4}
    capsys.readouterr()
    other = [a if a != "comm_range=4" else "comm_range=5" for a in small]
    assert main(["train", *other, "--resume"]) == 2
    assert "'comm_range': 4" in capsys.readouterr().err

    seen = {}

    def train_relay_forecast(*args, **kwargs):
        seen.update(kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(train_module, "train_relay_forecast", train_relay_forecast)
    assert main(["train-forecast", "--out", str(tmp_path / "f.safetensors"), "--env",
                 "mobility=synthetic", "--no-progress"]) == 130
    assert seen["env"] == {"mobility": "synthetic"}
    for argv, message in (
            (["train", "--env", "history=2", "--out", str(tmp_path / "h")],
             "['history'] are set by TrainConfig.n_agents"),
            (["train-forecast", "--env", "continuous=false", "--out",
              str(tmp_path / "c.safetensors")], "--env continuous: set by the forecast's"),
            (["train-forecast", "--env", "grid_size=2", "--out",
              str(tmp_path / "g.safetensors")], "grid_size=2"),
            (["sweep", "--env", "threshold=0.9", "--episodes", "1"],
             "--env threshold: sweep sets it")):
        assert main(argv) == 2
        assert message in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # nothing else written


def test_cli_train_resume_takes_the_untyped_settings_from_the_checkpoint(tmp_path, capsys):
    """`train --out RUN --resume` needs no other flag: the run's settings (its --epochs
    too) come from its checkpoint, and the result is the run straight through; a typed
    setting that differs is still refused by name. Its exported weights name the first
    command line and the resume's."""
    from policies.train import export_weights
    from uanet_swarm.cli import main
    from uanet_swarm.commands._common import command_line

    flags = ["--epochs", "2", "--episodes-per-epoch", "2", "--eval-episodes", "0",
             "--vi-iterations", "2", "--hidden-channels", "4", "--lr", "0.003",
             "--fnc-field", "--init", "relay", "--env", "grid_size=12", "--env", "n_nodes=10",
             "--no-progress"]
    assert main(["train", "--out", str(tmp_path / "straight"), *flags]) == 0
    run = tmp_path / "run"
    first = ["--epochs", "1", *flags[2:]]  # the same run, stopped after epoch 1
    assert main(["train", "--out", str(run), *first]) == 0
    saved = json.loads(read_checkpoint(run / "checkpoint.safetensors")[1]["train_config"])
    assert saved["epochs"] == 1
    capsys.readouterr()
    assert main(["train", "--out", str(run), "--resume", "--lr", "0.01"]) == 2
    assert "lr=0.003 (now 0.01)" in capsys.readouterr().err
    # parsed outside cli.main (no command line kept): every option counts as typed
    from uanet_swarm.cli import build_parser

    args = build_parser().parse_args(["train", "--out", str(run), "--resume"])
    with pytest.raises(ValueError, match="written with other settings"):
        args.func(args)
    assert main(["train", "--out", str(run), "--resume"]) == 0  # its own --epochs 1: done
    assert "has done 1 epochs (--epochs 1): nothing to train" in capsys.readouterr().out
    # a typed setting that matches the run, though it needs another one (--init relay
    # reads the FNC field) that is not typed: taken with the run's own
    assert main(["train", "--out", str(run), "--resume", "--epochs", "2", "--init", "relay",
                 "--no-progress"]) == 0
    want = read_checkpoint(tmp_path / "straight" / "checkpoint.safetensors")[0]
    got = read_checkpoint(run / "checkpoint.safetensors")[0]
    assert want.keys() == got.keys() and all(torch.equal(want[k], got[k]) for k in want)
    # the weights record the first command line and the resume that trained on, not
    # only the command that exported them
    weights = tmp_path / "w.safetensors"
    assert main(["train", "--out", str(run), "--resume", "--export", str(weights)]) == 0
    sidecar = json.loads(weights.with_suffix(".json").read_text())
    assert sidecar["command"] == command_line(["train", "--out", str(run), *first])
    assert sidecar["resumed"] == [command_line(["train", "--out", str(run), "--resume",
                                                "--epochs", "2", "--init", "relay",
                                                "--no-progress"])]
    straight = tmp_path / "straight.safetensors"
    export_weights(tmp_path / "straight" / "checkpoint.safetensors", straight, "not used")
    sidecar = json.loads(straight.with_suffix(".json").read_text())
    assert "resumed" not in sidecar and sidecar["command"] == command_line(
        ["train", "--out", str(tmp_path / "straight"), *flags])


def test_cli_train_names_the_files_it_wrote_and_a_finished_resume(tmp_path, capsys):
    """Each epoch's row is printed without the progress bar too; without held-out
    episodes no best.safetensors is written, so none is named; a
    resume of a run that has its --epochs says there is nothing to train; a look-ahead
    of 100000 steps is refused in one short line."""
    from uanet_swarm.cli import main

    run = tmp_path / "run"
    small = ["--out", str(run), "--epochs", "1", "--episodes-per-epoch", "2",
             "--eval-episodes", "0", "--vi-iterations", "2", "--hidden-channels", "4",
             "--no-progress"]
    assert main(["train", *small]) == 0
    out = capsys.readouterr().out
    assert out.startswith("epoch=1 episodes=2 updates=1 loss=")  # no bar, the row still
    assert out.endswith(f"run written to {run}/ (log.csv, checkpoint.safetensors)\n")
    assert not (run / "best.safetensors").exists()
    written = {f.name: (f.read_bytes(), f.stat().st_mtime_ns) for f in run.iterdir()}
    assert main(["train", *small, "--resume"]) == 0
    out = capsys.readouterr().out
    assert "has done 1 epochs (--epochs 1): nothing to train, no file of the run changed" in out
    assert "run written" not in out
    assert {f.name: (f.read_bytes(), f.stat().st_mtime_ns) for f in run.iterdir()} == written
    # epoch 2's log row written, its checkpoint lost: the run is not finished, it trains
    epoch_1 = (run / "checkpoint.safetensors").read_bytes()
    longer = [a if a != "1" else "2" for a in small]  # --epochs 2
    assert main(["train", *longer, "--resume"]) == 0
    (run / "checkpoint.safetensors").write_bytes(epoch_1)
    capsys.readouterr()
    assert main(["train", *longer, "--resume"]) == 0
    out = capsys.readouterr().out
    assert "nothing to train" not in out and out.startswith("epoch=2 ")
    assert len(read_log(run / "log.csv")) == 2
    assert main(["train", "--out", str(tmp_path / "la"), "--lookahead", "1-100000"]) == 2
    err = capsys.readouterr().err
    assert "(tuple, 100000 items): must have <= 64 steps" in err and len(err) < 300


def test_weights_and_checkpoints_record_the_host_they_were_trained_on(tmp_path, monkeypatch):
    """Every checkpoint records ``platform_info()`` (torch version, ATen CPU capability,
    threads, CPU model and kernel-choosing features; torch's None in a run without it);
    an exported weights file and its sidecar keep the training checkpoint's record, not
    the exporting host's, and null for a checkpoint with no record."""
    from policies.train import export_weights, save_weights
    from uanet_swarm.paths import _CPU_FLAGS, platform_info

    here = platform_info()
    assert here["torch"] == torch.__version__
    assert here["torch_threads"] == torch.get_num_threads()
    assert here["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert here["cpu_flags"] is None or set(here["cpu_flags"]) <= set(_CPU_FLAGS)
    assert json.loads(json.dumps(here)) == here
    model = DVIN(DVINConfig(vi_iterations=2))
    ckpt = tmp_path / "checkpoint.safetensors"
    save_checkpoint(ckpt, model)
    assert json.loads(load_checkpoint(ckpt)[1]["platform"]) == here
    elsewhere = {**here, "cpu": "another host", "torch_cpu_capability": "VSX"}
    save_checkpoint(ckpt, model, metadata={"platform": elsewhere, "epoch": 0})
    weights = export_weights(ckpt, tmp_path / "w.safetensors", command="uanet-swarm train")
    sidecar = json.loads(weights.with_suffix(".json").read_text())
    assert sidecar["platform"] == elsewhere
    assert json.loads(load_checkpoint(weights)[1]["platform"]) == elsewhere
    own = save_weights(tmp_path / "own.safetensors", model, {"command": "x"})
    assert json.loads(own.with_suffix(".json").read_text())["platform"] == here
    _rewrite(ckpt, lambda t, m: m.pop("platform"))  # as written before 2026-12-17
    old = export_weights(ckpt, tmp_path / "old.safetensors")
    assert json.loads(old.with_suffix(".json").read_text())["platform"] is None
    assert load_checkpoint(old)[1]["platform"] == "null"
    import sys

    monkeypatch.delitem(sys.modules, "torch")
    without = platform_info()
    assert [without[k] for k in ("torch", "torch_cpu_capability", "torch_threads")] == [None] * 3
    assert {k: v for k, v in without.items() if not k.startswith("torch")} == {
        k: v for k, v in here.items() if not k.startswith("torch")}


def test_a_resume_on_another_host_warns_and_goes_on(tmp_path, recwarn):
    """A run resumed on the host that wrote its checkpoint is silent; one whose checkpoint
    names another CPU and torch capability warns naming both, trains on, and its later
    checkpoints (and their export) keep that host as ``earlier_platforms``."""
    train(tiny_config(epochs=1), tmp_path, progress=False)
    train(tiny_config(epochs=2), tmp_path, resume=True, progress=False)
    assert not [w for w in recwarn if "another host" in str(w.message)]
    ckpt = tmp_path / "checkpoint.safetensors"
    # VSX: a POWER CPU's torch capability, which no x86 host running this test has
    _rewrite(ckpt, lambda t, m: m.update(platform=json.dumps(
        {**json.loads(m["platform"]), "cpu": "Elsewhere CPU", "torch_cpu_capability": "VSX"})))
    elsewhere = json.loads(read_checkpoint(ckpt)[1]["platform"])
    with pytest.warns(UserWarning, match=r"another host: cpu='Elsewhere CPU' \(now .*"
                                         r"torch_cpu_capability='VSX'"):
        train(tiny_config(epochs=3), tmp_path, resume=True, progress=False)
    assert len((tmp_path / "log.csv").read_text().strip().splitlines()) == 4  # 3 epochs
    from policies.train import export_weights
    from uanet_swarm.paths import platform_info

    metadata = read_checkpoint(ckpt)[1]  # this host, and the earlier one
    assert json.loads(metadata["platform"]) == platform_info()
    assert json.loads(metadata["earlier_platforms"]) == [elsewhere]
    sidecar = export_weights(ckpt, tmp_path / "w.safetensors", "stand-in").with_suffix(".json")
    assert json.loads(sidecar.read_text())["earlier_platforms"] == [elsewhere]
    # trained and resumed from Python (no command line): the export's stand-in names it
    assert json.loads(sidecar.read_text())["command"] == "stand-in"
    assert json.loads(metadata["commands"]) == {"command": ""}
    assert "resumed" not in json.loads(sidecar.read_text())
    recwarn.clear()
    train(tiny_config(epochs=4), tmp_path, resume=True, progress=False)  # here again: quiet
    assert not [w for w in recwarn if "another host" in str(w.message)]
    assert json.loads(read_checkpoint(ckpt)[1]["earlier_platforms"]) == [elsewhere]


_PLAY_THREE_EPISODES = """
import json
import policies.dvin as d
import uanet_swarm
from baselines.harness import make_planners
from policies.base import decide
env = uanet_swarm.parallel_env(split="test")
episodes = []
for policy in make_planners(["dvin", "dvin-te"]):
    for seed in (0, 39, 40):
        obs, infos = env.reset(seed=seed)
        policy.reset(env)
        fnc = []
        while env.agents:
            obs, _, _, _, infos = env.step(decide(policy, env, obs, infos))
            fnc.append(float(env.world.fnc[0]))
        path = env.world.agent_path[0, :env.world.t + 1, 0].tolist()
        episodes.append([policy.name, seed, env.world.outcome(0), path, fnc])
print(json.dumps({"compiled": [d._compiled_backups is not None, d._compiled_pooling is not None],
                  "episodes": episodes}))
"""


@pytest.mark.skipif(dvin_module._compiled_backups is None, reason="needs numba")
def test_numba_disable_jit_runs_the_torch_loops_and_plays_the_same():
    """With ``NUMBA_DISABLE_JIT=1`` (numba's debugging switch) every kernel runs as
    Python and the VI modules take their torch loops (an LLVM intrinsic has no Python
    form): the agent makes the same moves, step by step, as with the compiled kernels."""
    root = Path(__file__).resolve().parents[1]
    runs = {}
    for flag in ("0", "1"):
        env = {**os.environ, "NUMBA_DISABLE_JIT": flag,
               "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
        out = subprocess.run([sys.executable, "-c", _PLAY_THREE_EPISODES], env=env, cwd=root,
                             capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, out.stderr
        runs[flag] = json.loads(out.stdout.strip().splitlines()[-1])
    assert runs["0"]["compiled"] == [True, True]
    assert runs["1"]["compiled"] == [False, False]
    compiled, python = runs["0"]["episodes"], runs["1"]["episodes"]
    # test episode 0 times out for both; in 39 and 40 both connect the swarm in 7-10
    # steps, where staying or moving at random does not (Table 1's run)
    assert [e[:3] for e in compiled] == [
        ["dvin", 0, "timeout"], ["dvin", 39, "success"], ["dvin", 40, "success"],
        ["dvin-te", 0, "timeout"], ["dvin-te", 39, "success"], ["dvin-te", 40, "success"]]
    assert all(len({tuple(c) for c in e[3]}) > 2 for e in compiled)  # the agent moves
    assert python == compiled  # every cell of every path, every step's FNC


class _FirstMove(Policy):
    """A task for the tests: the lowest allowed move other than staying; counts its calls."""

    name = "first-move"

    def __init__(self):
        self.calls, self.resets, self.prepared = [], 0, 0

    def prepare(self, env):
        self.prepared += 1

    def reset(self, env):
        assert self.prepared, "reset before prepare"
        self.resets += 1

    def act(self, observations, infos):
        self.calls.append(sorted(observations))
        return {a: int(np.flatnonzero(o["action_mask"][1:])[0]) + 1
                for a, o in observations.items()}


def test_a_task_is_played_while_connected_and_dvin_moves_the_agents_when_not():
    """Algorithm 1, line 12 ("stay or perform its own task"): with ``task``, the agents
    play the task's move at every step with FNC >= threshold and DVIN's own move at every
    other step; the task is asked every step for every live agent (so it can keep its
    state) and reset with the policy."""
    from uanet_swarm import parallel_env

    task = _FirstMove()
    policy, plain = DVINPolicy(task=task), DVINPolicy()
    env = parallel_env(split="test", continuous=True, threshold=0.8, n_agents=2)
    kinds, steps = set(), 0
    for seed in range(3):
        observations, infos = env.reset(seed=seed)
        policy.reset(env), plain.reset(env)
        while env.agents:
            actions = policy.act(observations, infos)
            own = plain.act(observations, infos)
            connected = infos["uav_0"]["fnc"] >= 0.8 - 1e-9
            expected = own
            if connected:
                expected = task.act(observations, infos)
                task.calls.pop()  # the test's own call
            assert actions == expected
            kinds.add(connected)
            steps += 1
            observations, _, _, _, infos = env.step(actions)
    assert kinds == {True, False}  # both branches were played
    assert task.resets == 3 and task.prepared == 1
    assert len(task.calls) == steps  # asked every step, connected or not
    assert all(agents == ["uav_0", "uav_1"] for agents in task.calls)


def test_a_task_is_checked_named_and_carried_by_the_registry():
    from policies.base import PolicyError
    from policies.registry import make_policy
    from uanet_swarm import parallel_env

    with pytest.raises(ValueError, match="invalid DVINPolicy task=42: planner 42: cannot make"):
        DVINPolicy(task=42)
    with pytest.raises(ValueError, match="task='nosuch': unknown planner 'nosuch'"):
        make_policy("dvin-tf[task=nosuch]")
    policy = make_policy("dvin-tf[task=greedy]")
    assert policy.name == "dvin-tf[task=greedy]" and policy.task.name == "greedy"
    assert not policy.privileged and make_policy("dvin[task=exhaustive]").privileged
    assert make_policy("dvin-te[task=stay]").task.name == "stay"
    from baselines.harness import compare
    from policies.dvin import ForecastDVINPolicy

    named = ForecastDVINPolicy(task="greedy")  # from Python: named by its task too
    assert named.name == "dvin-tf[task=greedy]"
    assert DVINPolicy(task="stay").name == "dvin[task=stay]"
    rows = compare([ForecastDVINPolicy(), named], 1, seed=0).summary  # one table, two rows
    assert [r["planner"] for r in rows] == ["dvin-tf", "dvin-tf[task=greedy]"]
    with pytest.raises(ValueError, match="has a task .'greedy'.*act_world"):
        policy.act_world(World.from_seeds(EnvConfig(split="test"), [0]))
    bad = DVINPolicy(task=lambda observations, infos: {a: 9 for a in observations})
    env = parallel_env(split="test", continuous=True, threshold=0.0)  # always connected
    observations, infos = env.reset(seed=0)
    bad.reset(env)
    with pytest.raises(PolicyError, match="returned invalid action 9 for agent 'uav_0'"):
        bad.act(observations, infos)


def test_keep_planning_moves_agents_at_the_threshold_as_below_it():
    """``keep_planning=True`` drops Algorithm 1's line 12: an agent at the threshold gets
    the move DVIN would make below it (the plain policy stays); it is a bool, excludes a
    task, names the policy and is read from registry specs."""
    from policies.registry import make_policy

    world = World.from_seeds(EnvConfig(split="test"), range(6))
    plain, keep = DVINPolicy(), DVINPolicy(keep_planning=True)
    obs = observe_for(world, plain.config)[:, 0]
    mask = world.action_mask()[:, 0]
    at, below = np.ones(6), np.zeros(6)
    moves = plain.decide(obs, below, 1.0, mask)
    assert (plain.decide(obs, at, 1.0, mask) == 0).all() and (moves != 0).any()
    np.testing.assert_array_equal(keep.decide(obs, at, 1.0, mask), moves)
    np.testing.assert_array_equal(keep.decide(obs, below, 1.0, mask), moves)
    assert keep.name == "dvin[keep_planning=true]"
    with pytest.raises(ValueError, match="invalid DVINPolicy keep_planning='yes'"):
        DVINPolicy(keep_planning="yes")
    with pytest.raises(ValueError, match="a task or keep_planning=True, not both"):
        DVINPolicy(task="stay", keep_planning=True)
    assert make_policy("dvin-tf[keep_planning=true]").keep_planning
    assert make_policy("dvin-te[keep_planning=true]").name == "dvin-te[keep_planning=true]"
