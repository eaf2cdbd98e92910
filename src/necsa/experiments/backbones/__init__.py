"""Backbones: the learners a method runs on, one file each (rows of :mod:`necsa.experiments.registry`).

- ``sb3.py``: Stable-Baselines3's TD3 and DDPG (MuJoCo) and DQN (Atari), with NECSA's replay buffer;
- ``learners.py``: SB3's TD3 and DDPG with the hooks where a method changes the critic's target or loss;
- ``rainbow.py``: Tianshou's Rainbow on Atari;
- ``drqv2.py``: DrQ-v2 on DMControl pixels.
"""
