"""The method interface; :class:`Method` itself is the plain backbone (``--method none``).

A run builds its method once, ``Method(config, env)`` (``env``: a probe of the task for state-vector
backbones, None for pixel ones), and hands it to the backbone and the run layer, which call:

- when the learner is built: :meth:`Method.sb3_buffer` (the replay buffer class and its arguments),
  :meth:`Method.learner_hooks` (how the critic's target and loss change; None: SB3's own) or
  :meth:`Method.sb3_learner` (a learner of its own: GEM's), then :meth:`Method.attach` with the
  built model;
- when a DQN agent acts (training and evaluation): :meth:`Method.act_values`, the values it takes
  the argmax of;
- as it trains: :meth:`Method.pop_episodes` (when :attr:`Method.logs_episodes`: the method's buffer
  reports finished episodes, with its diagnostics; otherwise the backbone logs them from the env),
  :meth:`Method.progress` (the progress bar's extra fields), :meth:`Method.scalars` (TensorBoard),
  :meth:`Method.advanced` after each chunk of stored steps;
- in checkpoints: :meth:`Method.save` / :meth:`Method.restore` for the method's state outside the
  backbone's (NECSA's memory); state kept in the replay buffer goes with the buffer;
- at the end: :meth:`Method.finish` (files for the run directory, fields for ``summary.json``).

Pixel backbones with buffers of their own ask the method for the same things in their terms:
Rainbow (Tianshou) for its replay buffer, :meth:`Method.tianshou_buffer`; DrQ-v2, which keeps each
explored step's features when :attr:`Method.step_features` and hands every finished episode to
:meth:`Method.revise_episode` (its rewards as training sees them, and the episode's log record).
No backbone reads a method's internals.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

if TYPE_CHECKING:
    import numpy as np

    from necsa.adapters.record import EpisodeRecord
    from necsa.experiments.backbones.learners import LearnerHooks
    from necsa.experiments.config import TrainConfig

__all__ = ["BufferMemoryMethod", "Method"]


class Method:
    """The plain backbone: every hook does nothing (the base of every method)."""

    name: ClassVar[str] = "none"
    logs_episodes: ClassVar[bool] = False  # True: episodes come from pop_episodes, not from the env
    step_features: ClassVar[bool] = False  # True: DrQ-v2 keeps each explored step's features for revise_episode

    def __init__(self, config: TrainConfig, env: Any = None) -> None:
        self.config = config

    def record(self) -> dict[str, Any]:
        """Fields the run's ``config.json`` gains (NECSA: the core's settings)."""
        return {}

    def sb3_buffer(self) -> tuple[type | None, dict[str, Any]]:
        """The SB3 replay buffer class and its keyword arguments; ``(None, {})``: SB3's own."""
        return None, {}

    def sb3_learner(self) -> tuple[type, dict[str, Any]] | None:
        """A learner class replacing SB3's TD3 and its extra arguments (``policy``: the policy class,
        ``policy_kwargs``); None: the hooked TD3/DDPG of ``learners.py``."""
        return None

    def learner_hooks(self) -> LearnerHooks | None:
        """How the critic's target and loss change (TD3, DDPG); None: SB3's TD3/DDPG unchanged."""
        return None

    def act_values(self, features: Any, q_values: Any) -> Any:
        """The action values a DQN agent acts on (greedy in training, where epsilon does not explore,
        and in evaluation): ``q_values`` (B, actions) from the Q-network's head over ``features``
        (B, d), the features extractor's output (on Atari NatureCNN's 512 units). The default acts
        on the Q-network's own values; a method that mixes in a memory's (EVA) returns its own, of
        the same shape. Targets and losses never see it."""
        return q_values

    def tianshou_buffer(self, size: int, trunk: Any, obs_shape: tuple[int, ...], **kwargs: Any) -> Any:
        """Rainbow's replay buffer: Tianshou's prioritized one with ``kwargs`` (alpha, beta, ...).
        ``trunk`` is the Q-network's convolutional trunk (observations of ``obs_shape``), for a method
        that abstracts its features."""
        from tianshou.data import PrioritizedReplayBuffer

        return PrioritizedReplayBuffer(size, **kwargs)

    def revise_episode(
        self, features: np.ndarray | None, rewards: np.ndarray
    ) -> tuple[np.ndarray, EpisodeRecord] | None:
        """DrQ-v2: an episode ended with these env ``rewards`` (and, when :attr:`step_features`, the
        features of its steps as the agent acted). Return the rewards training should see and the
        episode's log record; None: the rewards stay, and the backbone logs the episode itself."""
        return None

    def attach(self, model: Any) -> None:
        """Called once with the built SB3 model (features, value functions, counters)."""

    def pop_episodes(self, buffer: Any) -> list[EpisodeRecord]:
        """The episodes the method's buffer finished since the last call (when :attr:`logs_episodes`)."""
        return []

    def progress(self) -> dict[str, Any]:
        """Extra fields for the progress bar."""
        return {}

    def scalars(self, row: dict[str, Any]) -> dict[str, float]:
        """TensorBoard scalars of one logged episode row."""
        return {}

    def advanced(self, run_dir: Path, state: dict[str, Any]) -> None:
        """After each chunk of env steps is stored (``state``: the run's bookkeeping, checkpointed)."""

    def save(self, directory: Path) -> None:
        """Write the method's own state into a checkpoint directory (safe formats)."""

    def restore(self, directory: Path) -> None:
        """Read what :meth:`save` wrote."""

    def finish(self, run_dir: Path) -> dict[str, Any]:
        """Write the method's final files into the run directory; return fields for ``summary.json``
        (none for the plain backbone: a field such as ``patterns`` belongs to a method that has them)."""
        return {}


class BufferMemoryMethod(Method):
    """A method whose memory is its replay buffer's entries (EMAC, GEM): a state-vector task, the
    buffer kept from :meth:`attach`, its size on the progress bar and in ``summary.json``."""

    def __init__(self, config: TrainConfig, env: Any = None) -> None:
        super().__init__(config, env)
        if env is None:
            raise ValueError(f"--method {self.name} needs a state-vector task (MuJoCo)")
        self.buffer: Any = None

    def attach(self, model: Any) -> None:
        self.buffer = model.replay_buffer

    def progress(self) -> dict[str, Any]:
        return {"memory": self.buffer.size if self.buffer is not None else 0}

    def finish(self, run_dir: Path) -> dict[str, Any]:
        return {"memory": int(self.buffer.size)}
