"""NECSA-Rainbow on Atari with Tianshou 2.x, in the same run-directory format as the SB3 runs.

Read top to bottom: the Rainbow network, policy and algorithm (Tianshou's ``RainbowNet``,
``C51Policy``, ``RainbowDQN``: 51 atoms in [-10, 10], noisy nets with std 0.1, dueling, n-step 3,
target update every 500 gradient steps) -> the prioritized buffer (alpha 0.5, beta 0.4 -> 1 over
the run), with NECSA's episode revision when NECSA is on -> the loop: collect ``train_freq`` steps,
one gradient step of batch 32, log finished lives, evaluate every ``eval_every`` steps on full games
with epsilon 0.005, checkpoint.

Checkpoints hold the networks, optimizer, buffer (every stored array, the priorities), the NECSA
memory, the RNG states and the counters. Unlike the SB3 runs, the Atari emulator inside Tianshou's
collector is not saved: a resumed run starts a new game, the life in progress at the checkpoint is
not added to the memory, and its last stored step is marked as truncated so that n-step returns do
not run into the new game. The CSV logs are cut back to the checkpoint, as for the SB3 runs.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from necsa.adapters.record import EpisodeRecord
from necsa.experiments.checkpoint import global_rng_state, load_npz, load_torch, set_global_rng_state
from necsa.experiments.envs import AtariGames, make_env
from necsa.experiments.settings import ReplaySettings
from necsa.io import atomic_write, read_text, synced_write

if TYPE_CHECKING:
    from necsa.experiments.config import TrainConfig
    from necsa.experiments.methods.base import Method
    from necsa.experiments.run import Run

__all__ = ["RainbowBackbone", "RainbowSettings"]

NUM_ATOMS, V_MIN, V_MAX, NOISY_STD = 51, -10.0, 10.0, 0.1
PER_ALPHA, PER_BETA = 0.5, 0.4


@dataclass
class RainbowSettings(ReplaySettings):
    """Tianshou's Rainbow on Atari frames: the authors' lr 6.25e-5 and one update per 10 env steps
    (their 10 envs, 0.1 update per step), n-step 3, target update 500, batch 32, buffer 100k."""

    n_steps: int | None = None
    """n-step returns (DQN, Rainbow, DrQ-v2: 3; DrQ-v2 walker tasks 1)"""
    target_update: int | None = None
    """DQN, Rainbow: env steps between target network updates (500)"""
    exploration_steps: int | None = None
    """DQN, Rainbow: epsilon 1 -> 0.05 over these steps (min(1M, steps/10)); DrQ-v2: std 1 -> 0.1 (frames)"""

    def defaults(self, env: str, algo: str, steps: int) -> dict[str, Any]:
        return dict(learning_rate=6.25e-5, batch_size=32, buffer_size=100_000, learning_starts=5_000, train_freq=10,
                    n_steps=3, target_update=500, exploration_steps=min(1_000_000, max(1, steps // 10)))  # fmt: skip

    def check(self, config: TrainConfig) -> None:
        super().check(config)
        if config.device == "cuda":
            raise ValueError("--device cuda is not supported with rainbow (its runs use the CPU): use --device cpu")


def _build(config: TrainConfig, method: Method):
    import torch
    from tianshou.algorithm import RainbowDQN
    from tianshou.algorithm.modelfree.c51 import C51Policy
    from tianshou.algorithm.optim import AdamOptimizerFactory
    from tianshou.data import Collector
    from tianshou.env import DummyVectorEnv
    from tianshou.env.atari.atari_network import RainbowNet

    s = config.backbone_settings
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)  # noqa: NPY002 (Tianshou samples priorities with the global RNG)
    train_envs = DummyVectorEnv([lambda: make_env(config.env, training=True)])
    test_envs = DummyVectorEnv([lambda: make_env(config.env, training=False)])
    train_envs.seed(config.seed)
    test_envs.seed(config.seed + 10_000)
    space = train_envs.get_env_attr("action_space")[0]
    net = RainbowNet(c=4, h=84, w=84, action_shape=[int(space.n)], num_atoms=NUM_ATOMS, noisy_std=NOISY_STD)
    policy = C51Policy(
        model=net,
        action_space=space,
        num_atoms=NUM_ATOMS,
        v_min=V_MIN,
        v_max=V_MAX,
        eps_inference=AtariGames.eval_epsilon,
    )
    algorithm = RainbowDQN(
        policy=policy,
        optim=AdamOptimizerFactory(lr=s.learning_rate),
        gamma=s.gamma,
        n_step_return_horizon=s.n_steps,
        target_update_freq=s.target_update,
    )
    buffer = method.tianshou_buffer(s.buffer_size, net.net, (4, 84, 84), alpha=PER_ALPHA, beta=PER_BETA,
                                    ignore_obs_next=True)  # fmt: skip
    train_collector = Collector(algorithm, train_envs, buffer, exploration_noise=True)
    test_collector = Collector(algorithm, test_envs, exploration_noise=True)
    return algorithm, buffer, train_collector, test_collector


# ----------------------------------------------------------------------------------------- checkpoints
def _flatten(batch, prefix: str = "") -> dict[str, np.ndarray]:
    out = {}
    for k, v in batch.items():
        if hasattr(v, "items"):
            out.update(_flatten(v, f"{prefix}{k}."))
        elif isinstance(v, np.ndarray) and v.dtype != object:
            out[f"{prefix}{k}"] = v
    return out


def _unflatten(arrays: dict[str, np.ndarray]):
    from tianshou.data import Batch

    tree: dict = {}
    for key, v in arrays.items():
        node = tree
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = v
    return Batch(tree)


_BUFFER_INTS = ("_size", "_insertion_idx", "last_index", "_ep_len", "_ep_start_idx")


class RainbowBackbone:
    """Tianshou's Rainbow (see the module docstring)."""

    unit: ClassVar[str] = "step"

    def __init__(self, config: TrainConfig, method: Method, run_dir: Path) -> None:
        self.config, self.method = config, method
        self.algorithm, self.buffer, self.train_collector, self.test_collector = _build(config, method)
        self.step = 0

    def train(self, run: Run) -> None:
        from tianshou.utils.torch_utils import policy_within_training_step

        config, method, algorithm, buffer = self.config, self.method, self.algorithm, self.buffer
        s, policy = config.backbone_settings, algorithm.policy
        self.train_collector.reset()
        while self.step < config.steps:
            step = self.step
            n = min(s.train_freq, config.steps - step)
            frac = min(1.0, step / max(1, s.exploration_steps))
            policy.set_eps_training(1.0 - frac * (1.0 - 0.05))
            buffer.set_beta(PER_BETA + (1.0 - PER_BETA) * step / config.steps)
            with policy_within_training_step(policy):
                stats = self.train_collector.collect(n_step=n, random=step < s.learning_starts)
                if step + n > s.learning_starts:
                    learned = algorithm.update(buffer=buffer, sample_size=s.batch_size)
                    run.learned({"loss": learned.loss}, step + n)
            self.step = step = step + n
            if method.logs_episodes:
                for rec in method.pop_episodes(buffer):
                    run.episode(dict(rec.to_dict(), step=step - (buffer.n_adds - rec.added)))
            else:
                for g, length in zip(stats.returns, stats.lens, strict=True):
                    run.episode(dict(EpisodeRecord.plain(g, length).to_dict(), step=step))
            run.advanced(step)

    def evaluate(self, episodes: int) -> np.ndarray:
        stats = self.test_collector.collect(n_episode=episodes, reset_before_collect=True)
        return np.asarray(stats.returns, dtype=np.float64)

    def save_policy(self, path: Path) -> None:
        import torch

        atomic_write(path, lambda f: torch.save(self.algorithm.state_dict(), f))

    def save(self, directory: Path) -> None:
        import torch

        algorithm, buffer = self.algorithm, self.buffer
        blob = {"algorithm": algorithm.state_dict(), "optim": algorithm.optim.state_dict()}
        synced_write(directory / "model.pt", lambda f: torch.save(dict(blob, torch_rng=torch.get_rng_state()), f))
        arrays = {f"meta/{k}": v for k, v in _flatten(buffer._meta).items()}
        arrays["weight"] = buffer.weight._value
        arrays.update(getattr(buffer, "checkpoint_extra", dict)())  # a method's buffer's own state
        synced_write(directory / "buffer.npz", lambda f: np.savez(f, **arrays))
        self.method.save(directory)
        state = {
            "step": self.step,
            "algorithm_iter": int(algorithm._iter),
            "buffer": {k: np.asarray(getattr(buffer, k)).tolist() for k in _BUFFER_INTS},
            "buffer_ep_return": np.asarray(buffer._ep_return).tolist(),
            "max_prio": float(buffer._max_prio),
            "rng": global_rng_state(),
        }
        synced_write(directory / "state.json", json.dumps(state))

    def restore(self, directory: Path) -> None:
        import torch

        algorithm, buffer = self.algorithm, self.buffer
        state = json.loads(read_text(directory / "state.json"))
        blob = load_torch(directory / "model.pt")
        algorithm.load_state_dict(blob["algorithm"])
        algorithm.optim.load_state_dict(blob["optim"])
        algorithm._iter = state["algorithm_iter"]
        arrays = load_npz(directory / "buffer.npz")
        buffer._meta = _unflatten({k.removeprefix("meta/"): v for k, v in arrays.items() if k.startswith("meta/")})
        tree = {k: v for k, v in vars(buffer.weight).items() if k != "_min"}
        buffer.weight.__setstate__(dict(tree, _value=arrays["weight"]))  # rebuilds the min tree too
        for k, v in state["buffer"].items():
            setattr(buffer, k, np.asarray(v) if isinstance(v, list) else v)
        buffer._ep_return = np.asarray(state["buffer_ep_return"])
        buffer._max_prio = state["max_prio"]
        if len(buffer):  # the game in progress is not continued: end its last stored step
            last = int(buffer.last_index[0]) if np.ndim(buffer.last_index) else int(buffer.last_index)
            buffer._meta.truncated[last] = True
            buffer._meta.done[last] = True
        if hasattr(buffer, "restore_extra"):  # NECSA's buffer: raw rewards; the open game is not revised
            buffer.restore_extra({k: v for k, v in arrays.items() if k.startswith("extra/")})
        self.method.restore(directory)
        set_global_rng_state(state["rng"])
        torch.set_rng_state(blob["torch_rng"])
        self.step = state["step"]
