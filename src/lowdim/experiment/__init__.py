"""The paper's experiment as one grid: a TOML config, its tasks, a results store.

``lowdim reproduce`` reads a config (:mod:`lowdim.experiment.config`), expands it into tasks with
their dependencies (:mod:`lowdim.experiment.grid`; each task, :mod:`lowdim.experiment.stages`,
knows whether it is done and how to run itself), and one pass
(:mod:`lowdim.experiment.scheduler`) runs what is not finished yet, on this machine
(:mod:`lowdim.experiment.local`) or on a Ray cluster (:mod:`lowdim.experiment.ray_backend`,
:mod:`lowdim.experiment.ray_cluster`). Every result is kept in one store
(:mod:`lowdim.experiment.store`), from which ``lowdim report`` (:mod:`lowdim.report`) writes the
paper's tables and figures without running anything.
"""
