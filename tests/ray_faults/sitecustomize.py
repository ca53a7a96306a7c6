"""Fault injection for the Ray tests, outside lowdim: a Ray worker whose ``runtime_env`` puts
this folder on ``PYTHONPATH`` imports it at start-up. With ``LOWDIM_TEST_FAULT =
{"run": RUN_FOLDER, "marker": FILE, "action": "die" | "hold", "seconds": S}`` (JSON) in its
environment, the training of that run folder, right after its first checkpoint past epoch 0 and
before its last epoch, writes ``{"node", "pid"}`` to ``marker`` and then kills its own worker
process (``die``: ``os._exit(1)``) or sleeps ``seconds`` (``hold``: the test removes its node
meanwhile), once: the first worker to claim the marker."""

import json
import os
import time
from pathlib import Path

_FAULT = os.environ.get("LOWDIM_TEST_FAULT")

if _FAULT:
    import lowdim.run as _training

    _fault = json.loads(_FAULT)
    _train = _training.train

    def _claim_once() -> bool:
        try:
            fd = os.open(_fault["marker"] + ".claim", os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return False  # the retry: train on
        os.close(fd)
        return True

    def _train_with_fault(config, out=None, **kwargs):
        if out is None or Path(out).resolve() != Path(_fault["run"]).resolve():
            return _train(config, out, **kwargs)

        def on_epoch(state, row):
            if not config.checkpoint_every <= state.epoch < config.epochs or not _claim_once():
                return
            import ray

            facts = {"node": ray.get_runtime_context().get_node_id(), "pid": os.getpid()}
            Path(_fault["marker"] + ".tmp").write_text(json.dumps(facts))
            os.replace(_fault["marker"] + ".tmp", _fault["marker"])
            if _fault["action"] == "die":
                os._exit(1)
            time.sleep(_fault["seconds"])

        return _train(config, out, **kwargs, on_epoch=on_epoch)

    _training.train = _train_with_fault

# Only one sitecustomize is imported: under ``pytest --fp-jitter`` this one stands first on
# PYTHONPATH, so it starts the jitter one too (as tests/conftest.py does in the test process).
_JITTER = Path(__file__).resolve().parent.parent / "fp_jitter" / "sitecustomize.py"
if os.environ.get("LOWDIM_TEST_FP_JITTER") == "1" and _JITTER.is_file():
    import importlib.util

    _spec = importlib.util.spec_from_file_location("lowdim_tests_fp_jitter", _JITTER)
    _module = importlib.util.module_from_spec(_spec)
    _spec.loader.exec_module(_module)
