"""lowdim: reinforcement learning of low fractional-dimensional trajectories.

Implements Gillen & Byl, "Explicitly Encouraging Low Fractional Dimensional Trajectories Via
Reinforcement Learning" (CoRL 2020). The estimators live in :mod:`lowdim.dims` (pure NumPy),
the batched MuJoCo environments in :mod:`lowdim.envs`, and the learning method in
:mod:`lowdim.ars`.
"""

__version__ = "0.1.0"
