"""DrQ-v2 (Yarats et al. 2021, facebookresearch/drqv2) on DMControl pixels, with NECSA in hidden mode.

Read top to bottom, in the CleanRL manner: the networks (the 4-layer conv encoder, the actor and the
twin critics, each with a Linear + LayerNorm + Tanh trunk to 50 features and 1024-unit layers) ->
random-shift augmentation -> the truncated normal -> the replay buffer (each observation's newest
frame stored once, stacks rebuilt at sampling, n-step returns computed from the stored rewards, so
NECSA's revised rewards enter them) -> the backbone: act, update, evaluate, checkpoint.

As the authors' code: observations are 3 stacked 84x84 RGB frames with action repeat 2 (``dmc.py``);
``config.steps`` and every step count here are env *frames*. 4000 seed frames of uniform random
actions; then one update every ``train_freq`` frames (the authors' ``update_every_steps: 2`` counts
agent steps, so 4 frames) of batch 256: the critic's loss is the squared error of both Q heads to
``r_n + gamma^n min Q'(s_n, a')`` with ``a'`` drawn with std clipped to 0.3, and it trains the encoder;
the actor maximises ``min(Q1, Q2)`` on detached features; the critic target moves by tau 0.01; Adam
lr 1e-4 for all three. Exploration std decays linearly from 1.0 to 0.1 over ``exploration_steps``
frames. Evaluation uses the mean action.

NECSA (SPEC 1, 8): at every step the actor trunk's 50 features (LayerNorm + Tanh, in [-1, 1]) of
the observation are kept as the agent acts (no augmentation; the network of that moment, which
changes about 250 times within an episode), as the authors' fork takes them; when the episode ends
the core (by the presets: the fork's U(-1, 1) projection to 24 with signed-column-sum bounds, grid
5, m = 3, epsilon 1.0) revises the episode's stored rewards in place.

A checkpoint holds the networks, optimizers, the filled part of the buffer, both envs' physics
(``mj_getState``), task RNGs and frame stacks, and the torch and sampling RNG states: a killed run
resumes bit for bit.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from necsa.adapters.record import EpisodeRecord
from necsa.experiments.checkpoint import load_npz, load_torch, set_torch_rng_state, torch_rng_state
from necsa.experiments.envs.dmc import ACTION_REPEAT, FRAMES, dmc_state, make_dmc_env, set_dmc_state
from necsa.io import atomic_write, read_text, synced_write

if TYPE_CHECKING:
    from necsa.experiments.config import TrainConfig
    from necsa.experiments.methods.base import Method
    from necsa.experiments.run import Run

__all__ = [
    "FEATURE_DIM",
    "Actor",
    "Critic",
    "DrQv2Backbone",
    "Encoder",
    "FrameReplayBuffer",
    "TruncatedNormal",
    "random_shift",
]

FEATURE_DIM, HIDDEN_DIM = 50, 1024
STD_START, STD_END, STD_CLIP, SHIFT_PAD = 1.0, 0.1, 0.3, 4


# ----------------------------------------------------------------------------------------- networks
def _init(m: nn.Module) -> None:
    """The authors' init: orthogonal weights (gain sqrt 2 for convolutions), zero biases."""
    if isinstance(m, nn.Linear):
        nn.init.orthogonal_(m.weight.data)
        m.bias.data.fill_(0.0)
    elif isinstance(m, nn.Conv2d):
        nn.init.orthogonal_(m.weight.data, nn.init.calculate_gain("relu"))
        m.bias.data.fill_(0.0)


class Encoder(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.repr_dim = 32 * 35 * 35
        self.convnet = nn.Sequential(
            nn.Conv2d(channels, 32, 3, stride=2), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=1), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=1), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=1), nn.ReLU(),
        )  # fmt: skip
        self.apply(_init)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.convnet(obs / 255.0 - 0.5).flatten(1)


def _trunk(repr_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(repr_dim, FEATURE_DIM), nn.LayerNorm(FEATURE_DIM), nn.Tanh())


def _mlp(n_in: int, n_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, HIDDEN_DIM), nn.ReLU(inplace=True), nn.Linear(HIDDEN_DIM, HIDDEN_DIM),
                         nn.ReLU(inplace=True), nn.Linear(HIDDEN_DIM, n_out))  # fmt: skip


class Actor(nn.Module):
    def __init__(self, repr_dim: int, action_dim: int) -> None:
        super().__init__()
        self.trunk = _trunk(repr_dim)
        self.policy = _mlp(FEATURE_DIM, action_dim)
        self.apply(_init)

    def forward(self, h: torch.Tensor, std: float) -> TruncatedNormal:
        return self.dist(self.trunk(h), std)

    def dist(self, features: torch.Tensor, std: float) -> TruncatedNormal:
        """The action distribution from the trunk's features (what NECSA abstracts)."""
        mu = torch.tanh(self.policy(features))
        return TruncatedNormal(mu, torch.ones_like(mu) * std)


class Critic(nn.Module):
    def __init__(self, repr_dim: int, action_dim: int) -> None:
        super().__init__()
        self.trunk = _trunk(repr_dim)
        self.q1 = _mlp(FEATURE_DIM + action_dim, 1)
        self.q2 = _mlp(FEATURE_DIM + action_dim, 1)
        self.apply(_init)

    def forward(self, h: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([self.trunk(h), action], dim=-1)
        return self.q1(x), self.q2(x)


def random_shift(x: torch.Tensor, pad: int = SHIFT_PAD) -> torch.Tensor:
    """DrQ's augmentation: pad by replication, then shift each image by up to ``pad`` pixels (bilinear)."""
    n, _, h, w = x.shape
    if h != w:
        raise ValueError(f"random_shift needs square images, got {h}x{w}")
    x = F.pad(x, (pad,) * 4, "replicate")
    eps = 1.0 / (h + 2 * pad)
    arange = torch.linspace(-1.0 + eps, 1.0 - eps, h + 2 * pad, device=x.device, dtype=x.dtype)[:h]
    arange = arange.unsqueeze(0).repeat(h, 1).unsqueeze(2)
    base = torch.cat([arange, arange.transpose(1, 0)], dim=2).unsqueeze(0).repeat(n, 1, 1, 1)
    shift = torch.randint(0, 2 * pad + 1, size=(n, 1, 1, 2), device=x.device, dtype=x.dtype) * (2.0 / (h + 2 * pad))
    return F.grid_sample(x, base + shift, padding_mode="zeros", align_corners=False)


class TruncatedNormal(torch.distributions.Normal):
    """A normal distribution whose samples are clamped into (-1, 1), gradients passing straight through."""

    def _clamp(self, x: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
        clamped = torch.clamp(x, -1.0 + eps, 1.0 - eps)
        return x - x.detach() + clamped.detach()

    def sample(self, clip: float | None = None, sample_shape=torch.Size()) -> torch.Tensor:  # noqa: B008
        shape = self._extended_shape(sample_shape)
        noise = torch.randn(shape, dtype=self.loc.dtype, device=self.loc.device) * self.scale
        if clip is not None:
            noise = torch.clamp(noise, -clip, clip)
        return self._clamp(self.loc + noise)


# ----------------------------------------------------------------------------------------- replay
class FrameReplayBuffer:
    """A ring of observations, each stored as its newest frame; the stack of ``FRAMES`` is rebuilt
    from the slots before it in the same episode (the first frame repeated at an episode's start).

    Slot ``s`` holds an observation and, once the next one is added, the transition out of it
    (action, reward, terminal). ``raw_reward`` keeps the env's rewards; ``reward`` is what training
    sees (NECSA's revision when it is on).
    """

    FIELDS = ("frame", "action", "reward", "raw_reward", "terminal", "has_next", "episode", "t")

    def __init__(self, capacity: int, frame_shape: tuple[int, ...], action_dim: int) -> None:
        self.capacity = capacity
        self.frame = np.zeros((capacity, *frame_shape), dtype=np.uint8)  # pages are touched as they fill
        self.action = np.zeros((capacity, action_dim), dtype=np.float32)
        self.reward = np.zeros(capacity, dtype=np.float32)
        self.raw_reward = np.zeros(capacity, dtype=np.float32)
        self.terminal = np.zeros(capacity, dtype=bool)
        self.has_next = np.zeros(capacity, dtype=bool)
        self.episode = np.full(capacity, -1, dtype=np.int64)
        self.t = np.zeros(capacity, dtype=np.int64)
        self.head = self.size = 0
        self.episodes = 0  # episodes started
        self.start_slot = 0  # the current episode's first slot

    def _write(self, frame: np.ndarray, t: int) -> None:
        s = self.head
        self.frame[s] = frame
        self.has_next[s] = False
        self.episode[s], self.t[s] = self.episodes - 1, t
        self.head = (s + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def start(self, obs: np.ndarray) -> None:
        """A new episode's first observation (a stack whose newest frame is stored)."""
        self.episodes += 1
        self.start_slot = self.head
        self._write(obs[-(obs.shape[0] // FRAMES) :], 0)

    def add(self, action: np.ndarray, reward: float, terminal: bool, next_obs: np.ndarray) -> None:
        """The transition out of the newest observation, and the observation it led to."""
        s = (self.head - 1) % self.capacity
        self.action[s], self.reward[s], self.raw_reward[s], self.terminal[s] = action, reward, reward, terminal
        self.has_next[s] = True
        self._write(next_obs[-(next_obs.shape[0] // FRAMES) :], int(self.t[s]) + 1)

    def episode_slots(self) -> np.ndarray:
        """The slots of the current episode's observations that have a transition out of them."""
        n = int(self.t[(self.head - 1) % self.capacity])
        return (self.start_slot + np.arange(n)) % self.capacity

    def stacks(self, slots: np.ndarray) -> np.ndarray:
        """The stacked observations at ``slots``: ``(len(slots), FRAMES * C, H, W)`` uint8."""
        parts = [self.frame[(slots - np.minimum(j, self.t[slots])) % self.capacity] for j in range(FRAMES - 1, -1, -1)]
        return np.concatenate(parts, axis=1)

    def _valid(self, s: np.ndarray, n: int) -> np.ndarray:
        cap, ep = self.capacity, self.episode[s]
        ok = (ep >= 0) & (self.episode[(s + n) % cap] == ep) & (self.t[(s + n) % cap] == self.t[s] + n)
        ok &= self.episode[(s - np.minimum(FRAMES - 1, self.t[s])) % cap] == ep  # the stack is still stored
        for k in range(n):
            ok &= self.has_next[(s + k) % cap]
        return ok

    def sample(self, batch: int, n: int, gamma: float, rng: np.random.Generator):
        """``batch`` n-step transitions, uniformly among those whose n steps lie in one stored episode:
        observation stacks, actions, ``sum_k gamma^k r_k``, ``gamma^n`` (0 after a terminal), next stacks."""
        s = rng.integers(0, self.size, batch)
        for _ in range(1000):
            bad = ~self._valid(s, n)
            if not bad.any():
                break
            s[bad] = rng.integers(0, self.size, int(bad.sum()))
        else:
            raise RuntimeError(  # TrainConfig checks --learning-starts against --n-steps: a bug if reached
                "the replay buffer holds no complete n-step transition"
            )
        cap = self.capacity
        steps = (s[:, None] + np.arange(n)) % cap
        reward = (self.reward[steps] * gamma ** np.arange(n, dtype=np.float32)).sum(axis=1)
        discount = np.where(self.terminal[steps].any(axis=1), 0.0, gamma**n).astype(np.float32)
        return self.stacks(s), self.action[s], reward.astype(np.float32), discount, self.stacks((s + n) % cap)

    def state(self) -> tuple[dict, dict[str, np.ndarray]]:
        n = self.size
        order = (self.head - n + np.arange(n)) % self.capacity  # oldest first
        arrays = {f"buffer/{k}": getattr(self, k)[order] for k in self.FIELDS}
        start = int((self.start_slot - self.head) % self.capacity)
        return {"size": n, "episodes": self.episodes, "start": start}, arrays

    def restore(self, values: dict, arrays: dict[str, np.ndarray]) -> None:
        n = values["size"]
        for k in self.FIELDS:
            getattr(self, k)[:n] = arrays[f"buffer/{k}"]
        self.size, self.head, self.episodes = n, n % self.capacity, values["episodes"]
        self.start_slot = (self.head + values["start"]) % self.capacity


# ----------------------------------------------------------------------------------------- the backbone
def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: torch sees no CUDA device here; use --device cpu or auto")
    return torch.device(name)


class DrQv2Backbone:
    """DrQ-v2 (see the module docstring); ``step`` counts env frames."""

    unit: ClassVar[str] = "frame"

    def __init__(self, config: TrainConfig, method: Method, run_dir: Path) -> None:
        self.config, self.method = config, method
        self.keep_features = method.step_features  # NECSA abstracts each step's features as the agent acts
        self.device = _device(config.device)
        torch.manual_seed(config.seed)
        self.rng = np.random.default_rng(config.seed)
        self.env, self.eval_env = make_dmc_env(config.env), make_dmc_env(config.env)
        shape = self.env.observation_space.shape
        action_dim = int(np.prod(self.env.action_space.shape))
        self.encoder = Encoder(shape[0]).to(self.device)
        self.actor = Actor(self.encoder.repr_dim, action_dim).to(self.device)
        self.critic = Critic(self.encoder.repr_dim, action_dim).to(self.device)
        self.critic_target = Critic(self.encoder.repr_dim, action_dim).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        lr = config.backbone_settings.learning_rate
        self.opts = {name: torch.optim.Adam(getattr(self, name).parameters(), lr=lr)
                     for name in ("encoder", "actor", "critic")}  # fmt: skip
        self.buffer = FrameReplayBuffer(
            config.backbone_settings.buffer_size, (shape[0] // FRAMES, *shape[1:]), action_dim
        )
        self.step = 0
        self.obs: np.ndarray | None = None
        self.episode_return, self.episode_length = 0.0, 0
        self.episode_features: list[np.ndarray] = []  # the open episode's act-time features (NECSA)
        self.eval_env.reset(seed=config.seed + 10_000)

    # ------------------------------------------------------------------ acting and learning
    def std(self) -> float:
        frac = min(1.0, self.step / max(1, self.config.backbone_settings.exploration_steps))
        return STD_START + frac * (STD_END - STD_START)

    def _tensor(self, stacks: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(stacks, device=self.device).float()

    @torch.no_grad()
    def act(self, obs: np.ndarray, explore: bool) -> np.ndarray:
        features = self.actor.trunk(self.encoder(self._tensor(obs[None])))
        if explore and self.keep_features:
            self.episode_features.append(features[0].cpu().numpy().astype(np.float64))
        dist = self.actor.dist(features, self.std())
        if not explore:
            action = dist.mean
        else:
            action = dist.sample()
            if self.step < self.config.backbone_settings.learning_starts:
                action.uniform_(-1.0, 1.0)
        return action.cpu().numpy()[0]

    def update(self) -> dict[str, float]:
        """One update of the critic (and encoder), the actor and the target critic; its diagnostics."""
        c = self.config.backbone_settings
        obs, action, reward, discount, next_obs = self.buffer.sample(c.batch_size, c.n_steps, c.gamma, self.rng)
        obs, next_obs = random_shift(self._tensor(obs)), random_shift(self._tensor(next_obs))
        action = torch.as_tensor(action, device=self.device)
        reward, discount = (torch.as_tensor(a, device=self.device)[:, None] for a in (reward, discount))
        h = self.encoder(obs)
        with torch.no_grad():
            h_next = self.encoder(next_obs)
            next_action = self.actor(h_next, self.std()).sample(clip=STD_CLIP)
            target = reward + discount * torch.min(*self.critic_target(h_next, next_action))
        q1, q2 = self.critic(h, action)
        critic_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.opts["encoder"].zero_grad(set_to_none=True)
        self.opts["critic"].zero_grad(set_to_none=True)
        critic_loss.backward()
        self.opts["critic"].step()
        self.opts["encoder"].step()
        h = h.detach()
        actor_loss = -torch.min(*self.critic(h, self.actor(h, self.std()).sample(clip=STD_CLIP))).mean()
        self.opts["actor"].zero_grad(set_to_none=True)
        actor_loss.backward()
        self.opts["actor"].step()
        with torch.no_grad():
            for p, tp in zip(self.critic.parameters(), self.critic_target.parameters(), strict=True):
                tp.data.lerp_(p.data, c.tau)
        values = torch.stack([critic_loss, actor_loss, q1.mean(), target.mean()]).detach().tolist()  # one GPU sync
        return dict(zip(("critic_loss", "actor_loss", "q_values", "target_q"), values, strict=True))

    @torch.no_grad()
    def features(self, stacks: np.ndarray, batch: int = 256) -> np.ndarray:
        """The actor trunk's features (LayerNorm + Tanh: 50 values in [-1, 1]) of observation stacks."""
        chunks = (stacks[i : i + batch] for i in range(0, len(stacks), batch))
        out = [self.actor.trunk(self.encoder(self._tensor(chunk))) for chunk in chunks]
        return torch.cat(out).cpu().numpy().astype(np.float64)

    def _end_episode(self, run: Run) -> None:
        buf = self.buffer
        slots = buf.episode_slots()
        x = None
        if self.keep_features:
            x = self.episode_features
            if len(x) < len(slots):  # resumed from a checkpoint that did not keep them: the first steps now
                x = [*self.features(buf.stacks(slots[: len(slots) - len(x)])), *x]
            x = np.stack(x)
            self.episode_features = []
        revised = self.method.revise_episode(x, buf.raw_reward[slots].astype(np.float64))
        if revised is None:
            record = EpisodeRecord.plain(self.episode_return, self.episode_length)
        else:
            rewards, record = revised
            rewards = np.asarray(rewards, dtype=np.float64)
            if rewards.shape != slots.shape or not np.isfinite(rewards).all():
                raise ValueError(f"--method {self.config.method}: revise_episode must return one finite reward per "
                                 f"step of the episode ({slots.size}), got {rewards.shape} with "
                                 f"{int((~np.isfinite(rewards)).sum())} not finite")  # fmt: skip
            buf.reward[slots] = rewards
        run.episode(dict(record.to_dict(), step=self.step))
        self.episode_return, self.episode_length = 0.0, 0

    def train(self, run: Run) -> None:
        c, b = self.config, self.config.backbone_settings
        if self.obs is None:
            self.obs, _ = self.env.reset(seed=c.seed)
            self.buffer.start(self.obs)
        while self.step < c.steps:
            action = self.act(self.obs, explore=True)
            if self.step >= b.learning_starts and self.step % b.train_freq == 0:
                run.learned(self.update(), self.step)
            self.obs, reward, terminated, truncated, _ = self.env.step(action)
            self.buffer.add(action, reward, terminated, self.obs)
            self.step += ACTION_REPEAT
            self.episode_return += float(reward)
            self.episode_length += 1
            if terminated or truncated:
                self._end_episode(run)
                self.obs, _ = self.env.reset()
                self.buffer.start(self.obs)
            run.advanced(self.step)

    def evaluate(self, episodes: int) -> np.ndarray:
        returns = []
        for _ in range(episodes):
            obs, _ = self.eval_env.reset()
            done, g = False, 0.0
            while not done:
                obs, r, terminated, truncated, _ = self.eval_env.step(self.act(obs, explore=False))
                g += float(r)
                done = terminated or truncated
            returns.append(g)
        return np.asarray(returns)

    # ------------------------------------------------------------------ checkpoints
    def _modules(self) -> dict[str, nn.Module]:
        names = ("encoder", "actor", "critic", "critic_target")
        return {name: getattr(self, name) for name in names}

    def save_policy(self, path: Path) -> None:
        flat = {f"{name}.{k}": v for name, m in self._modules().items() for k, v in m.state_dict().items()}
        atomic_write(path, lambda f: torch.save(flat, f))

    def save(self, directory: Path) -> None:
        blob = {f"net/{k}": m.state_dict() for k, m in self._modules().items()}
        blob.update({f"opt/{k}": o.state_dict() for k, o in self.opts.items()})
        blob.update(torch_rng_state(self.device))
        synced_write(directory / "model.pt", lambda f: torch.save(blob, f))
        values, arrays = self.buffer.state()
        env_values, env_arrays = dmc_state(self.env)
        eval_values, eval_arrays = dmc_state(self.eval_env)
        arrays.update({f"env/{k}": v for k, v in env_arrays.items()})
        arrays.update({f"eval_env/{k}": v for k, v in eval_arrays.items()})
        arrays["obs"] = self.obs
        if self.keep_features:
            arrays["episode_features"] = np.array(self.episode_features, dtype=np.float64).reshape(-1, FEATURE_DIM)
        synced_write(directory / "buffer.npz", lambda f: np.savez(f, **arrays))
        self.method.save(directory)
        state = {
            "step": self.step,
            "buffer": values,
            "env": env_values,
            "eval_env": eval_values,
            "episode": [self.episode_return, self.episode_length],
            "sample_rng": self.rng.bit_generator.state,
        }
        synced_write(directory / "state.json", json.dumps(state))

    def restore(self, directory: Path) -> None:
        state = json.loads(read_text(directory / "state.json"))
        blob = load_torch(directory / "model.pt", map_location=self.device)
        for k, m in self._modules().items():
            m.load_state_dict(blob[f"net/{k}"])
        for k, o in self.opts.items():
            o.load_state_dict(blob[f"opt/{k}"])
        arrays = load_npz(directory / "buffer.npz")
        self.buffer.restore(state["buffer"], arrays)
        self.env.reset()
        for env, prefix in ((self.env, "env"), (self.eval_env, "eval_env")):
            mine = {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith(prefix + "/")}
            set_dmc_state(env, state[prefix], mine)
        self.obs = arrays["obs"]
        self.method.restore(directory)
        if self.keep_features:
            self.episode_features = list(arrays.get("episode_features", np.zeros((0, FEATURE_DIM))))
        self.episode_return, self.episode_length = state["episode"]
        self.rng.bit_generator.state = state["sample_rng"]
        set_torch_rng_state(blob, self.device)
        self.step = state["step"]
