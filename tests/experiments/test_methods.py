"""Methods as registry rows (issue 21): the registry, the hooked learners, EMAC's memory and runs."""

from __future__ import annotations

import ast
import dataclasses
import json
from pathlib import Path
from typing import ClassVar

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from necsa.adapters.record import EpisodeRecord
from necsa.cli import build_parser, main
from necsa.experiments import registry
from necsa.experiments.config import TrainConfig, config_from_record
from necsa.experiments.methods.base import Method
from necsa.experiments.methods.emac import EMAC_TASKS, emac_buffer_class, memory_returns
from necsa.experiments.settings import Settings
from necsa.experiments.train import train
from tests.experiments.test_train import SMALL, kill_after_first_checkpoint, read_csv, recorded, same_policy, tb_scalars

SRC = Path(__file__).resolve().parents[2] / "src" / "necsa"


# ----------------------------------------------------------------------------------------- the registry
def test_every_registry_row_loads_and_declares_its_settings():
    from necsa.experiments.config import OWN
    from necsa.experiments.settings import Settings, field_help

    for entry in (*registry.BACKBONES.values(), *registry.METHODS.values()):
        cls = registry.settings_class(entry)
        assert issubclass(cls, Settings) and dataclasses.is_dataclass(cls)
        assert not set(cls.names()) & OWN  # a run's own setting is nobody's
        helps = field_help(cls)
        assert all(helps.get(name) for name in cls.names()), f"{cls.__name__}: a setting without help"
    for entry in registry.BACKBONES.values():
        cls = registry.load(entry.target)
        assert all(callable(getattr(cls, name, None)) for name in ("train", "evaluate", "save", "restore"))
    for entry in registry.METHODS.values():
        assert issubclass(registry.load(entry.target), Method)
        assert set(entry.algos) <= set(registry.BACKBONES) and entry.default_algo in entry.algos
        for algo in entry.algos:  # a name is one owner's on every pair: flat flags route without doubt
            both = set(registry.setting_names(entry)) & set(registry.setting_names(registry.backbone(algo)))
            assert not both, (entry.name, algo, both)


def test_literal_choices_are_the_cores():
    """The settings' Literal choices (the CLI's) are the values the core and the task table accept."""
    from necsa.core.necsa import BASELINES, FORMS, PROJECTION_RULES
    from necsa.experiments.backbones.drqv2_tasks import DRQV2_SCHEDULES, DrQv2Settings
    from necsa.experiments.methods.necsa import NecsaSettings
    from necsa.experiments.settings import choices, field_kinds

    kinds = field_kinds(NecsaSettings)
    for name, values in (("baseline", BASELINES), ("form", FORMS), ("projection_rule", PROJECTION_RULES)):
        assert set(choices(kinds[name])) == set(values)
    assert set(choices(field_kinds(DrQv2Settings)["schedule"])) == set(DRQV2_SCHEDULES)


def test_labels_name_the_method_and_the_backbone():
    assert registry.display_name("necsa", "td3") == "NECSA-TD3"
    assert registry.display_name("emac", "ddpg") == "EMAC-DDPG"
    assert registry.display_name("emac", "td3") == "EMAC-TD3 (port)"
    assert registry.display_name("none", "rainbow") == "Rainbow"
    with pytest.raises(ValueError, match="--method must be one of none, necsa, emac, gem"):
        registry.display_name("gem2", "td3")


def test_every_setting_has_a_train_flag():
    train_parser = build_parser()._subparsers._group_actions[0].choices["train"]
    dests = {a.dest for a in train_parser._actions}
    from necsa.experiments.config import known_settings

    missing = known_settings() - dests  # the run's own settings and every method's and backbone's
    assert not missing, f"settings with no necsa train flag: {missing}"
    args = train_parser.parse_args(["--gamma", "0.9", "--tau", "0.01", "--exploration-noise", "0.2", "--backoff"])
    assert (args.gamma, args.tau, args.exploration_noise, args.backoff) == (0.9, 0.01, 0.2, True)


def _imports(path: Path) -> set[str]:
    """Every necsa module a file imports, at any depth (type-only and in-function imports included)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("necsa"):
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("necsa"))
    return out


def test_the_package_has_no_import_circles():
    modules = {}
    for p in SRC.rglob("*.py"):
        name = ".".join(("necsa", *p.relative_to(SRC).with_suffix("").parts))
        modules[name.removesuffix(".__init__")] = p
    graph = {m: {i for i in _imports(p) if i in modules and i != m} for m, p in modules.items()}
    graph = {m: {i for i in deps if not m.startswith(i + ".") and i != "necsa"} for m, deps in graph.items()}
    state: dict[str, int] = {}

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for d in graph[m]:
            assert state.get(d) != 1, "import circle: " + " -> ".join([*path[path.index(d) :], d])
            if d not in state:
                visit(d, [*path, d])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [m])


# ----------------------------------------------------------------------------------------- settings
def test_records_written_before_methods_read_as_methods():
    assert config_from_record({"env": "Hopper-v5", "necsa": False}).method == "none"
    assert config_from_record({"env": "Hopper-v5", "necsa": True}).method == "necsa"
    with pytest.raises(ValueError, match="contradicts"):
        config_from_record({"env": "Hopper-v5", "necsa": False, "method": "emac"})
    with pytest.raises(ValueError, match="unknown settings grdi"):
        config_from_record({"env": "Hopper-v5", "grdi": 3})


def test_emac_resolves_to_the_authors_settings():
    c = TrainConfig.make(env="Walker2d-v5", method="emac")
    b, m = c.backbone_settings, c.method_settings
    assert (c.algo, b.learning_rate, b.batch_size, b.learning_starts) == ("ddpg", 1e-3, 256, 3000)
    assert (m.emac_alpha, m.emac_k, m.emac_beta) == EMAC_TASKS["Walker2d"][:3]
    port = TrainConfig.make(env="Swimmer-v5", method="emac", algo="td3").flat()
    assert (port["learning_rate"], port["emac_k"], port["learning_starts"]) == (3e-4, 1, 1000)  # TD3's lr, EMAC's k
    other = TrainConfig.make(env="Ant-v5", method="emac", emac_alpha=0.3).flat()
    assert (other["emac_alpha"], other["emac_beta"]) == (0.3, 0.0)  # a given value is kept; unknown task: defaults


@pytest.mark.parametrize(
    "settings, message",
    [
        (dict(method="necsa", emac_alpha=0.1), "--emac-alpha is read by --method emac, not by this run"),
        (dict(method="emac", grid=7), "--grid is read by --method necsa, --method necsa-critic, not by this run"),
        (dict(method="none", algo="ddpg", target_update=100), "--target-update is read by --algo dqn, --algo rainbow"),
        (dict(method="emac", algo="dqn"), "--method emac runs on ddpg or td3"),
        (dict(method="gem2"), "--method must be one of"),
    ],
)
def test_a_setting_of_another_method_is_refused(settings, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig.make(env="Hopper-v5", **settings)


def test_no_necsa_and_another_method_are_refused_together(tmp_path, capsys):
    argv = ["train", "--env", "Hopper-v5", "--no-necsa", "--method", "emac", "--out", str(tmp_path / "r")]
    assert main(argv) == 2
    assert "--no-necsa is --method none" in capsys.readouterr().err and not (tmp_path / "r").exists()


def test_sweep_crosses_methods_and_their_own_settings(tmp_path):
    from necsa.experiments.sweep import expand

    configs = expand(tmp_path, ["Hopper-v5"], methods=["emac", "none"], seeds=[0], grid={"emac_alpha": [0.05, 0.1]})
    names = sorted(Path(c.out).name for c in configs)
    assert names == [
        "Hopper-v5-ddpg-0",  # the plain backbone on EMAC's; its runs do not cross EMAC's settings
        "Hopper-v5-emac-ddpg-emac_alpha=0.05-0",
        "Hopper-v5-emac-ddpg-emac_alpha=0.1-0",
    ]
    assert main(["sweep", "--env", "Hopper-v5", "--method", "necsa", "--necsa", "on", "--out", str(tmp_path)]) == 2


# ----------------------------------------------------------------------------------------- the hooked learners
@pytest.mark.parametrize("algo", ["td3", "ddpg"])
def test_hooked_learners_equal_sb3_step_for_step(algo):
    """With no method hooking them, HookedTD3/HookedDDPG train exactly as SB3's TD3/DDPG (a change in SB3's
    update would show here)."""
    import torch
    from stable_baselines3 import DDPG, TD3

    from necsa.experiments.backbones.learners import HookedDDPG, HookedTD3

    torch.set_num_threads(1)
    ours, theirs = (HookedTD3, TD3) if algo == "td3" else (HookedDDPG, DDPG)
    params = []
    for cls in (ours, theirs):
        env = gym.make("InvertedPendulum-v5")
        kw = dict(learning_starts=100, batch_size=32, policy_kwargs=dict(net_arch=[16, 16]), seed=3, verbose=0)
        model = cls("MlpPolicy", env, **kw)
        model.learn(400)
        params.append({k: v.clone() for k, v in model.policy.state_dict().items()})
        env.close()
    assert params[0].keys() == params[1].keys()
    assert all(torch.equal(params[0][k], params[1][k]) for k in params[0])


# ----------------------------------------------------------------------------------------- EMAC's memory
@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-100, 100, allow_nan=False), min_size=1, max_size=40),
    st.integers(1, 12),
    st.floats(0.5, 1.0),
)
def test_memory_returns_equal_the_plain_sum(rewards, horizon, gamma):
    got = memory_returns(rewards, gamma, horizon)
    n = len(rewards)
    want = [sum(gamma**j * rewards[i + j] for j in range(min(n - i, horizon))) for i in range(n)]
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


def _buffer(beta=0.0, size=1000, obs_dim=3, act_dim=2, seed=0):
    obs_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float64)
    act_space = gym.spaces.Box(-1, 1, (act_dim,), np.float32)
    w = np.random.default_rng(seed).standard_normal((obs_dim + act_dim, 4))
    return emac_buffer_class()(size, obs_space, act_space, "cpu", projection=w, beta=beta, prioritize_after=10), w


def _fill(buf, lengths, rng, last_timeout=False):
    for length in lengths:
        for t in range(length):
            done = t == length - 1
            buf.add(rng.normal(size=(1, buf.obs_shape[0])), rng.normal(size=(1, buf.obs_shape[0])),
                    rng.uniform(-1, 1, (1, buf.action_dim)), np.array([rng.normal()]), np.array([done]),
                    [{"TimeLimit.truncated": bool(done and last_timeout)}])  # fmt: skip


def test_buffer_writes_whole_episodes_with_their_keys_and_returns():
    buf, w = _buffer()
    rng = np.random.default_rng(1)
    _fill(buf, [5], rng)
    for _ in range(3):  # an open episode is kept aside
        buf.add(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 2)), np.array([1.0]), np.array([False]), [{}])
    assert buf.size == 5
    x = np.concatenate([buf.observations[:5, 0].astype(np.float64), buf.actions[:5, 0].astype(np.float64)], axis=1)
    np.testing.assert_allclose(buf.keys[:5], x @ w, rtol=1e-6)
    np.testing.assert_allclose(buf.returns[:5], memory_returns(buf.rewards[:5, 0]), rtol=1e-6)
    _fill(buf, [1], rng, last_timeout=True)  # closes the open episode: 3 + 1 steps
    assert buf.size == 9 and buf.timeouts[8, 0] == 1 and buf.dones[8, 0] == 1
    assert buf.returns[5] == pytest.approx(1 + 0.99 + 0.99**2 + 0.99**3 * float(buf.rewards[8, 0]))


def test_knn_lookup_equals_brute_force():
    buf, _ = _buffer()
    rng = np.random.default_rng(2)
    _fill(buf, [40, 25, 60], rng)
    inds = rng.integers(0, buf.size, 64)
    for k in (1, 2, 5):
        got = buf.memory_values(k, inds)
        d = np.linalg.norm(buf.keys[inds, None, :] - buf.keys[None, : buf.size, :], axis=2)
        near = np.argsort(d, axis=1)[:, :k]
        dk = np.take_along_axis(d, near, axis=1)
        w = np.exp(-dk) / np.exp(-dk).sum(axis=1, keepdims=True)
        np.testing.assert_allclose(got, (w * buf.returns[near]).sum(axis=1), rtol=1e-10)
    np.testing.assert_allclose(buf.memory_values(1, inds), buf.returns[inds])  # its own entry is nearest


def _draw(buf) -> np.ndarray:
    buf.sample(256)
    return buf.last_batch


def test_prioritised_sampling_follows_the_returns_once_the_learner_has_started():
    buf, _ = _buffer(beta=0.5)
    rng = np.random.default_rng(3)
    _fill(buf, [30, 30], rng)
    g = buf.returns[: buf.size]
    p = (g + abs(g.min())) ** 0.5 if g.min() < 0 else g**0.5
    np.testing.assert_allclose(np.diff(buf._cdf, prepend=0.0), p / p.sum(), rtol=1e-9)
    lowest = int(np.argmin(g))  # the shifted formula gives it probability 0
    buf.updates = lambda: 9  # before the switch: uniform (the lowest entry is drawn)
    assert lowest in np.concatenate([_draw(buf) for _ in range(20)])
    buf.updates = lambda: 10
    drawn = np.concatenate([_draw(buf) for _ in range(20)])
    assert lowest not in drawn
    top = np.argsort(-p)[:10]
    assert np.isin(drawn, top).mean() > np.isin(np.arange(buf.size), top).mean()


# ----------------------------------------------------------------------------------------- EMAC runs
EMAC_SMALL = dict(SMALL, method="emac", steps=2000, learning_starts=300, checkpoint_every=500)


def test_emac_run_fills_its_memory_and_resumes_identically(tmp_path):
    whole = train(TrainConfig.make(**EMAC_SMALL, out=str(tmp_path / "whole")))
    cfg = recorded(whole)
    assert (cfg["method"], cfg["algo"], cfg["emac_beta"], cfg["learning_rate"]) == ("emac", "ddpg", 0.5, 1e-3)
    # the loss's two terms are logged beside it, and add up to it with the task's alpha
    logged = tb_scalars(whole / "tb" / "sb3_1")
    td, mem, loss = logged["train/emac_td_loss"], logged["train/emac_memory_loss"], logged["train/critic_loss"]
    assert len(loss) > 5 and len(td) == len(mem) == len(loss) == len(logged["train/q_values"])
    np.testing.assert_allclose(loss, (1 - cfg["emac_alpha"]) * td + cfg["emac_alpha"] * mem, rtol=1e-5)
    assert np.all(mem > 0) and np.all(np.isfinite(logged["train/emac_q_mem"]))
    eps = read_csv(whole / "episodes.csv")
    summary = json.loads((whole / "summary.json").read_text())
    finished = sum(int(r["length"]) for r in eps)
    assert summary["memory"] == finished and 0 < 2000 - finished < 1000  # whole episodes only
    assert "patterns" not in summary  # EMAC has no patterns: its summary does not claim 0 of them

    killed = tmp_path / "killed"
    argv = ["train", "--env", "InvertedPendulum-v5", "--method", "emac", "--steps", "2000", "--learning-starts",
            "300", "--checkpoint-every", "500", "--eval-every", "400", "--eval-episodes", "2", "--hidden-sizes",
            "32", "32", "--batch-size", "64", "--quiet", "--out", str(killed)]  # fmt: skip
    kill_after_first_checkpoint(argv, killed, checkpoints=2)  # past 1000 steps: prioritised sampling is on
    assert main(["train", "--resume", str(killed), "--quiet"]) == 0
    assert same_policy(whole / "policy.pt", killed / "policy.pt")
    assert (whole / "eval.csv").read_text() == (killed / "eval.csv").read_text()


def test_timeout_terminal_stores_truncations_as_terminal(tmp_path):
    from necsa.experiments.backbones.sb3 import SB3Backbone

    for flag in (False, True):
        config = TrainConfig.make(**dict(EMAC_SMALL, timeout_terminal=flag), out=str(tmp_path))
        method = registry.load(registry.method("emac").target)(config, gym.make("InvertedPendulum-v5"))
        backbone = SB3Backbone(config, method, tmp_path)
        assert backbone.model.replay_buffer.handle_timeout_termination is not flag


# ----------------------------------------------------------------------------------------- GEM
def _targets_by_loops(r, d, v1, v2, gamma, horizon):
    """Their twin back-propagation written out step by step (the reference for episode_targets)."""
    T = len(r)
    out_a, out_b = [], []
    for t in range(T):
        cols1, cols2 = [], []
        for n in range(1, min(T - t, horizon) + 1):
            part = sum(gamma**m * r[t + m] for m in range(n))
            cols1.append(part + gamma**n * (1 - d[t + n - 1]) * v1[t + n - 1])
            cols2.append(part + gamma**n * (1 - d[t + n - 1]) * v2[t + n - 1])
        if T - t < horizon:
            mc = sum(gamma**m * r[t + m] for m in range(T - t))
            cols1.append(mc)
            cols2.append(mc)
        h1, h2 = int(np.argmax(cols1)), int(np.argmax(cols2))
        out_a.append(max(cols2[h1], cols1[0]))
        out_b.append(max(cols1[h2], cols2[0]))
    return np.array(out_a), np.array(out_b)


@settings(max_examples=80, deadline=None)
@given(st.integers(1, 14), st.integers(1, 16), st.floats(0.5, 1.0), st.integers(0, 2**31))
def test_gem_targets_equal_their_loops(T, horizon, gamma, seed):
    from necsa.experiments.methods.gem import episode_targets

    rng = np.random.default_rng(seed)
    r, v1, v2 = rng.normal(size=T), rng.normal(size=T) * 3, rng.normal(size=T) * 3
    d = np.zeros(T)
    d[-1] = rng.integers(0, 2)  # the last step terminal, or the episode cut by the time limit
    got = episode_targets(r, d, v1, v2, gamma, horizon)
    want = _targets_by_loops(r, d, v1, v2, gamma, horizon)
    np.testing.assert_allclose(got[0], want[0], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(got[1], want[1], rtol=1e-9, atol=1e-9)


def test_gem_losses_are_asymmetric_and_paired_as_set():
    import torch

    from necsa.experiments.methods.gem import asymmetric_loss, gem_critic_loss

    u = torch.tensor([1.0, -1.0, 2.0])
    assert asymmetric_loss(u).tolist() == [0.5, 2.0, 2.0]  # 0.5 u^2 below the target, 2 u^2 above
    g = torch.Generator().manual_seed(0)
    q, y = torch.randn(4, 5, 1, generator=g), torch.randn(5, 2, generator=g)
    a, b = y[:, :1], y[:, 1:]
    broadcast = sum(0.5 * asymmetric_loss(a - q[k]).mean() + 0.5 * asymmetric_loss(b - q[k]).mean() for k in range(4))
    paired = sum(asymmetric_loss((a if k < 2 else b) - q[k]).mean() for k in range(4))
    assert float(gem_critic_loss(q, y, "broadcast")) == pytest.approx(float(broadcast) / 4)
    assert float(gem_critic_loss(q, y, "paired")) == pytest.approx(float(paired) / 4)


def test_gem_buffer_refreshes_whole_episodes_and_drops_overwritten_ones():
    from necsa.experiments.methods.gem import episode_targets, gem_buffer_class

    obs_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
    act_space = gym.spaces.Box(-1, 1, (2,), np.float32)
    buf = gem_buffer_class()(50, obs_space, act_space, "cpu", gamma=0.9)
    rng = np.random.default_rng(0)
    _fill(buf, [20, 20], rng, last_timeout=True)
    assert buf.episodes == [(0, 20), (20, 20)]
    buf.refresh(lambda s: (s[:, 0].astype(np.float64), s[:, 1].astype(np.float64)))
    nxt = buf.next_observations[20:40, 0].astype(np.float64)
    want = episode_targets(buf.rewards[20:40, 0], np.zeros(20), nxt[:, 0], nxt[:, 1], 0.9)  # cut: truly_done 0
    np.testing.assert_allclose(buf.values[20:40, 0], want[0], rtol=1e-6)
    np.testing.assert_allclose(buf.values[20:40, 1], want[1], rtol=1e-6)
    _fill(buf, [20], rng)  # wraps onto the first episode's slots 0-9
    assert buf.episodes == [(20, 20), (40, 20)]


def test_gem_networks_are_theirs():
    from necsa.experiments.methods.gem import gem_learner_class

    learner, policy = gem_learner_class()
    env = gym.make("Hopper-v5")
    model = learner(policy, env, policy_kwargs=dict(net_arch=[400, 300], n_critics=4), learning_starts=0, verbose=0)
    critics = model.critic.q_networks
    assert len(critics) == 4 and all(c is getattr(model.critic, f"qf{i}") for i, c in enumerate(critics))
    c = critics[0]
    assert (c.l1.in_features, c.ln1.normalized_shape, c.l2.out_features) == (11 + 3, (400 + 3,), 300)
    layers = [type(m).__name__ for m in model.actor.mu]
    assert layers == ["Linear", "LayerNorm", "ReLU", "Linear", "LayerNorm", "ReLU", "Linear", "Tanh"]
    assert {id(p) for p in model.critic.optimizer.param_groups[0]["params"]} == {
        id(p) for p in model.critic.parameters()
    }


def test_gem_refresh_in_cache_sized_blocks_gives_the_one_pass_values(monkeypatch):
    """The refresh's forward passes run in blocks of FORWARD_BLOCK states (for the cache), the noise
    drawn per REFRESH_CHUNK as before: the state values equal one pass over each chunk."""
    import torch

    import necsa.experiments.methods.gem as gem

    learner, policy = gem.gem_learner_class()
    model = learner(policy, gym.make("Hopper-v5"), policy_kwargs=dict(net_arch=[64, 48], n_critics=4),
                    learning_starts=0, verbose=0, seed=0)  # fmt: skip
    obs = np.random.default_rng(0).normal(size=(5000, 11)).astype(np.float32)
    monkeypatch.setattr(gem, "REFRESH_CHUNK", 3000)  # two chunks, the second cut short
    got = []
    for block in (gem.FORWARD_BLOCK, 10**9, 333):
        monkeypatch.setattr(gem, "FORWARD_BLOCK", block)
        torch.manual_seed(1)
        got.append(model._state_values(obs))
    for v1, v2 in got[1:]:
        np.testing.assert_allclose(v1, got[0][0], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(v2, got[0][1], rtol=1e-6, atol=1e-6)
    assert got[0][0].shape == (5000,) and not np.array_equal(got[0][0], got[0][1])


GEM_SMALL = dict(SMALL, method="gem", steps=1500, learning_starts=500, hidden_sizes=(32, 32), checkpoint_every=500)


def test_gem_run_resumes_identically(tmp_path):
    whole = train(TrainConfig.make(**GEM_SMALL, out=str(tmp_path / "whole")))
    cfg = recorded(whole)
    assert (cfg["train_freq"], cfg["gradient_steps"], cfg["batch_size"], cfg["gem_pairing"]) == (
        100,
        200,
        64,
        "broadcast",
    )
    logged = tb_scalars(whole / "tb" / "sb3_1")  # the critics and the memory targets they are trained on
    assert len(logged["train/q_values"]) == len(logged["train/gem_target"]) == len(logged["train/critic_loss"]) > 0
    killed = tmp_path / "killed"
    argv = ["train", "--env", "InvertedPendulum-v5", "--method", "gem", "--steps", "1500", "--learning-starts", "500",
            "--checkpoint-every", "500", "--eval-every", "400", "--eval-episodes", "2", "--hidden-sizes", "32", "32",
            "--batch-size", "64", "--quiet", "--out", str(killed)]  # fmt: skip
    kill_after_first_checkpoint(argv, killed, checkpoints=2)  # past learning_starts: refreshes and updates done
    assert main(["train", "--resume", str(killed), "--quiet"]) == 0
    assert same_policy(whole / "policy.pt", killed / "policy.pt")
    assert (whole / "eval.csv").read_text() == (killed / "eval.csv").read_text()


# ----------------------------------------------------------------------------------------- a method from outside
@dataclasses.dataclass
class HalvedSettings(Settings):
    """The settings of the method below: its flag, help, default and check are these lines."""

    halved_factor: float = 0.5
    """what the env's reward is multiplied by"""

    def check(self, config):
        if not 0 <= self.halved_factor <= 1:
            raise ValueError(f"--halved-factor must be in [0, 1], got {self.halved_factor}")


class HalvedRewards(Method):
    """A method written against the interface only (its class, its settings and one registry row):
    the pixel backbones train on half the env's reward, and say so in episodes.csv."""

    name = "halved"
    logs_episodes = False
    step_features = True
    calls: ClassVar[dict] = {}

    def tianshou_buffer(self, size, trunk, obs_shape, **kwargs):
        HalvedRewards.calls["tianshou_buffer"] = (size, obs_shape, sorted(kwargs))
        return super().tianshou_buffer(size, trunk, obs_shape, **kwargs)

    def revise_episode(self, features, rewards):
        HalvedRewards.calls.setdefault("revise_episode", []).append((features.shape, float(rewards.sum())))
        record = EpisodeRecord.plain(float(rewards.sum()), len(rewards))
        f = self.config.method_settings.halved_factor
        return rewards * f, dataclasses.replace(record, revised_return=float(rewards.sum()) * f)


@pytest.fixture
def halved(monkeypatch):
    row = registry.MethodEntry("halved", "HALVED", f"{__name__}:HalvedRewards", ("drqv2", "rainbow"),
                               settings=f"{__name__}:HalvedSettings", default_algo="drqv2")  # fmt: skip
    monkeypatch.setitem(registry.METHODS, "halved", row)
    HalvedRewards.calls.clear()
    return HalvedRewards.calls


def test_a_methods_settings_come_from_its_class_alone(halved):
    """A setting declared in the method's settings class is a flag with its help, a TOML key, a
    nested field of config.json and checked by the class; other methods' runs refuse it by name."""
    from necsa.cli import build_parser

    env = "dm_control/cartpole-balance-v0"
    config = TrainConfig.make(env=env, method="halved", halved_factor=0.25)
    assert config.method_settings.halved_factor == 0.25
    assert config.to_record()["settings"]["halved"] == {"halved_factor": 0.25}
    assert config_from_record(config.to_record()) == config
    train = build_parser()._subparsers._group_actions[0].choices["train"]
    flag = next(a for a in train._actions if a.dest == "halved_factor")
    assert flag.option_strings == ["--halved-factor"] and flag.help == "what the env's reward is multiplied by"
    with pytest.raises(ValueError, match=r"--halved-factor must be in \[0, 1\], got 2"):
        TrainConfig.make(env=env, method="halved", halved_factor=2)
    with pytest.raises(ValueError, match="--halved-factor is read by --method halved, not by this run"):
        TrainConfig.make(env=env, algo="drqv2", method="necsa", halved_factor=0.25)


def test_a_new_method_runs_on_the_pixel_backbones_through_the_interface(tmp_path, monkeypatch, halved):
    """No backbone reads a method's internals: DrQ-v2 hands the method its episodes (the features it
    kept as the agent acted, the raw rewards) and trains on what comes back; Rainbow takes its buffer
    from the method."""
    pytest.importorskip("dm_control")
    from necsa.experiments.backbones.drqv2 import FEATURE_DIM
    from tests.experiments.backbones.test_drqv2 import keep_backbone

    seen = keep_backbone(monkeypatch)
    config = TrainConfig.make(env="dm_control/cartpole-balance-v0", method="halved", steps=2000, learning_starts=2000,
                         eval_every=1000, eval_episodes=1, batch_size=8, quiet=True, device="cpu",
                         out=str(tmp_path / "dmc"))  # fmt: skip
    run = train(config)
    assert [shape for shape, _ in halved["revise_episode"]] == [(500, FEATURE_DIM)] * 2
    buf = seen["backbone"].buffer
    stored = buf.has_next[: buf.size]
    assert np.allclose(buf.reward[: buf.size][stored], 0.5 * buf.raw_reward[: buf.size][stored])
    rows = read_csv(run / "episodes.csv")
    assert [float(r["revised_return"]) for r in rows] == pytest.approx([0.5 * g for _, g in halved["revise_episode"]])
    assert json.loads((run / "config.json").read_text())["method"] == "halved"

    pytest.importorskip("ale_py")
    atari = TrainConfig.make(env="ALE/SpaceInvaders-v5", algo="rainbow", method="halved", steps=200,
                             learning_starts=200, buffer_size=500, eval_every=200, eval_episodes=1, quiet=True,
                        out=str(tmp_path / "atari"))  # fmt: skip
    train(atari)
    assert halved["tianshou_buffer"] == (500, (4, 84, 84), ["alpha", "beta", "ignore_obs_next"])


class ShortRewards(HalvedRewards):
    def revise_episode(self, features, rewards):
        return rewards[:-1], EpisodeRecord.plain(float(rewards.sum()), len(rewards))


def test_a_method_returning_the_wrong_rewards_stops_with_a_clear_error(tmp_path, monkeypatch):
    pytest.importorskip("dm_control")
    row = registry.MethodEntry("short", "SHORT", f"{__name__}:ShortRewards", ("drqv2",), default_algo="drqv2")
    monkeypatch.setitem(registry.METHODS, "short", row)
    config = TrainConfig.make(env="dm_control/cartpole-balance-v0", method="short", steps=1000, learning_starts=1000,
                         eval_every=1000, eval_episodes=1, quiet=True, device="cpu",
                         out=str(tmp_path / "r"))  # fmt: skip
    with pytest.raises(ValueError, match=r"one finite reward per step of the episode \(500\), got \(499,\)"):
        train(config)
