"""The Stable-Baselines3 backbone: TD3, DDPG and CrossQ (sb3-contrib) on MuJoCo, DQN on Atari, with NECSA's buffers.

Read top to bottom: the model (SB3's algorithm, TD3 and DDPG with the learner hooks of
``learners.py``; the method's replay buffer, hooks and attachments: NECSA's ``NecsaReplayBuffer``,
EMAC's memory) ->
training through ``model.learn`` with a callback that hands finished episodes and stored steps to
the run layer (``run.py``) -> evaluation (deterministic; Atari epsilon-greedy 0.005 on full games)
-> checkpoints.

A checkpoint is taken after an env step has been stored in the replay buffer and before that step's
gradient update (``on_rollout_end``). It holds everything the rest of the run depends on, in safe
formats (no pickle):

- ``model.pt``: the policy's state dict (actor, critic and their targets), the optimizers and the
  torch RNG state, read back with ``torch.load(weights_only=True)``;
- ``buffer.npz``: the filled part of the replay buffer, NECSA's raw rewards, pattern keys and open
  episodes included, and both envs' state (MuJoCo physics through ``mj_getState``, the ALE's
  emulator, time limit, Monitor);
- the method's own files (NECSA: ``necsa_memory.npz``, the core's memory); state a method keeps in
  the replay buffer (EMAC's keys and returns) is in ``buffer.npz``;
- ``state.json``: counters and the numpy / Python / action-space RNG states.
"""

from __future__ import annotations

import json
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from necsa.adapters.record import EpisodeRecord
from necsa.experiments.checkpoint import (
    CHECKPOINT_VERSION,
    bitgen_state,
    global_rng_state,
    load_npz,
    load_torch,
    set_global_rng_state,
    set_torch_rng_state,
    torch_rng_state,
)
from necsa.experiments.envs import family
from necsa.experiments.settings import ReplaySettings
from necsa.io import atomic_write, read_text, synced_write

if TYPE_CHECKING:
    from necsa.experiments.config import TrainConfig
    from necsa.experiments.methods.base import Method
    from necsa.experiments.run import Run

__all__ = ["ActorCriticSettings", "CrossQSettings", "DQNSettings", "SB3Backbone"]


@dataclass
class ActorCriticSettings(ReplaySettings):
    """SB3's TD3 and DDPG on state vectors: the authors' TD3 settings for MuJoCo (SPEC section 8),
    DDPG with the same."""

    gradient_steps: int | None = None
    """gradient steps per update (1; GEM 200 every 100 env steps)"""
    tau: float | None = None
    """target networks' update rate (0.005; DrQ-v2 0.01)"""
    hidden_sizes: tuple[int, ...] | None = None
    """MLP layer sizes (default 256 256; GEM 400 300)"""
    exploration_noise: float = 0.1
    """TD3/DDPG: std of the Gaussian action noise, in units of the action range (0.1)"""
    timeout_terminal: bool = False
    """treat a time-limit step as terminal, as the EMAC authors' buffer (default: SB3's bootstrapping there)"""

    def defaults(self, env: str, algo: str, steps: int) -> dict[str, Any]:
        return dict(learning_rate=3e-4, batch_size=256, buffer_size=1_000_000, learning_starts=10_000, train_freq=1,
                    gradient_steps=1, hidden_sizes=(256, 256), tau=0.005)  # fmt: skip

    def check(self, config: TrainConfig) -> None:
        super().check(config)
        if self.exploration_noise < 0:
            raise ValueError(f"--exploration-noise must be >= 0, got {self.exploration_noise}")


@dataclass
class DQNSettings(ReplaySettings):
    """SB3's DQN on Atari frames: the authors' Atari settings (lr 1e-4, n-step 3, target update 500,
    batch 32, buffer 100k) with one update every 4 env steps (Nature DQN)."""

    gradient_steps: int | None = None
    """gradient steps per update (1)"""
    n_steps: int | None = None
    """n-step returns (DQN, Rainbow, DrQ-v2: 3; DrQ-v2 walker tasks 1)"""
    target_update: int | None = None
    """DQN, Rainbow: env steps between target network updates (500)"""
    exploration_steps: int | None = None
    """DQN, Rainbow: epsilon 1 -> 0.05 over these steps (min(1M, steps/10)); DrQ-v2: std 1 -> 0.1 (frames)"""

    def defaults(self, env: str, algo: str, steps: int) -> dict[str, Any]:
        return dict(learning_rate=1e-4, batch_size=32, buffer_size=100_000, learning_starts=5_000, train_freq=4,
                    gradient_steps=1, n_steps=3, target_update=500,
                    exploration_steps=min(1_000_000, max(1, steps // 10)))  # fmt: skip


_BUFFER_FIELDS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


@dataclass
class CrossQSettings(ReplaySettings):
    """sb3-contrib's CrossQ (Bhatt et al. 2024; extra ``[crossq]``) on state vectors: no target networks,
    batch renormalisation in both networks, a SAC actor with its entropy tuned. sb3-contrib's
    defaults (lr 1e-3, actor 256 256, critic 1024 1024, policy delay 3) with this harness's protocol
    (10k random start steps, batch 256, buffer 1M, as TD3's)."""

    gradient_steps: int | None = None
    """gradient steps per update (1; GEM 200 every 100 env steps)"""
    hidden_sizes: tuple[int, ...] | None = None
    """MLP layer sizes (default 256 256; GEM 400 300); CrossQ: the actor's"""
    critic_sizes: tuple[int, ...] | None = None
    """CrossQ: the critics' layer sizes (sb3-contrib's 1024 1024; its paper's 2048 2048)"""
    policy_delay: int | None = None
    """CrossQ: critic updates per actor update (3)"""

    def defaults(self, env: str, algo: str, steps: int) -> dict[str, Any]:
        return dict(learning_rate=1e-3, batch_size=256, buffer_size=1_000_000, learning_starts=10_000, train_freq=1,
                    gradient_steps=1, hidden_sizes=(256, 256), critic_sizes=(1024, 1024), policy_delay=3)  # fmt: skip

    def check(self, config: TrainConfig) -> None:
        super().check(config)
        if self.policy_delay is not None and self.policy_delay < 1:
            raise ValueError(f"--policy-delay must be >= 1, got {self.policy_delay}")


def _build_model(config: TrainConfig, env, method: Method, run_dir: Path):
    """The SB3 algorithm of the run (its builder in :data:`BUILDERS`), with the method's replay buffer,
    learner or hooks; then the checks of what was built, and the method attached."""
    from necsa.experiments.methods.base import Method

    s = config.backbone_settings
    kwargs = dict(
        learning_rate=s.learning_rate,
        buffer_size=s.buffer_size,
        learning_starts=s.learning_starts,
        batch_size=s.batch_size,
        gamma=s.gamma,
        train_freq=s.train_freq,
        gradient_steps=s.gradient_steps,
        tensorboard_log=str(run_dir / "tb"),
        seed=config.seed,
        device="cpu" if config.device == "auto" and not _cuda() else config.device,
        verbose=0,
    )
    buffer_class, buffer_kwargs = method.sb3_buffer()
    if getattr(
        s, "timeout_terminal", False
    ):  # the EMAC authors' buffer: a time-limit step is terminal (no bootstrap there)
        buffer_kwargs = dict(buffer_kwargs, handle_timeout_termination=False)
    if buffer_class is not None:
        kwargs["replay_buffer_class"] = buffer_class
    if buffer_kwargs:
        kwargs["replay_buffer_kwargs"] = buffer_kwargs
    model = BUILDERS[config.algo](config, env, method, kwargs)
    if type(method).act_values is not Method.act_values:
        if config.algo != "dqn":
            raise ValueError(f"--method {config.method} sets the values a DQN agent acts on: it runs on --algo dqn")
        model.policy.q_net.act_hook = method.act_values  # the online network only: targets never act
    want = getattr(s, "n_steps", None) or 1
    have = int(getattr(model.replay_buffer, "n_steps", 1))  # what the buffer declares it computes
    if want != have:  # a method's own buffer that does not do n-step returns would train on 1-step ones
        name = type(model.replay_buffer).__name__
        raise ValueError(f"--n-steps {want}: --method {config.method}'s replay buffer ({name}) computes {have}-step "
                         f"returns: give --n-steps {have}, or a method whose buffer does {want}-step ones")  # fmt: skip
    method.attach(model)
    return model


def _build_dqn(config: TrainConfig, env, method: Method, kwargs: dict[str, Any]):
    """SB3's DQN on Atari frames (Nature CNN), acting through the method's :meth:`Method.act_values`."""
    from stable_baselines3 import DQN
    from stable_baselines3.dqn.policies import CnnPolicy

    from necsa.experiments.backbones.learners import acting_policy

    s = config.backbone_settings
    if "replay_buffer_class" not in kwargs:
        kwargs["n_steps"] = s.n_steps  # SB3's own buffer: its n-step returns (a method's does its own)
    return DQN(acting_policy(CnnPolicy), env, target_update_interval=s.target_update,
               exploration_fraction=s.exploration_steps / config.steps, exploration_initial_eps=1.0,
               exploration_final_eps=0.05, **kwargs)  # fmt: skip


def _actor_critic_kwargs(config: TrainConfig, env, kwargs: dict[str, Any]) -> dict[str, Any]:
    from stable_baselines3.common.noise import NormalActionNoise

    s, n_act = config.backbone_settings, int(np.prod(env.action_space.shape))
    return dict(kwargs, tau=s.tau, policy_kwargs=dict(net_arch=list(s.hidden_sizes)),
                action_noise=NormalActionNoise(np.zeros(n_act), s.exploration_noise * np.ones(n_act)))  # fmt: skip


_TD3 = dict(policy_delay=2, target_policy_noise=0.2, target_noise_clip=0.5)  # the authors' TD3 (SPEC 8)


def _build_td3(config: TrainConfig, env, method: Method, kwargs: dict[str, Any]):
    """SB3's TD3 with the method's critic hooks, or the method's own TD3-based learner (GEM's)."""
    from necsa.experiments.backbones.learners import HookedTD3

    kwargs = _actor_critic_kwargs(config, env, kwargs)
    own = method.sb3_learner()
    if own is not None:  # a method with a learner of its own (GEM): TD3's settings, its policy
        learner, extra = own
        extra = dict(extra)
        kwargs["policy_kwargs"] = extra.pop("policy_kwargs", kwargs["policy_kwargs"])
        return learner(extra.pop("policy", "MlpPolicy"), env, **_TD3, **extra, **kwargs)
    return HookedTD3("MlpPolicy", env, hooks=method.learner_hooks(), **_TD3, **kwargs)


def _build_ddpg(config: TrainConfig, env, method: Method, kwargs: dict[str, Any]):
    """SB3's DDPG with the method's critic hooks."""
    from necsa.experiments.backbones.learners import HookedDDPG

    return HookedDDPG("MlpPolicy", env, hooks=method.learner_hooks(), **_actor_critic_kwargs(config, env, kwargs))


def _build_crossq(config: TrainConfig, env, method: Method, kwargs: dict[str, Any]):
    """sb3-contrib's CrossQ with its own exploration (a stochastic actor: no action noise)."""
    try:
        from sb3_contrib import CrossQ
    except ImportError:
        raise ValueError("--algo crossq needs sb3-contrib: pip install 'necsa[crossq]'") from None
    if method.learner_hooks() is not None:
        raise ValueError(f"--method {config.method} changes a TD3/DDPG critic: it does not run on --algo crossq")
    s = config.backbone_settings
    arch = dict(pi=list(s.hidden_sizes), qf=list(s.critic_sizes))
    return CrossQ("MlpPolicy", env, policy_delay=s.policy_delay, policy_kwargs=dict(net_arch=arch), **kwargs)


# --algo -> the builder of its SB3 algorithm: (config, env, method, common SB3 kwargs) -> model
BUILDERS = {"dqn": _build_dqn, "td3": _build_td3, "ddpg": _build_ddpg, "crossq": _build_crossq}


def _resumed_logger(tb_dir: Path, name: str, step: int):
    """SB3's TensorBoard logger for a run resumed at ``step``: the folder SB3 itself would go on in
    (``reset_num_timesteps=False``), its writer opened with ``purge_step`` past the checkpoint, so that
    TensorBoard drops what the stopped process wrote after it (SB3 opens its writer without one). The
    dump at ``step`` itself came before the checkpoint and stays."""
    from stable_baselines3.common.logger import Logger, TensorBoardOutputFormat
    from stable_baselines3.common.utils import get_latest_run_id
    from torch.utils.tensorboard import SummaryWriter

    class Purging(TensorBoardOutputFormat):
        def __init__(self, folder: str) -> None:
            self.writer = SummaryWriter(log_dir=folder, purge_step=step + 1)
            self._is_closed = False

    folder = tb_dir / f"{name}_{max(get_latest_run_id(str(tb_dir), name), 1)}"
    return Logger(str(folder), [Purging(str(folder))])


def _cuda() -> bool:
    import torch

    return torch.cuda.is_available()


# the keys under which checkpoints written before the algorithms' own declaration was used kept them
_LEGACY_KEYS = {"actor.optimizer": "optimizer/actor", "critic.optimizer": "optimizer/critic",
                "policy.optimizer": "optimizer/policy"}  # fmt: skip


def torch_state(model) -> dict[str, Any]:
    """What an SB3 algorithm declares it saves (``_get_torch_save_params``): the policy, each optimizer
    (TD3's actor and critic, DQN's policy optimizer, SAC's and CrossQ's entropy optimizer) and each
    tensor that is not a module's (``log_ent_coef``), so no algorithm's state is missed by probing."""
    from stable_baselines3.common.save_util import recursive_getattr

    state_dicts, tensors = model._get_torch_save_params()
    out = {"policy": model.policy.state_dict()}
    for name in state_dicts:
        if name != "policy":
            out[f"sb3/{name}"] = recursive_getattr(model, name).state_dict()
    for name in tensors:
        out[f"sb3/{name}"] = recursive_getattr(model, name).detach().clone()
    return out


def load_torch_state(model, blob: dict[str, Any]) -> None:
    """:func:`torch_state` back into a freshly built model of the same algorithm and settings."""
    import torch
    from stable_baselines3.common.save_util import recursive_getattr

    state_dicts, tensors = model._get_torch_save_params()
    model.policy.load_state_dict(blob["policy"])
    for name in state_dicts:
        if name != "policy":
            key = f"sb3/{name}" if f"sb3/{name}" in blob else _LEGACY_KEYS.get(name, f"sb3/{name}")
            recursive_getattr(model, name).load_state_dict(blob[key])
    with torch.no_grad():
        for name in tensors:  # in place: the optimizer that trains the tensor keeps it
            recursive_getattr(model, name).copy_(blob[f"sb3/{name}"])


def _buffer_arrays(buffer) -> dict[str, np.ndarray]:
    n = buffer.buffer_size if buffer.full else buffer.pos
    names = [f for f in _BUFFER_FIELDS if getattr(buffer, f, None) is not None]
    names += list(getattr(buffer, "checkpoint_fields", ()))
    arrays = {name: getattr(buffer, name)[:n] for name in names}
    arrays.update(getattr(buffer, "checkpoint_extra", dict)())
    return arrays


def _restore_buffer(buffer, arrays: dict[str, np.ndarray], pos: int, full: bool) -> None:
    for name, a in arrays.items():
        if name.startswith("extra/"):
            continue
        getattr(buffer, name)[: len(a)] = a
    buffer.pos, buffer.full = pos, full
    if hasattr(buffer, "restore_extra"):
        buffer.restore_extra({k: v for k, v in arrays.items() if k.startswith("extra/")})


class SB3Backbone:
    """TD3, DDPG or DQN from Stable-Baselines3, CrossQ from sb3-contrib (see the module docstring)."""

    unit: ClassVar[str] = "step"

    def __init__(self, config: TrainConfig, method: Method, run_dir: Path) -> None:
        self.config, self.method = config, method
        self.family = family(config.env)
        self.env = self.family.monitored(config.env, training=True)
        self.eval_env = self.family.monitored(config.env, training=False)
        if config.checkpoint_every:
            self.family.check_savable(self.env)
        self.model = _build_model(config, self.env, method, run_dir)
        self.eval_env.reset(seed=config.seed + 10_000)
        self._resumed = False

    @property
    def step(self) -> int:
        return int(self.model.num_timesteps)

    def train(self, run: Run) -> None:
        from stable_baselines3.common.callbacks import BaseCallback

        method, resumed, state = self.method, self._resumed, run.state

        class Hooks(BaseCallback):
            def _on_training_start(self) -> None:
                # a checkpoint is taken before its step's gradient update: do that update first
                if resumed and self.model.num_timesteps > self.model.learning_starts:
                    self.model.train(batch_size=self.model.batch_size, gradient_steps=self.model.gradient_steps)

            def _on_rollout_end(self) -> None:
                # SB3 stores a step's transition after on_step, so the method's finished episodes are
                # collected here, once the rollout (train_freq steps) is in the buffer
                step = self.num_timesteps
                if method.logs_episodes:
                    buf = self.model.replay_buffer
                    for rec in method.pop_episodes(buf):
                        run.episode(dict(rec.to_dict(), step=step - (buf.n_adds - rec.added) * buf.n_envs))
                run.advanced(step)

            def _on_step(self) -> bool:
                if not method.logs_episodes:  # the learner's episodes, as a NECSA buffer would see them (Atari: lives)
                    rewards, dones = self.locals["rewards"], self.locals["dones"]
                    for i, (r, done) in enumerate(zip(rewards, dones, strict=True)):
                        state["open_return"][i] += float(r)
                        state["open_length"][i] += 1
                        if done:
                            rec = EpisodeRecord.plain(state["open_return"][i], state["open_length"][i], env=i)
                            run.episode(dict(rec.to_dict(), step=self.num_timesteps))
                            state["open_return"][i], state["open_length"][i] = 0.0, 0
                return True

        if resumed:  # SB3 goes on in its tb/sb3_N: the events the stopped process wrote past the checkpoint go
            self.model.set_logger(_resumed_logger(Path(self.model.tensorboard_log), "sb3", self.step))
        self.model.learn(
            total_timesteps=self.config.steps - self.step,
            callback=Hooks(),
            tb_log_name="sb3",
            reset_num_timesteps=not resumed,
            progress_bar=False,
        )

    def evaluate(self, episodes: int) -> np.ndarray:
        from stable_baselines3.common.evaluation import evaluate_policy

        model = self.model
        epsilon = self.family.eval_epsilon  # (Atari: a greedy policy can stall a game, with no FIRE)
        if epsilon is not None:
            rate, model.exploration_rate = model.exploration_rate, epsilon
        returns, _ = evaluate_policy(model, self.eval_env, n_eval_episodes=episodes, deterministic=epsilon is None,
                                     return_episode_rewards=True)  # fmt: skip
        if epsilon is not None:
            model.exploration_rate = rate
        return np.asarray(returns, dtype=np.float64)

    def save_policy(self, path: Path) -> None:
        import torch

        self.model.policy.set_training_mode(False)
        atomic_write(path, lambda f: torch.save(self.model.policy.state_dict(), f))

    # ------------------------------------------------------------------ checkpoints
    def save(self, directory: Path) -> None:
        import torch

        model = self.model
        blob = {**torch_state(model), **torch_rng_state(model.device)}
        synced_write(directory / "model.pt", lambda f: torch.save(blob, f))
        buf = model.replay_buffer
        arrays = _buffer_arrays(buf)
        env_json, env_arrays = self.family.state(self.env)
        eval_json, eval_arrays = self.family.state(self.eval_env)
        arrays.update({f"env/{k}": v for k, v in env_arrays.items()})
        arrays.update({f"eval_env/{k}": v for k, v in eval_arrays.items()})
        arrays["last_obs"] = np.asarray(model._last_obs)
        if model._last_original_obs is not None:
            arrays["last_original_obs"] = np.asarray(model._last_original_obs)
        synced_write(directory / "buffer.npz", lambda f: np.savez(f, **arrays))
        self.method.save(directory)
        state = {
            "version": CHECKPOINT_VERSION,
            "num_timesteps": int(model.num_timesteps),
            "episode_num": int(model._episode_num),
            "n_updates": int(model._n_updates),
            "progress_remaining": float(model._current_progress_remaining),
            "buffer": {"pos": int(buf.pos), "full": bool(buf.full)},
            "ep_info_buffer": [{k: float(v) for k, v in info.items()} for info in (model.ep_info_buffer or [])],
            "rng": global_rng_state(),
            "action_space_rng": bitgen_state(model.action_space.np_random),
            "env": env_json,
            "eval_env": eval_json,
            "algo": {k: getattr(model, k) for k in ("_n_calls", "exploration_rate") if hasattr(model, k)},
        }
        synced_write(directory / "state.json", json.dumps(state))

    def restore(self, directory: Path) -> None:
        """Load a checkpoint into this freshly built model, its envs and core (the envs are reset
        first so that their wrappers accept steps, then overwritten)."""

        model = self.model
        state = json.loads(read_text(directory / "state.json"))
        if state.get("version") != CHECKPOINT_VERSION:
            raise ValueError(
                f"{directory}: checkpoint version {state.get('version')!r}, this necsa reads {CHECKPOINT_VERSION}"
            )
        blob = load_torch(directory / "model.pt")
        load_torch_state(model, blob)
        arrays = load_npz(directory / "buffer.npz")
        model._last_obs = arrays.pop("last_obs")
        model._last_original_obs = arrays.pop("last_original_obs", None)
        env_arrays = {k.split("/", 1)[1]: arrays.pop(k) for k in [k for k in arrays if k.startswith("env/")]}
        eval_arrays = {k.split("/", 1)[1]: arrays.pop(k) for k in [k for k in arrays if k.startswith("eval_env/")]}
        model._last_episode_starts = np.zeros(model.n_envs, dtype=bool)
        _restore_buffer(model.replay_buffer, arrays, state["buffer"]["pos"], state["buffer"]["full"])
        self.method.restore(directory)
        model.num_timesteps = state["num_timesteps"]
        model._episode_num = state["episode_num"]
        model._n_updates = state["n_updates"]
        model._current_progress_remaining = state["progress_remaining"]
        model.ep_info_buffer = deque(state["ep_info_buffer"], maxlen=model._stats_window_size)
        model.ep_success_buffer = deque(maxlen=model._stats_window_size)
        for k, v in state.get("algo", {}).items():
            setattr(model, k, v)
        self.env.reset()
        self.family.set_state(self.env, state["env"], env_arrays)
        self.family.set_state(self.eval_env, state["eval_env"], eval_arrays)
        set_global_rng_state(state["rng"])
        model.action_space.np_random.bit_generator.state = state["action_space_rng"]
        set_torch_rng_state(blob, self.model.device)
        self._resumed = True
