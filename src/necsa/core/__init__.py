"""The framework-agnostic NECSA core (numpy only): see SPEC sections 1-7."""

from necsa.core.abstraction import GridAbstraction, projected_bounds, truncated_gaussian_projection
from necsa.core.hashing import mix64, pattern_keys
from necsa.core.memory import EpisodicMemory, MemoryState
from necsa.core.necsa import FORMAT_VERSION, Necsa, NecsaConfig, Revision
from necsa.core.stream import EpisodeStream, FinishedEpisode

__all__ = [
    "FORMAT_VERSION",
    "EpisodeStream",
    "EpisodicMemory",
    "FinishedEpisode",
    "GridAbstraction",
    "MemoryState",
    "Necsa",
    "NecsaConfig",
    "Revision",
    "mix64",
    "pattern_keys",
    "projected_bounds",
    "truncated_gaussian_projection",
]
