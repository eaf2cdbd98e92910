"""NECSA: Neural Episodic Control with State Abstraction (Li et al., ICLR 2023).

The core (:class:`Necsa`) is numpy only; adapters for Gymnasium, Stable-Baselines3 and Tianshou
live in :mod:`necsa.adapters` and import their library only when used.
"""

from necsa.core import EpisodeStream, EpisodicMemory, GridAbstraction, Necsa, NecsaConfig, Revision

__version__ = "0.1.0"

__all__ = ["EpisodeStream", "EpisodicMemory", "GridAbstraction", "Necsa", "NecsaConfig", "Revision", "__version__"]
