"""Methods: what changes a backbone's learning, one file each (rows of :mod:`necsa.experiments.registry`).

- ``base.py``: :class:`~necsa.experiments.methods.base.Method`, the interface, which is itself the
  plain backbone (``--method none``);
- ``necsa.py``: NECSA (this project; SPEC), with its per-task presets in ``presets.py``;
- ``necsa_critic.py``: NECSA's pattern memory in the critic's loss, as EMAC uses its own;
- ``emac.py``: EMAC (Kuznetsov & Filchenkov, IJCAI 2021), as its authors' code runs it;
- ``gem.py``: GEM (Hu et al., ICML 2021), as its authors' code runs it.
"""
