"""``hidden`` mode: the vectors NECSA abstracts come from the agent's own network (SPEC section 1).

Following the authors' Atari code, :class:`HiddenFeatures` puts a fixed random linear layer with a
sigmoid on top of the Q-network's convolutional trunk: 3136 conv features -> 64 values in [0, 1].
The core then projects them to 24 dimensions and grids them (``Necsa(zeros(64), ones(64),
projection_dim=24, grid=6)``).

The trunk is the learning network itself, so the features of a state drift as the network learns:
a pattern stored early may never be seen again later for the same states. This is the paper's
design (and a reason why its memory keeps growing); the random layer is fixed so that only the
trunk moves.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["HIDDEN_FEATURES", "HiddenFeatures"]

HIDDEN_FEATURES = 64  # the authors' Linear(3136, 64) + Sigmoid on the Q-network's trunk


class HiddenFeatures:
    """``x = sigmoid(W trunk(preprocess(obs)) + b)`` with a fixed random ``W`` and ``b``, batched.

    :param trunk: a torch module mapping a batch of preprocessed observations to flat features.
    :param in_dim: the trunk's output width (3136 for the Nature CNN on 84x84 frames).
    :param out_dim: features produced (64, as the authors).
    :param preprocess: maps a uint8 observation tensor to the trunk's input (default: float / 255).
    :param seed: draws ``W`` and ``b`` uniformly in ``[-1/sqrt(in_dim), 1/sqrt(in_dim)]`` (the
        default init of ``torch.nn.Linear``) from its own generator, not the global torch RNG.
    :param batch_size: observations per forward pass.
    """

    def __init__(
        self,
        trunk,
        in_dim: int,
        out_dim: int = 64,
        preprocess: Callable | None = None,
        seed: int = 0,
        batch_size: int = 512,
    ) -> None:
        import torch

        if in_dim < 1 or out_dim < 1 or batch_size < 1:
            raise ValueError("in_dim, out_dim and batch_size must be >= 1")
        g = torch.Generator().manual_seed(seed)
        bound = 1.0 / np.sqrt(in_dim)
        self.weight = (torch.rand(out_dim, in_dim, generator=g) * 2 - 1) * bound
        self.bias = (torch.rand(out_dim, generator=g) * 2 - 1) * bound
        self.trunk = trunk
        self.preprocess = preprocess or (lambda t: t.float() / 255.0)
        self.in_dim, self.out_dim, self.batch_size = in_dim, out_dim, batch_size

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        """Features ``(T, out_dim)`` in [0, 1] of a batch of observations ``(T, ...)``."""
        import torch

        out = np.empty((len(observations), self.out_dim))
        device = next(self.trunk.parameters()).device
        with torch.no_grad():
            for i in range(0, len(observations), self.batch_size):
                obs = torch.as_tensor(np.asarray(observations[i : i + self.batch_size]), device=device)
                h = self.trunk(self.preprocess(obs)).reshape(obs.shape[0], -1).cpu()
                if h.shape[1] != self.in_dim:
                    raise ValueError(
                        f"the trunk gives {h.shape[1]} features, HiddenFeatures was built for {self.in_dim}"
                    )
                out[i : i + obs.shape[0]] = torch.sigmoid(h @ self.weight.T + self.bias).double().numpy()
        return out
