"""Fault injection for tests/test_ray_backend.py, outside lowdim: a Ray worker whose
``runtime_env`` puts this folder on ``PYTHONPATH`` imports it at start-up. With
``LOWDIM_TEST_DIE_ONCE = {"run": RUN_FOLDER, "marker": FILE}`` (JSON) in its environment, the
training of that run folder kills its own worker process (``os._exit(1)``) right after its
first checkpoint, once: the first worker to create ``marker`` dies."""

import json
import os
from pathlib import Path

_FAULT = os.environ.get("LOWDIM_TEST_DIE_ONCE")

if _FAULT:
    import lowdim.run as _training

    _fault = json.loads(_FAULT)
    _train = _training.train

    def _train_that_dies_once(config, out=None, **kwargs):
        if out is None or Path(out).resolve() != Path(_fault["run"]).resolve():
            return _train(config, out, **kwargs)

        def on_epoch(state, row):
            # After the first checkpoint past epoch 0 and before the last epoch: mid-task.
            if config.checkpoint_every <= state.epoch < config.epochs:
                try:
                    fd = os.open(_fault["marker"], os.O_CREAT | os.O_EXCL | os.O_WRONLY)
                except FileExistsError:
                    return
                os.close(fd)
                os._exit(1)

        return _train(config, out, **kwargs, on_epoch=on_epoch)

    _training.train = _train_that_dies_once

# Only one sitecustomize is imported: under ``pytest --fp-jitter`` this one stands first on
# PYTHONPATH, so it starts the jitter one too (as tests/conftest.py does in the test process).
_JITTER = Path(__file__).resolve().parent.parent / "fp_jitter" / "sitecustomize.py"
if os.environ.get("LOWDIM_TEST_FP_JITTER") == "1" and _JITTER.is_file():
    import importlib.util

    _spec = importlib.util.spec_from_file_location("lowdim_tests_fp_jitter", _JITTER)
    _module = importlib.util.module_from_spec(_spec)
    _spec.loader.exec_module(_module)
