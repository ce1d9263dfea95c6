"""Checkpoints: an Agent's full round trip, clear errors for bad files, no pickle, atomic writes."""
from __future__ import annotations

import json
import os
import pickle
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from sero_ros.core.agent import Agent, AgentSpec
from sero_ros.core.checkpoint import (CheckpointError, CheckpointHeader, load_checkpoint, read_header,
                                      save_checkpoint, unwritable)
from sero_ros.core.methods import LearnerConfig, method_config
from sero_ros.core.replay import ReplayBuffer

OBS, ACT, HIDDEN = 17, 6, 32   # half_cheetah's sizes, small networks
LOW = tuple(-1.0 - 0.1 * i for i in range(ACT))
HIGH = tuple(1.0 + 0.2 * i for i in range(ACT))


def _replay(rows: int = 40, seed: int = 0, capacity: int = 100) -> ReplayBuffer:
    rng = np.random.default_rng(seed)
    replay = ReplayBuffer(OBS, ACT, capacity)
    for _ in range(rows):
        replay.add(rng.normal(size=OBS), rng.uniform(-1, 1, ACT), rng.normal(size=OBS), rng.normal(),
                   rng.random() < 0.1, rng.random() < 0.5, rng.random(), rng.random())
    return replay


def _trained_agent(retraining: bool = False, hidden: int = HIDDEN) -> tuple[Agent, ReplayBuffer]:
    """An agent with optimiser state, a non-default alpha, sigma_max and counters."""
    torch.manual_seed(0)
    spec = AgentSpec("half_cheetah", OBS, ACT, hidden, 0.1, 5, LOW, HIGH)
    agent = Agent(spec, method_config("sac", 0.0, 0.0, batch_size=16))
    replay = _replay()
    rng = np.random.default_rng(1)
    for _ in range(3):
        agent.learner.update(replay.sample(16, rng))
    agent.sigma_max = torch.rand(hidden) + 0.01
    agent.training_steps = 1234
    if retraining:
        agent.begin_retraining(method_config("sero", 3.0, 0.5, batch_size=16, divergence="kl"))
        for _ in range(2):
            agent.learner.update(replay.sample(16, rng))
    return agent, replay


def _load(path: Path, replay: ReplayBuffer | None = None, task: str = "half_cheetah",
          obs: int = OBS, act: int = ACT) -> Agent:
    agent, _ = Agent.load(path, task, obs, act, replay=replay)
    return agent


def _assert_same_state(a: torch.nn.Module, b: torch.nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for name in sa:
        assert torch.equal(sa[name], sb[name]), name


def _assert_same_optimizer(a: torch.optim.Optimizer, b: torch.optim.Optimizer) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa["state"].keys() == sb["state"].keys() and len(sa["state"]) > 0
    for index, state in sa["state"].items():
        assert state.keys() == sb["state"][index].keys()
        for key, value in state.items():
            assert torch.equal(torch.as_tensor(value), torch.as_tensor(sb["state"][index][key])), (index, key)
    assert [g["lr"] for g in sa["param_groups"]] == [g["lr"] for g in sb["param_groups"]]


@pytest.mark.parametrize("retraining", [False, True], ids=["trained", "retraining"])
def test_agent_round_trip(tmp_path: Path, retraining: bool) -> None:
    agent, replay = _trained_agent(retraining)
    path = agent.save(tmp_path / "agent.safetensors", "sero" if retraining else "sac", replay,
                      extra={"run_step": 77})
    restored_replay = ReplayBuffer(OBS, ACT, 100)
    loaded, header = Agent.load(path, "half_cheetah", OBS, ACT, replay=restored_replay)

    assert header.task == "half_cheetah" and header.extra["run_step"] == 77
    assert (header.obs_size, header.action_size, header.hidden_size) == (OBS, ACT, HIDDEN)
    assert loaded.spec == agent.spec
    _assert_same_state(loaded.policy, agent.policy)
    _assert_same_state(loaded.critic, agent.critic)
    _assert_same_state(loaded.learner.target_critic, agent.learner.target_critic)
    assert torch.equal(loaded.sigma_max, agent.sigma_max)
    assert loaded.learner.log_alpha.item() == agent.learner.log_alpha.item() != 0.0
    assert loaded.learner.log_alpha.requires_grad
    _assert_same_optimizer(loaded.learner.optimizer, agent.learner.optimizer)
    assert loaded.learner.updates == agent.learner.updates == (2 if retraining else 3)  # retraining: a new learner
    assert loaded.training_steps == 1234
    assert loaded.learner.config == agent.learner.config
    if retraining:
        _assert_same_state(loaded.policy_org, agent.policy_org)
        assert loaded.learner.policy_org is loaded.policy_org
        assert not any(p.requires_grad for p in loaded.policy_org.parameters())
    else:
        assert loaded.policy_org is None
    for name, array in restored_replay.state_dict().items():
        assert np.array_equal(array, replay.state_dict()[name]), name

    # Acting is identical with a fixed seed, deterministic and stochastic.
    obs = np.random.default_rng(2).normal(size=OBS).astype(np.float32)
    for deterministic in (True, False):
        torch.manual_seed(5)
        a = agent.act(obs, deterministic)
        torch.manual_seed(5)
        b = loaded.act(obs, deterministic)
        assert np.array_equal(a, b)
        assert (a >= np.array(LOW) - 1e-6).all() and (a <= np.array(HIGH) + 1e-6).all()

    # Learning carries on identically: optimiser moments, step counts and alpha all came back.
    batch = replay.sample(16, np.random.default_rng(3))
    torch.manual_seed(9)
    agent.learner.update(batch)
    torch.manual_seed(9)
    loaded.learner.update(batch)
    _assert_same_state(loaded.policy, agent.policy)
    _assert_same_state(loaded.critic, agent.critic)
    _assert_same_state(loaded.learner.target_critic, agent.learner.target_critic)
    assert loaded.learner.log_alpha.item() == agent.learner.log_alpha.item()


@pytest.mark.parametrize("retraining", [False, True], ids=["trained", "retraining"])
def test_an_agent_loaded_to_act_acts_and_measures_as_the_full_one(tmp_path: Path, retraining: bool) -> None:
    agent, replay = _trained_agent(retraining)
    path = agent.save(tmp_path / "agent.safetensors", "sero" if retraining else "sac", replay)
    acting, header = Agent.load(path, "half_cheetah", OBS, ACT, learning=False)
    assert header.updates == agent.learner.updates and acting.training_steps == 1234
    _assert_same_state(acting.policy, agent.policy)
    assert torch.equal(acting.sigma_max, agent.sigma_max)
    assert (acting.policy_org is not None) == retraining
    obs = np.random.default_rng(2).normal(size=OBS).astype(np.float32)
    for deterministic in (True, False):
        torch.manual_seed(5)
        a = agent.act(obs, deterministic)
        torch.manual_seed(5)
        assert np.array_equal(a, acting.act(obs, deterministic))
    # d^u with the same dropout masks: under pi_org once retraining has one, else the policy.
    full = agent.uncertainty_estimator(torch.Generator().manual_seed(4)).state_distance(obs)
    assert acting.uncertainty_estimator(torch.Generator().manual_seed(4)).state_distance(obs) == full
    assert acting.critic is None
    with pytest.raises(RuntimeError, match="act only"):
        acting.learner
    with pytest.raises(ValueError, match="learning=True"):
        Agent.load(path, "half_cheetah", OBS, ACT, replay=ReplayBuffer(OBS, ACT, 100), learning=False)


def test_an_acting_only_checkpoint_loads_to_act_and_to_learn_afresh(tmp_path: Path) -> None:
    """``save_acting`` (a policy beside a remote learner) writes no learning state and says so:
    a load for learning gets a fresh learner, where a full checkpoint short of its critic is refused."""
    agent, _ = _trained_agent(retraining=True)
    config = replace(agent.learner.config, aux_coef=0.5)
    path = agent.save_acting(tmp_path / "acting.safetensors", "sero", updates=77, config=config)
    header, tensors = load_checkpoint(path, "half_cheetah")
    assert header.extra["acting_only"] is True and header.updates == 77
    assert LearnerConfig(**header.learner_config) == config
    assert sorted({name.split(".")[0] for name in tensors}) == ["policy", "policy_org", "sigma_max"]
    for learning in (False, True):
        loaded, _ = Agent.load(path, "half_cheetah", OBS, ACT, learning=learning)
        _assert_same_state(loaded.policy, agent.policy)
        _assert_same_state(loaded.policy_org, agent.policy_org)
        assert torch.equal(loaded.sigma_max, agent.sigma_max) and loaded.training_steps == 1234
    fresh = loaded.learner   # learning=True: a new critic, alpha = 1, no update yet, the saved settings
    assert fresh.updates == 0 and fresh.alpha == pytest.approx(1.0) and fresh.config == config
    assert not fresh.optimizer.state_dict()["state"]
    # Without the mark, the same tensors are a damaged full checkpoint.
    header.extra.pop("acting_only")
    save_checkpoint(tmp_path / "unmarked.safetensors", header, tensors)
    with pytest.raises(CheckpointError, match="'critic' tensors"):
        Agent.load(tmp_path / "unmarked.safetensors", "half_cheetah", OBS, ACT)


def test_policy_only_checkpoint_leaves_the_replay_alone(tmp_path: Path) -> None:
    agent, _ = _trained_agent()
    path = agent.save(tmp_path / "final.safetensors", "sac")
    replay = ReplayBuffer(OBS, ACT, 10)
    loaded = _load(path, replay)
    assert len(replay) == 0
    _assert_same_state(loaded.policy, agent.policy)


def test_the_action_range_is_the_checkpoints_or_minus_one_to_one(tmp_path: Path) -> None:
    low, high = AgentSpec("t", 3, 2).action_bounds()
    assert low.tolist() == [-1.0, -1.0] and high.tolist() == [1.0, 1.0]
    spec = AgentSpec("t", 3, 2, hidden_size=8, action_low=(-0.4, -2.0), action_high=(0.4, 3.0))
    agent = Agent(spec, LearnerConfig(batch_size=4))
    loaded, _ = Agent.load(agent.save(tmp_path / "ranged.safetensors", "sac"), "t", 3, 2)
    low, high = loaded.spec.action_bounds()
    assert low.tolist() == [-0.4, -2.0] and high.tolist() == [0.4, 3.0]


@pytest.mark.parametrize("learning", [True, False])
def test_a_header_action_range_other_than_the_policys_is_refused(tmp_path: Path, learning: bool) -> None:
    spec = AgentSpec("t", 3, 2, hidden_size=8, action_low=(-0.4, -2.0), action_high=(0.4, 3.0))
    agent = Agent(spec, LearnerConfig(batch_size=4))
    agent.sigma_max = torch.ones(8)
    agent.begin_retraining(method_config("sero", 3.0, 0.5, batch_size=4))   # a pi_org too
    path = agent.save(tmp_path / "ranged.safetensors", "sero")
    with safe_open(path, "pt") as stored:
        metadata, tensors = stored.metadata(), {name: stored.get_tensor(name) for name in stored.keys()}
    header = json.loads(metadata["sero"])
    header["extra"]["action_high"] = [0.4, 1.0]   # the policy acts up to 3.0 on its second joint
    save_file(tensors, tmp_path / "edited.safetensors", metadata={**metadata, "sero": json.dumps(header)})
    with pytest.raises(CheckpointError, match=r"policy acts in .*the header's action range"):
        Agent.load(tmp_path / "edited.safetensors", "t", 3, 2, learning=learning)


def test_header_contents(tmp_path: Path) -> None:
    agent, _ = _trained_agent()
    path = agent.save(tmp_path / "a.safetensors", "sac")
    header = read_header(path)
    assert isinstance(header, CheckpointHeader)
    assert (header.task, header.obs_size, header.action_size, header.hidden_size, header.dropout_p,
            header.mc_samples, header.training_steps, header.updates, header.method) == \
        ("half_cheetah", OBS, ACT, HIDDEN, 0.1, 5, 1234, 3, "sac")
    assert {"torch", "numpy", "safetensors"} <= set(header.versions)
    assert header.learner_config["batch_size"] == 16


# -- clear errors ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def saved(tmp_path_factory: pytest.TempPathFactory) -> Path:
    agent, replay = _trained_agent()
    return agent.save(tmp_path_factory.mktemp("ck") / "good.safetensors", "sac", replay)


def test_checkpoint_of_another_task(saved: Path) -> None:
    with pytest.raises(CheckpointError, match="for task 'half_cheetah', not 'hopper'"):
        Agent.load(saved, "hopper", 11, 3)
    with pytest.raises(CheckpointError, match="half_cheetah.*hopper"):
        load_checkpoint(saved, task="hopper")
    with pytest.raises(CheckpointError, match=re.escape(f"{saved}: checkpoint is for task 'half_cheetah', not 'hopper'")):
        read_header(saved, task="hopper")   # the header alone, as `sero demo` checks it
    assert read_header(saved, task="half_cheetah").task == "half_cheetah"


def _truncation_offsets(path: Path) -> list[int]:
    data = path.read_bytes()
    header_end = 8 + int.from_bytes(data[:8], "little")
    return sorted({0, 1, 4, 7, 8, 9, 40, header_end - 1, header_end, header_end + 1, header_end + 100,
                   len(data) // 2, len(data) - 4, len(data) - 1})


def test_truncated_file(saved: Path, tmp_path: Path) -> None:
    data = saved.read_bytes()
    for offset in _truncation_offsets(saved):
        cut = tmp_path / f"cut{offset}.safetensors"
        cut.write_bytes(data[:offset])
        with pytest.raises(CheckpointError, match="truncated|not a safetensors|damaged") as caught:
            Agent.load(cut, "half_cheetah", OBS, ACT)
        assert str(cut) in str(caught.value), offset


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="not found.*nothing.safetensors"):
        Agent.load(tmp_path / "nothing.safetensors", "half_cheetah", OBS, ACT)
    with pytest.raises(CheckpointError, match="is a directory, not a checkpoint file"):
        Agent.load(tmp_path, "half_cheetah", OBS, ACT)


def _non_safetensors_files(tmp_path: Path) -> dict[str, Path]:
    files = {}

    def write(name: str, data: bytes) -> None:
        files[name] = tmp_path / name
        files[name].write_bytes(data)

    write("text", b"this is a text file, not a checkpoint at all\n" * 3)
    write("random", np.random.default_rng(0).bytes(4096))
    write("zeros", bytes(64))
    torch.save({"policy": torch.zeros(3)}, tmp_path / "pickled.pt")
    files["pickled"] = tmp_path / "pickled.pt"
    for name, header in (("json-list", b"[1, 2, 3]"), ("json-number", b"42"), ("not-json", b"{{{{{"),
                         ("entry-not-a-table", b'{"x": 5}'), ("metadata-not-a-table", b'{"__metadata__": 7}'),
                         ("not-utf8", b'\xff\xfe{}'),
                         ("bad-offsets", b'{"x": {"dtype": "F32", "shape": [1], "data_offsets": [0]}}')):
        write(name, len(header).to_bytes(8, "little") + header)
    save_file({"x": torch.zeros(2)}, tmp_path / "plain.safetensors")   # valid safetensors, no sero header
    files["plain"] = tmp_path / "plain.safetensors"
    save_file({"x": torch.zeros(2)}, tmp_path / "bad-header.safetensors", metadata={"sero": "{not json"})
    files["bad-header"] = tmp_path / "bad-header.safetensors"
    save_file({"x": torch.zeros(2)}, tmp_path / "foreign-header.safetensors",
              metadata={"sero": json.dumps({"task": "half_cheetah", "colour": "blue"})})
    files["foreign-header"] = tmp_path / "foreign-header.safetensors"
    return files


NON_SAFETENSORS = ("text", "random", "zeros", "pickled", "json-list", "json-number", "not-json",
                   "entry-not-a-table", "metadata-not-a-table", "not-utf8", "bad-offsets", "plain", "bad-header",
                   "foreign-header")
# json-list ... bad-offsets: a length-prefixed JSON header of the wrong types (once an
# AttributeError/TypeError escaped from the table check instead of a CheckpointError; fixed in 2c6a549).


@pytest.mark.parametrize("kind", NON_SAFETENSORS)
def test_non_safetensors_files(tmp_path: Path, kind: str) -> None:
    files = _non_safetensors_files(tmp_path)
    assert set(files) == set(NON_SAFETENSORS)
    with pytest.raises(CheckpointError) as caught:
        Agent.load(files[kind], "half_cheetah", OBS, ACT)
    assert str(files[kind]) in str(caught.value)


def test_newer_format_version_is_named(tmp_path: Path, saved: Path) -> None:
    header, tensors = load_checkpoint(saved)
    header.format_version = 99
    save_checkpoint(tmp_path / "v99.safetensors", header, tensors)
    with pytest.raises(CheckpointError, match="format 99"):
        Agent.load(tmp_path / "v99.safetensors", "half_cheetah", OBS, ACT)


@pytest.mark.parametrize("field, value, said", [
    ("extra", [], "header field extra is [], not dict"),
    ("hidden_size", "32", "header field hidden_size is '32', not int"),
    ("obs_size", True, "header field obs_size is True, not int"),
    ("mc_samples", 1, "header field mc_samples is 1, below 2"),
    ("dropout_p", 1.5, "header field dropout_p is 1.5, not in"),
    ("updates", -3, "header field updates is -3, below 0"),
])
def test_a_header_field_of_the_wrong_type_or_range_is_refused_naming_it(tmp_path: Path, saved: Path, field: str,
                                                                        value, said: str) -> None:
    """A hand-edited or foreign header: one named error, not a traceback from deep inside."""
    header, tensors = load_checkpoint(saved)
    setattr(header, field, value)
    save_checkpoint(tmp_path / "edited.safetensors", header, tensors)
    with pytest.raises(CheckpointError, match=re.escape(said)):
        read_header(tmp_path / "edited.safetensors")


def test_a_checkpoint_is_readable_as_any_file_the_user_writes(tmp_path: Path, saved: Path) -> None:
    """mkstemp creates 0600: a shipped or shared checkpoint would be unreadable to others."""
    header, tensors = load_checkpoint(saved)
    path = save_checkpoint(tmp_path / "shared.safetensors", header, tensors)
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask


def test_wrong_sizes_are_named(saved: Path) -> None:
    with pytest.raises(CheckpointError, match="obs_size 17.*needs 18"):
        Agent.load(saved, "half_cheetah", OBS + 1, ACT)
    with pytest.raises(CheckpointError, match="action_size 6.*needs 4"):
        Agent.load(saved, "half_cheetah", OBS, 4)


def test_tensors_that_do_not_fit_the_header(tmp_path: Path, saved: Path) -> None:
    header, _ = load_checkpoint(saved)                 # says hidden 32
    other, _ = _trained_agent(hidden=16)
    save_checkpoint(tmp_path / "mixed.safetensors", header, other.state_tensors())
    with pytest.raises(CheckpointError, match="has shape"):
        Agent.load(tmp_path / "mixed.safetensors", "half_cheetah", OBS, ACT)
    _, tensors = load_checkpoint(saved)
    del tensors["critic." + next(n for n in other.critic.state_dict())]
    save_checkpoint(tmp_path / "missing.safetensors", header, tensors)
    with pytest.raises(CheckpointError, match="'critic' tensors do not match.*missing"):
        Agent.load(tmp_path / "missing.safetensors", "half_cheetah", OBS, ACT)
    _, tensors = load_checkpoint(saved)
    tensors["sigma_max"] = torch.ones(HIDDEN + 1)
    save_checkpoint(tmp_path / "sigma.safetensors", header, tensors)
    with pytest.raises(CheckpointError, match="sigma_max has shape"):
        Agent.load(tmp_path / "sigma.safetensors", "half_cheetah", OBS, ACT)


def _damage(tensors: dict[str, torch.Tensor], kind: str) -> None:
    if kind == "no-log-alpha":
        del tensors["log_alpha"]
    elif kind == "no-replay-column":
        del tensors["replay.next_uncertainty"]
    elif kind == "replay-width":
        tensors["replay.obs"] = torch.zeros(len(tensors["replay.obs"]), OBS + 1)
    elif kind == "optimizer-moment-shape":
        name = next(n for n in tensors if n.startswith("optimizer.") and n.endswith(".exp_avg"))
        tensors[name] = torch.zeros(3)
    elif kind == "optimizer-moment-missing":
        del tensors[next(n for n in tensors if n.startswith("optimizer.") and n.endswith(".exp_avg_sq"))]


# Each of these once loaded with a bare KeyError/ValueError, or (a moment of the wrong shape)
# silently, after which the fused Adam step wrote non-finite weights.
@pytest.mark.parametrize("kind", ["no-log-alpha", "no-replay-column", "replay-width",
                                  "optimizer-moment-shape", "optimizer-moment-missing"])
def test_damaged_tensor_table_is_a_checkpoint_error(tmp_path: Path, saved: Path, kind: str) -> None:
    header, tensors = load_checkpoint(saved)
    _damage(tensors, kind)
    save_checkpoint(tmp_path / "damaged.safetensors", header, tensors)
    with pytest.raises(CheckpointError):
        Agent.load(tmp_path / "damaged.safetensors", "half_cheetah", OBS, ACT, replay=ReplayBuffer(OBS, ACT, 100))


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_a_non_finite_weight_is_refused_naming_its_tensor(tmp_path: Path, saved: Path, value: float) -> None:
    # Loaded, it made every command NaN, which a real effort controller need not refuse.
    header, tensors = load_checkpoint(saved)
    name = next(n for n in tensors if n.startswith("policy.") and n.endswith("weight"))
    tensors[name][0, 0] = value
    save_checkpoint(tmp_path / "diverged.safetensors", header, tensors)
    with pytest.raises(CheckpointError, match=f"tensor '{name}' holds 1 non-finite values"):
        Agent.load(tmp_path / "diverged.safetensors", "half_cheetah", OBS, ACT)


def test_a_diverged_learning_state_loads_to_act_only(tmp_path: Path, saved: Path) -> None:
    header, tensors = load_checkpoint(saved)
    moment = next(n for n in tensors if n.startswith("optimizer.") and n.endswith(".exp_avg_sq"))
    tensors[moment].view(-1)[:3] = float("inf")   # Adam's second moment overflowed
    save_checkpoint(tmp_path / "diverged.safetensors", header, tensors)
    with pytest.raises(CheckpointError, match=f"tensor '{moment}' holds 3 non-finite values.*learner had diverged"):
        Agent.load(tmp_path / "diverged.safetensors", "half_cheetah", OBS, ACT)
    agent, _ = Agent.load(tmp_path / "diverged.safetensors", "half_cheetah", OBS, ACT, learning=False)
    assert np.isfinite(agent.act(torch.zeros(OBS), deterministic=True)).all()


def test_a_non_finite_replay_row_in_a_file_is_refused(tmp_path: Path, saved: Path) -> None:
    header, tensors = load_checkpoint(saved)
    tensors["replay.task_reward"][0] = float("nan")
    save_checkpoint(tmp_path / "bad-replay.safetensors", header, tensors)
    with pytest.raises(CheckpointError, match="replay buffer does not fit.*task_reward holds non-finite values"):
        Agent.load(tmp_path / "bad-replay.safetensors", "half_cheetah", OBS, ACT, replay=ReplayBuffer(OBS, ACT, 100))


def test_loading_never_unpickles(saved: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args, **kwargs):
        raise AssertionError("a checkpoint load tried to unpickle")

    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "Unpickler", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    replay = ReplayBuffer(OBS, ACT, 100)
    agent = _load(saved, replay)
    assert len(replay) == 40 and agent.sigma_max is not None
    # The file itself is safetensors: an 8-byte length, then a JSON table.
    data = saved.read_bytes()
    table = json.loads(data[8:8 + int.from_bytes(data[:8], "little")])
    assert "sero" in table["__metadata__"]


# -- atomic writes ------------------------------------------------------------------------------

def _failing(monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    def fail(*args, **kwargs):
        raise OSError(f"simulated failure in os.{name}")

    monkeypatch.setattr(os, name, fail)


@pytest.mark.parametrize("failing", ["replace", "fsync"])
def test_failed_save_keeps_the_old_file_and_no_temp_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                          failing: str) -> None:
    agent, replay = _trained_agent()
    path = agent.save(tmp_path / "agent.safetensors", "sac")
    original = path.read_bytes()
    agent.training_steps = 999_999
    agent.learner.update(replay.sample(16, np.random.default_rng(0)))
    with monkeypatch.context() as patch:
        _failing(patch, failing)
        with pytest.raises(OSError, match="simulated failure"):
            agent.save(path, "sac", replay)
    assert path.read_bytes() == original
    assert sorted(p.name for p in tmp_path.iterdir()) == ["agent.safetensors"]
    assert _load(path).training_steps == 1234
    agent.save(path, "sac")   # and a later save goes through
    assert _load(path).training_steps == 999_999
    assert sorted(p.name for p in tmp_path.iterdir()) == ["agent.safetensors"]


def test_save_into_a_new_directory(tmp_path: Path) -> None:
    agent, _ = _trained_agent()
    path = agent.save(tmp_path / "a" / "b" / "agent.safetensors", "sac")
    assert path.is_file() and _load(path).training_steps == 1234


def test_a_file_in_a_folder_that_takes_no_new_entry_is_unwritable(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """A save is a temporary file beside the file, renamed over it: a writable file in a
    read-only folder cannot be saved. (os.access is simulated: root, as the test machine
    runs, may write anywhere.)"""
    folder = tmp_path / "saves"
    folder.mkdir()
    path = folder / "learner.safetensors"
    path.write_bytes(b"")
    assert unwritable(path) is None
    access = os.access
    monkeypatch.setattr(os, "access", lambda where, mode: Path(where) != folder and access(where, mode))
    assert unwritable(path) == f"{folder} is not writable"
    assert unwritable(folder / "new.safetensors") == f"{folder} is not writable"
