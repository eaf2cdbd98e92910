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

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from necsa.adapters.record import EpisodeRecord
from necsa.experiments.checkpoint import (
    global_rng_state,
    set_global_rng_state,
    write_checkpoint_dir,
)
from necsa.experiments.train import (
    EPISODE_COLUMNS,
    EVAL_COLUMNS,
    EVAL_EPSILON,
    HIDDEN_FEATURES,
    TrainConfig,
    _CsvLog,
    _finish_run,
    _start_run,
    _truncate_csv,
    build_core,
    checkpoint_due,
    make_env,
    new_run_state,
    record_calibration,
)
from necsa.io import synced_write

__all__ = ["run_rainbow"]

NUM_ATOMS, V_MIN, V_MAX, NOISY_STD = 51, -10.0, 10.0, 0.1
PER_ALPHA, PER_BETA = 0.5, 0.4


def _build(config: TrainConfig, core):
    import torch
    from tianshou.algorithm import RainbowDQN
    from tianshou.algorithm.modelfree.c51 import C51Policy
    from tianshou.algorithm.optim import AdamOptimizerFactory
    from tianshou.data import Collector, PrioritizedReplayBuffer
    from tianshou.env import DummyVectorEnv
    from tianshou.env.atari.atari_network import RainbowNet

    from necsa.adapters.features import HiddenFeatures
    from necsa.adapters.tianshou import NecsaPrioritizedReplayBuffer

    torch.manual_seed(config.seed)
    np.random.seed(config.seed)  # noqa: NPY002 (Tianshou samples priorities with the global RNG)
    train_envs = DummyVectorEnv([lambda: make_env(config.env, training=True)])
    test_envs = DummyVectorEnv([lambda: make_env(config.env, training=False)])
    train_envs.seed(config.seed)
    test_envs.seed(config.seed + 10_000)
    space = train_envs.get_env_attr("action_space")[0]
    net = RainbowNet(c=4, h=84, w=84, action_shape=[int(space.n)], num_atoms=NUM_ATOMS, noisy_std=NOISY_STD)
    policy = C51Policy(
        model=net, action_space=space, num_atoms=NUM_ATOMS, v_min=V_MIN, v_max=V_MAX, eps_inference=EVAL_EPSILON
    )
    algorithm = RainbowDQN(
        policy=policy,
        optim=AdamOptimizerFactory(lr=config.learning_rate),
        gamma=config.gamma,
        n_step_return_horizon=config.n_steps,
        target_update_freq=config.target_update,
    )
    kwargs = dict(alpha=PER_ALPHA, beta=PER_BETA, ignore_obs_next=True)
    if core is not None:
        with torch.no_grad():
            in_dim = int(net.net(torch.zeros(1, 4, 84, 84)).shape[1])
        features = HiddenFeatures(net.net, in_dim, HIDDEN_FEATURES, seed=config.seed, preprocess=lambda t: t.float())
        buffer = NecsaPrioritizedReplayBuffer(config.buffer_size, necsa=core, feature_fn=features, **kwargs)
    else:
        buffer = PrioritizedReplayBuffer(config.buffer_size, **kwargs)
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


def _save(run_dir: Path, step: int, algorithm, buffer, core, extra: dict) -> None:
    import torch

    def write(tmp: Path) -> None:
        torch.save(
            {
                "algorithm": algorithm.state_dict(),
                "optim": algorithm.optim.state_dict(),
                "torch_rng": torch.get_rng_state(),
            },
            tmp / "model.pt",
        )
        arrays = {f"meta/{k}": v for k, v in _flatten(buffer._meta).items()}
        arrays["weight"] = buffer.weight._value
        if hasattr(buffer, "raw_rew"):
            arrays["raw_rew"] = buffer.raw_rew
        synced_write(tmp / "buffer.npz", lambda f: np.savez(f, **arrays))
        if core is not None:
            core.save(tmp / "necsa_memory.npz")
        state = {
            "step": step,
            "algorithm_iter": int(algorithm._iter),
            "buffer": {k: np.asarray(getattr(buffer, k)).tolist() for k in _BUFFER_INTS},
            "buffer_ep_return": np.asarray(buffer._ep_return).tolist(),
            "max_prio": float(buffer._max_prio),
            "n_adds": int(getattr(buffer, "n_adds", 0)),
            "rng": global_rng_state(),
            "run": extra,
        }
        synced_write(tmp / "state.json", json.dumps(state))

    write_checkpoint_dir(run_dir, step, write)


def _load(path: Path, algorithm, buffer, core) -> tuple[int, dict]:

    import torch

    state = json.loads((path / "state.json").read_text())
    blob = torch.load(path / "model.pt", weights_only=True)
    algorithm.load_state_dict(blob["algorithm"])
    algorithm.optim.load_state_dict(blob["optim"])
    algorithm._iter = state["algorithm_iter"]
    with np.load(path / "buffer.npz", allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    buffer._meta = _unflatten({k.removeprefix("meta/"): v for k, v in arrays.items() if k.startswith("meta/")})
    tree = {k: v for k, v in vars(buffer.weight).items() if k != "_min"}
    buffer.weight.__setstate__(dict(tree, _value=arrays["weight"]))  # rebuilds the min tree too
    if "raw_rew" in arrays:
        buffer.raw_rew[:] = arrays["raw_rew"]
        buffer.n_adds = state["n_adds"]
    for k, v in state["buffer"].items():
        setattr(buffer, k, np.asarray(v) if isinstance(v, list) else v)
    buffer._ep_return = np.asarray(state["buffer_ep_return"])
    buffer._max_prio = state["max_prio"]
    if len(buffer):  # the game in progress is not continued: end its last stored step
        last = int(buffer.last_index[0]) if np.ndim(buffer.last_index) else int(buffer.last_index)
        buffer._meta.truncated[last] = True
        buffer._meta.done[last] = True
    if core is not None:
        core.load_memory(path / "necsa_memory.npz")
    set_global_rng_state(state["rng"])
    torch.set_rng_state(blob["torch_rng"])
    return state["step"], state["run"]


# ----------------------------------------------------------------------------------------- the run
def run_rainbow(config: TrainConfig, resume: bool) -> Path:
    """Train (or resume) one Rainbow run; the run directory is laid out as :func:`necsa.experiments.train.train`'s."""
    import torch
    from tianshou.utils.torch_utils import policy_within_training_step
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    torch.set_num_threads(config.threads)
    probe = make_env(config.env, training=True)
    core = build_core(config, probe) if config.necsa else None
    probe.close()
    run_dir, checkpoint = _start_run(config, core, resume)
    algorithm, buffer, train_collector, test_collector = _build(config, core)
    policy = algorithm.policy
    state = new_run_state()
    step = 0
    if checkpoint is not None:
        step, extra = _load(checkpoint, algorithm, buffer, core)
        state.update(extra)
        state["resumed_at"] = [*state["resumed_at"], step]
        _truncate_csv(run_dir / "eval.csv", state.pop("eval_rows"))
        _truncate_csv(run_dir / "episodes.csv", state.pop("episode_rows"))
        if core is not None:
            buffer.drop_open_episode()
    eval_log = _CsvLog(run_dir / "eval.csv", EVAL_COLUMNS)
    episode_log = _CsvLog(run_dir / "episodes.csv", EPISODE_COLUMNS)
    writer = SummaryWriter(str(run_dir / "tb" / "run_1"))
    bar = tqdm(
        total=config.steps, initial=step, disable=config.quiet, unit="step", dynamic_ncols=True, desc=run_dir.name
    )
    t0 = time.perf_counter()

    def evaluate(at: int) -> None:
        stats = test_collector.collect(n_episode=config.eval_episodes, reset_before_collect=True)
        r = np.asarray(stats.returns, dtype=np.float64)
        eval_log.write({"step": at, "mean": r.mean(), "std": r.std(), "min": r.min(), "max": r.max()})
        writer.add_scalar("eval/mean_return", float(r.mean()), at)
        state["last_eval"], state["last_eval_step"] = float(r.mean()), at

    train_collector.reset()
    try:
        while step < config.steps:
            n = min(config.train_freq, config.steps - step)
            frac = min(1.0, step / max(1, config.exploration_steps))
            policy.set_eps_training(1.0 - frac * (1.0 - 0.05))
            buffer.set_beta(PER_BETA + (1.0 - PER_BETA) * step / config.steps)
            with policy_within_training_step(policy):
                stats = train_collector.collect(n_step=n, random=step < config.learning_starts)
                if step + n > config.learning_starts:
                    algorithm.update(buffer=buffer, sample_size=config.batch_size)
            before, step = step, step + n
            if core is not None:
                for rec in buffer.pop_finished():
                    row = dataclasses.asdict(rec)
                    row["step"] = step - (buffer.n_adds - rec.added)
                    episode_log.write(row)
                    writer.add_scalar("necsa/patterns", rec.patterns, row["step"])
                    writer.add_scalar("necsa/hit_rate", rec.hit_rate, row["step"])
                record_calibration(run_dir, core, state)
            else:
                for g, length in zip(stats.returns, stats.lens, strict=True):
                    episode_log.write(dict(dataclasses.asdict(EpisodeRecord.plain(g, length)), step=step))
            if step // config.eval_every > before // config.eval_every:
                evaluate(step // config.eval_every * config.eval_every)
            bar.update(n)
            post = {"eval": f"{state['last_eval']:.1f}"}
            if core is not None:
                post["patterns"] = len(core.memory)
            bar.set_postfix(post, refresh=False)
            extra = checkpoint_due(config, state, step, t0)
            if extra is not None:
                _save(run_dir, step, algorithm, buffer, core, extra)
        if state["last_eval_step"] != config.steps:
            evaluate(config.steps)
    finally:
        bar.close()
        eval_log.close()
        episode_log.close()
        writer.close()
    return _finish_run(run_dir, config, state, t0, core, lambda path: torch.save(algorithm.state_dict(), path))
