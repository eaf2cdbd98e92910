"""Adapters that put the NECSA core into RL libraries. Each imports its library only when used:

- :mod:`necsa.adapters.sb3`: ``NecsaReplayBuffer`` for Stable-Baselines3 off-policy algorithms;
- :mod:`necsa.adapters.gymnasium`: ``NecsaRewardWrapper`` for any library that takes a Gymnasium env.
"""
