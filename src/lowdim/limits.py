"""The largest count or size lowdim accepts for each parameter a user types, in one table.

Every count a command-line option or a ``lowdim reproduce`` config key gives (directions,
episodes, steps, pushes, cells, Monte Carlo episodes, seeds, ...) is checked against its bound
here before any work, by the library function that uses it, so the CLI and the TOML config
refuse the same values with the same rule. The bounds are far above any experiment (the paper's
values are in brackets) and low enough that no single value can ask for unbounded memory or
time; what several counts need together (an epoch's states, a batch of simulations) is then
checked against the memory available (:func:`lowdim._io.check_fits_in_memory`).

It also declares the :class:`~lowdim.params.Rule` of the counts no one module owns (seeds,
threads, epochs, checkpoints; Algorithm 2's ``d0``); the others are declared beside the code
that uses them (:mod:`lowdim.params` lists where).

Pure Python, no imports from the rest of lowdim but :mod:`lowdim.params`: the config parser
uses it without loading MuJoCo.
"""

from __future__ import annotations

from typing import Any

from lowdim.params import Rule
from lowdim.params import short_int as short_int  # re-exported: lowdim.run uses it

MAX_SEED = 2**31 - 1
"""Seeds (training, evaluation, robustness, mesh analysis): ``results.csv`` and the report keep
seeds and episode indices as whole numbers from 0 to 2**31 - 1 (int32, as other tools read
them), so a larger one would be trained and then refused by ``lowdim report``."""

MAX_EPOCHS = 1_000_000
"""ARS epochs of one run [paper 750 + 250]."""

MAX_DIRECTIONS = 100_000
"""ARS directions N, 2N simulations an epoch [paper 50, authors 60]."""

MAX_ARS_NOISE = 1e6
"""ARS exploration noise sigma [0.025]: the weights are theta +- sigma * delta with standard
normal delta, so a sigma near 1e308 makes them infinite in the first epoch (a run that then
failed naming no key); 1e6 is far above any use and keeps them finite. (The step size has no
bound: an absurd one diverges in the first epoch, and training says so.)"""

MAX_ROLLOUT_STEPS = 1_000_000
"""Steps of one training rollout [1000]."""

MAX_EPISODES = 1_000_000
"""Rollouts of one evaluation or robustness probe, simulated as one batch [5, 10]."""

MAX_STEPS = 10_000_000
"""Steps of one evaluation or robustness rollout [10,000]."""

MAX_PROBES = 1_000
"""Levels a robustness calibration tries [12]."""

MAX_PUSHES = 1_024
"""Push directions K of a mesh analysis [8]: every mesh sample is expanded K times."""

MAX_CELLS = 10_000_000
"""Cap on a mesh's cells [20,000]."""

MAX_SAMPLES_PER_CELL = 1_024
"""States kept and expanded per mesh cell [1-16]: an unbounded value would let one option ask
for unbounded memory and time."""

MAX_REFINE_ROUNDS = 1_000
"""Occupation-weighted refinement rounds of one mesh [10]: each round re-expands up to
``samples_per_cell`` states of every cell."""

MAX_MIN_FAILURES = 1_000_000
"""Failures a mesh's rows must cover (counted transitions / MFPT) before its refinement
stops [50]."""

MAX_MESH_TRANSITIONS = 1_000_000_000
"""Step-map evaluations of one mesh [400,000 while it seeks failures]."""

MAX_MC_EPISODES = 1_000_000
"""Monte Carlo episodes of a mesh analysis [200]."""

MAX_MC_MAX_STEPS = 1_000_000
"""Monte Carlo censoring, section steps per episode [2000]."""

MAX_THREADS = 4_096
"""Simulation threads."""

MIN_BOX_SIZE = 1e-6
"""Smallest mesh box size, in policy-normalised units [1.4-2]: far below it a box holds at most
one state of any run (and a box key round(s / d) leaves the integers), so the mesh is all
distinct samples, not a mesh."""

MIN_MESH_D0 = 1e-12
"""The smallest initial box size of Algorithm 2 (profile switch ``mesh_d0``) [paper 1e-2, authors
1e-6]: below it the keys of normalised states overflow float64 (``5e-324`` fails the first
evaluation) and the search would spend hundreds of sizes growing back to one box."""

MAX_RESULT_MAGNITUDE = 1e150
"""Largest magnitude of a level or value in a rows file or ``results.csv``: lowdim's own are far
below (returns about 1e4), and sums of squares of up to a million such values stay finite, so
the report's means and intervals never overflow (values near 1.8e308 gave ``inf +- inf``)."""

MAX_CONFIG_KEY_PARTS = 32
"""Parts of one dotted TOML key (``a.b.c`` has 3) in a ``lowdim reproduce`` config [at most 3]:
Python's TOML reader takes time quadratic in a key's parts (one 50,000-part key in 100 kB took
35-94 s to refuse), so longer keys are refused before the file is parsed."""


# ------------------------------------------------------------------------- shared rules

SEED = Rule(
    "seed",
    int,
    low=0,
    limit=MAX_SEED,
    meaning="random seed (numpy seeds are >= 0; results.csv keeps them as int32)",
)
THREADS = Rule("threads", int, low=1, limit=MAX_THREADS, meaning="simulation threads")
EPOCHS = Rule("epochs", int, low=0, limit=MAX_EPOCHS, meaning="ARS epochs of a training run")
CHECKPOINT_EVERY = Rule(
    "checkpoint_every", int, low=1, limit=MAX_EPOCHS, meaning="epochs between checkpoints"
)
D0 = Rule(
    "d0",
    float,
    low=MIN_MESH_D0,
    meaning="Algorithm 2's first box size (paper 1e-2, authors 1e-6)",
)


def check_count(value: Any, what: str, low: int, high: int) -> int:
    """``value`` as an int in ``[low, high]``, or a :class:`~lowdim.params.ParamError`
    naming ``what`` (a count with no rule of its own)."""
    return Rule(what, int, low=low, limit=high).check(value)
