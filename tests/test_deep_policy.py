"""Deep (MLP) policies: SB3 models read without torch or pickle, the MLP .npz, the batched
forward on the rollout path, and hostile model files.

The committed fixtures (tests/data/sb3/, made by tools/make_sb3_fixtures.py where SB3 and a CPU
torch are installed) hold each model's zip and SB3's ``predict(obs, deterministic=True)`` on
1,000 observations; lowdim must give the same actions to 1e-6 without torch.
"""

from __future__ import annotations

import importlib.util
import io
import json
import pickle
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from lowdim._npz import read_npz
from lowdim._torchzip import read_state_dict
from lowdim.deep import MLPBatch, MLPPolicy, load_mlp_npz, rollout_mlp
from lowdim.policies import load_any_policy, load_deep_policy
from lowdim.sb3 import load_sb3

DATA = Path(__file__).parent / "data" / "sb3"
ROOT = Path(__file__).parent.parent
FIXTURES = {
    "ppo_hopper": "PPO",
    "a2c_hopper_relu": "A2C",
    "sac_hopper": "SAC",
    "td3_hopper": "TD3",
    "sac_pendulum": "SAC",
    "ppo_pendulum_vecnorm": "PPO",
}
TOLERANCE = 1e-6


def _load_fixture(name: str) -> tuple[MLPPolicy, dict[str, np.ndarray]]:
    rms = DATA / f"{name}.obs_rms.npz"
    policy = load_deep_policy(DATA / f"{name}.zip", obs_rms=str(rms) if rms.exists() else None)
    return policy, read_npz(DATA / f"{name}.npz")


@pytest.mark.parametrize("name", sorted(FIXTURES))
def test_actions_equal_sb3_predict(name):
    policy, ref = _load_fixture(name)
    assert ref["obs"].shape[0] == 1000
    actions = policy.act(ref["obs"])
    assert actions.shape == ref["actions"].shape
    error = float(np.abs(actions - ref["actions"]).max())
    assert error <= TOLERANCE, f"{name}: max |lowdim - SB3| = {error:.2e}"
    if policy.action == "clip" and "hopper" in name:  # predict's clip is exercised
        assert np.isclose(np.abs(ref["actions"]).max(), policy.high.max(), rtol=1e-6)


def test_families_and_structure():
    ppo, _ = _load_fixture("ppo_hopper")
    assert (ppo.source, ppo.activations, ppo.output, ppo.action) == (
        "sb3:PPO/A2C",
        ("tanh", "tanh"),
        "identity",
        "clip",
    )
    assert ppo.sizes == (11, 32, 32, 3)
    a2c, _ = _load_fixture("a2c_hopper_relu")  # activation_fn read from the JSON's text
    assert a2c.activations == ("relu", "relu") and a2c.sizes == (11, 32, 16, 3)
    sac, _ = _load_fixture("sac_pendulum")
    assert (sac.output, sac.action, sac.low.tolist(), sac.high.tolist()) == (
        "tanh",
        "rescale",
        [-2.0],
        [2.0],
    )
    td3, _ = _load_fixture("td3_hopper")
    assert td3.source == "sb3:TD3" and td3.output == "tanh"


def test_vecnormalize_statistics_matter():
    policy, ref = _load_fixture("ppo_pendulum_vecnorm")
    bare = load_sb3(DATA / "ppo_pendulum_vecnorm.zip")
    assert policy.obs_mean is not None and bare.obs_mean is None
    assert np.abs(bare.act(ref["obs"]) - ref["actions"]).max() > 1e-3


def test_torch_is_not_imported():
    code = (
        "import sys; from lowdim.policies import load_deep_policy; "
        f"p = load_deep_policy({str(DATA / 'sac_hopper.zip')!r}); p.act([0.0] * 11); "
        "assert 'torch' not in sys.modules and 'stable_baselines3' not in sys.modules; "
        "print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "ok"


@pytest.mark.skipif(
    importlib.util.find_spec("stable_baselines3") is None, reason="stable_baselines3 not installed"
)
@pytest.mark.jitter
def test_live_against_sb3(tmp_path):
    sys.path.insert(0, str(ROOT / "tools"))
    try:
        import make_sb3_fixtures as make
    finally:
        sys.path.pop(0)
    for name in ("ppo_hopper", "sac_pendulum", "td3_hopper", "a2c_hopper_relu"):
        make.make(name, tmp_path, seed=3)
        policy = load_deep_policy(tmp_path / f"{name}.zip")
        ref = read_npz(tmp_path / f"{name}.npz")
        assert np.abs(policy.act(ref["obs"]) - ref["actions"]).max() <= TOLERANCE


# --- the MLP .npz and the batched forward ------------------------------------------------------


def test_mlp_npz_round_trip(tmp_path):
    policy, ref = _load_fixture("ppo_pendulum_vecnorm")
    path = policy.with_env("gym:Pendulum-v1").save(tmp_path / "mlp.npz")
    again = load_mlp_npz(path)
    assert again.env == "gym:Pendulum-v1"
    np.testing.assert_array_equal(again.act(ref["obs"]), policy.act(ref["obs"]))
    assert isinstance(load_any_policy(path), MLPPolicy)


def test_mlp_npz_declared_spec(tmp_path):
    rng = np.random.default_rng(0)
    W0, b0, W1, b1 = rng.normal(size=(8, 4)), rng.normal(size=8), rng.normal(size=(2, 8)), [0, 0]
    np.savez(tmp_path / "m.npz", W0=W0, b0=b0, W1=W1, b1=b1, activation="relu", output="tanh")
    policy = load_mlp_npz(tmp_path / "m.npz")
    obs = rng.normal(size=(5, 4))
    expected = np.clip(np.tanh(np.maximum(obs @ W0.T + b0, 0) @ W1.T), -1, 1)
    np.testing.assert_allclose(policy.act(obs), expected, rtol=0, atol=1e-12)
    np.savez(tmp_path / "bad.npz", W0=W0, b0=b0, W1=W1, b1=b1, activation="gelu")
    with pytest.raises(ValueError, match="activation"):
        load_mlp_npz(tmp_path / "bad.npz")
    np.savez(tmp_path / "shape.npz", W0=W0, b0=b0, W1=W1.T, b1=b1, activation="relu")
    with pytest.raises(ValueError, match="layer 1"):
        load_mlp_npz(tmp_path / "shape.npz")


def test_batched_forward_equals_each_network():
    policy, ref = _load_fixture("sac_hopper")
    P = 7
    rng = np.random.default_rng(1)
    deltas = []
    for w, b in zip(policy.weights, policy.biases, strict=True):
        deltas += [0.05 * rng.normal(size=(P, *w.shape)), 0.05 * rng.normal(size=(P, *b.shape))]
    batch = MLPBatch.perturbed(policy, deltas)
    obs = ref["obs"][:P]
    together = batch.forward(obs).copy()
    for p in range(P):
        alone = MLPPolicy(
            tuple(w + d[p] for w, d in zip(policy.weights, deltas[0::2], strict=True)),
            tuple(b + d[p] for b, d in zip(policy.biases, deltas[1::2], strict=True)),
            policy.activations,
            output=policy.output,
            action=policy.action,
            low=policy.low,
            high=policy.high,
            float32_input=True,
        )
        np.testing.assert_allclose(together[p], alone.act(obs[p]), rtol=0, atol=1e-12)


@pytest.mark.fp_exact  # two rollouts compared bit for bit: the same starts for both
def test_rollout_mlp_equals_the_callable_rollout():
    from lowdim.envs import BatchEnv
    from lowdim.envs.rollout import rollout_callable

    policy = load_deep_policy(DATA / "ppo_hopper.zip", env="Hopper")
    env = BatchEnv("Hopper", 4, 1)
    fast = rollout_mlp(env, policy, steps=60, rng=np.random.default_rng(0), record_states=True)
    slow = rollout_callable(env, policy, steps=60, rng=np.random.default_rng(0), record_states=True)
    np.testing.assert_array_equal(fast.returns, slow.returns)
    np.testing.assert_array_equal(fast.states, slow.states)
    wrong = MLPPolicy(
        (np.zeros((3, 11)),),
        (np.zeros(3),),
        (),
        action="rescale",
        low=[-2, -2, -2],
        high=[2, 2, 2],
        source="sb3:SAC",
    )
    with pytest.raises(ValueError, match="action bounds"):
        rollout_mlp(env, wrong, steps=2, rng=np.random.default_rng(0))


# --- hostile model files -----------------------------------------------------------------------


def _op_bytes(value) -> bytes:
    """The opcodes pickle writes for a plain value (int, str, tuple), without PROTO/STOP."""
    return pickle.dumps(value, protocol=2)[2:-1]


def _tensor_pickle(entries) -> bytes:
    """A torch.save data.pkl of ``(key, storage_key, numel, shape)`` float tensors."""
    out = b"\x80\x02ccollections\nOrderedDict\n)R("
    for key, storage, numel, shape in entries:
        stride = tuple(int(np.prod(shape[i + 1 :])) for i in range(len(shape)))
        out += _op_bytes(key) + b"ctorch._utils\n_rebuild_tensor_v2\n(("
        out += _op_bytes("storage") + b"ctorch\nFloatStorage\n"
        out += _op_bytes(storage) + _op_bytes("cpu") + _op_bytes(numel) + b"tQ"
        out += _op_bytes(0) + _op_bytes(tuple(shape)) + _op_bytes(stride)
        out += b"\x89ccollections\nOrderedDict\n)RtR"
    return out + b"u."


def _torch_zip(pkl: bytes, storages: dict[str, bytes]) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as z:
        z.writestr("archive/data.pkl", pkl)
        z.writestr("archive/byteorder", "little")
        for key, raw in storages.items():
            z.writestr(f"archive/data/{key}", raw)
    return buffer.getvalue()


def _model_with(path: Path, policy_pth: bytes | None, data: bytes | None = None) -> Path:
    """A copy of ppo_hopper.zip with its policy.pth (and data) replaced."""
    with zipfile.ZipFile(DATA / "ppo_hopper.zip") as src, zipfile.ZipFile(path, "w") as dst:
        for info in src.infolist():
            body = src.read(info)
            if info.filename == "policy.pth":
                if policy_pth is None:
                    continue
                body = policy_pth
            if info.filename == "data" and data is not None:
                body = data
            dst.writestr(info.filename, body)
    return path


class _Evil:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "lowdim.cli", *args], capture_output=True, text=True, timeout=120
    )


def test_pickle_that_runs_code_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    evil = _torch_zip(pickle.dumps(_Evil(marker), protocol=2), {})
    model = _model_with(tmp_path / "evil.zip", evil)
    with pytest.raises(ValueError, match="system") as err:
        load_sb3(model)
    assert "never unpickles" in str(err.value)
    out = _cli("evaluate", str(model), "--env", "Hopper", "--steps", "10")
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and out.stderr.startswith("lowdim: error:")
    assert not marker.exists()


def test_serialized_json_fields_are_never_decoded(tmp_path):
    import base64

    marker = tmp_path / "pwned"
    with zipfile.ZipFile(DATA / "ppo_hopper.zip") as z:
        data = json.loads(z.read("data"))
    payload = base64.b64encode(pickle.dumps(_Evil(marker))).decode()
    for key in ("observation_space", "action_space", "policy_class"):
        data[key][":serialized:"] = payload
    model = _model_with(tmp_path / "m.zip", None, json.dumps(data).encode())
    with zipfile.ZipFile(DATA / "ppo_hopper.zip") as z:
        pth = z.read("policy.pth")
    model = _model_with(tmp_path / "m.zip", pth, json.dumps(data).encode())
    ref = read_npz(DATA / "ppo_hopper.npz")
    assert np.abs(load_sb3(model).act(ref["obs"]) - ref["actions"]).max() <= TOLERANCE
    assert not marker.exists()


def test_truncated_and_damaged_files(tmp_path):
    raw = (DATA / "ppo_hopper.zip").read_bytes()
    cut = tmp_path / "cut.zip"
    cut.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match=r"not a Stable-Baselines3 model|lacks data"):
        load_sb3(cut)  # (zipfile may find the inner policy.pth's directory in the first half)
    out = _cli("evaluate", str(cut), "--env", "Hopper")
    assert out.returncode == 2 and out.stderr.count("\n") == 1
    missing = _model_with(tmp_path / "nopolicy.zip", None)
    with pytest.raises(ValueError, match=r"lacks policy\.pth"):
        load_sb3(missing)
    with zipfile.ZipFile(DATA / "ppo_hopper.zip") as z:
        pth = z.read("policy.pth")
    with pytest.raises(ValueError, match="not JSON"):
        load_sb3(_model_with(tmp_path / "json.zip", pth, b"{not json"))
    # a storage member shorter than its declared size
    short = _torch_zip(_tensor_pickle([("action_net.weight", "0", 33, (3, 11))]), {"0": b"\0" * 8})
    with pytest.raises(ValueError, match="damaged"):
        read_state_dict(short, "t")
    # a tensor that reaches past its storage
    over = _torch_zip(_tensor_pickle([("w", "0", 4, (3, 11))]), {"0": b"\0" * 16})
    with pytest.raises(ValueError, match="reaches element"):
        read_state_dict(over, "t")


def test_huge_declared_tensor_is_refused_before_allocating(tmp_path):
    huge = _torch_zip(_tensor_pickle([("w", "0", 10**9, (10**5, 10**4))]), {"0": b"\0" * 16})
    with pytest.raises(ValueError, match="1,000,000,000 numbers"):
        read_state_dict(huge, "t")
    model = _model_with(tmp_path / "huge.zip", huge)
    out = _cli("evaluate", str(model), "--env", "Hopper")
    assert out.returncode == 2 and out.stderr.count("\n") == 1
    assert "1,000,000,000" in out.stderr


def test_wrong_shapes_and_wrong_env(tmp_path):
    with pytest.raises(ValueError, match="HalfCheetah has obs_dim 17"):
        load_deep_policy(DATA / "sac_hopper.zip", env="HalfCheetah")
    out = _cli("evaluate", str(DATA / "td3_hopper.zip"), "--env", "Walker2d")
    assert out.returncode == 2 and "obs_dim 17" in out.stderr
    # a network whose layers do not chain
    good = read_state_dict(zipfile.ZipFile(DATA / "ppo_hopper.zip").read("policy.pth"), "t")
    w = good["action_net.weight"]
    entries = [(k, str(i), v.size, v.shape) for i, (k, v) in enumerate(good.items())]
    storages = {str(i): v.astype("<f4").tobytes() for i, v in enumerate(good.values())}
    i = list(good).index("action_net.weight")
    entries[i] = ("action_net.weight", str(i), w.size, (w.shape[1], w.shape[0]))
    model = _model_with(tmp_path / "shape.zip", _torch_zip(_tensor_pickle(entries), storages))
    with pytest.raises(ValueError, match="layer 2"):
        load_sb3(model)
    # the spaces disagree with the network
    with zipfile.ZipFile(DATA / "ppo_hopper.zip") as z:
        data, pth = json.loads(z.read("data")), z.read("policy.pth")
    data["observation_space"]["_shape"] = [17]
    with pytest.raises(ValueError, match="spaces say 17 observations"):
        load_sb3(_model_with(tmp_path / "spaces.zip", pth, json.dumps(data).encode()))


def test_evaluate_cli_reads_an_sb3_zip():
    out = _cli(
        "evaluate", str(DATA / "ppo_hopper.zip"), "--env", "Hopper", "--steps", "300",
        "--episodes", "2", "--json",
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["episodes"] == 2 and np.isfinite(result["return_mean"])
    out = _cli(
        "evaluate", str(DATA / "ppo_pendulum_vecnorm.zip"), "--env", "gym:Pendulum-v1",
        "--obs-rms", str(DATA / "ppo_pendulum_vecnorm.obs_rms.npz"), "--steps", "300",
        "--episodes", "1", "--json",
    )  # fmt: skip
    assert out.returncode == 0, out.stderr


def test_bench_rollout_mlp_cli():
    out = _cli(
        "bench", "rollout", "--policy", "mlp", "--policies", "4", "--steps", "20", "--hidden",
        "8", "--json",
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["mlp_sizes"] == [17, 8, 6] and result["mlp_over_linear"] > 0
