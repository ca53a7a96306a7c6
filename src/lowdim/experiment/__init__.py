"""The paper's experiment as one grid (issue 9): a TOML config, its stages, a results store.

``lowdim reproduce`` reads a config (:mod:`lowdim.experiment.config`), expands it into training
runs and evaluations with their dependencies (:mod:`lowdim.experiment.grid`), runs what is not
finished yet (on this machine, :mod:`lowdim.experiment.local`, or on a Ray cluster,
:mod:`lowdim.experiment.ray_backend`) and keeps every result in one store
(:mod:`lowdim.experiment.store`), from which ``lowdim report`` (:mod:`lowdim.report`) writes the
paper's tables and figures without running anything.
"""
