"""Hostile files (issue 7): every file a user hands lowdim is untrusted.

Each hostile input is built here, in the test's temporary folder (none is committed). Pickle
payloads are objects whose ``__reduce__`` creates a marker file when unpickled; every test
asserts the marker never appears, the command exits 2 with one ``lowdim: error:`` line and no
traceback. ``test_the_payload_is_live`` proves the payloads would really run if unpickled, so
the other tests would catch a reader that unpickles.
"""

from __future__ import annotations

import io
import json
import pickle
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import lowdim._npz as npz
from lowdim._npz import NpzLimits, read_npz
from lowdim.cli import app
from lowdim.policy import LinearPolicy, load_policy

N_OBS, N_ACT = 17, 6  # HalfCheetah


class Payload:
    """Unpickling this creates ``marker`` (a stand-in for arbitrary code)."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def objarr(*items) -> np.ndarray:
    out = np.empty(len(items), dtype=object)
    for i, item in enumerate(items):
        out[i] = item
    return out


def npy_bytes(header: dict, data: bytes) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, header)
    return buf.getvalue() + data


def write_zip(path: Path, members: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return path


def pickled_member(obj: np.ndarray, protocol: int) -> bytes:
    """An object-array .npy member as numpy writes it, with the given pickle protocol."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, np.lib.format.header_data_from_array_1_0(obj))
    pickle.dump(obj, buf, protocol=protocol)
    return buf.getvalue()


def good_arrays():
    rng = np.random.default_rng(0)
    return rng.normal(size=(N_ACT, N_OBS)), rng.normal(size=N_OBS), rng.uniform(0.5, 2, N_OBS)


def payload_files(folder: Path, marker: Path) -> dict[str, Path]:
    """A payload in every member position of both policy layouts."""
    W, mean, std = good_arrays()
    p = Payload(marker)
    policy = {
        "W": W,
        "b": np.zeros(N_ACT),
        "mean": mean,
        "std": std,
        "env": np.array("HalfCheetah"),
    }
    files: dict[str, Path] = {}

    def save(name: str, *args, **kwargs) -> None:
        files[name] = folder / f"{name}.npz"
        np.savez(files[name], *args, **kwargs)

    save("arr_0_is_the_payload", p)
    save("arr_0_is_a_list_of_payloads", objarr(p, p, p))
    save("payload_as_W", objarr(p, mean, std))
    save("payload_as_mean", objarr(W, p, std))
    save("payload_as_std", objarr(W, mean, p))
    save("payload_nested", objarr(W, objarr(p), std))
    save("payload_nested_twice", objarr(W, mean, objarr(objarr(p))))
    for field in ("W", "b", "mean", "std", "env"):
        save(f"payload_as_member_{field}", **{**policy, field: objarr(p)})
    save("payload_as_member_count", **policy, count=objarr(p), m2=np.ones(N_OBS))
    # Protocol 5 (STACK_GLOBAL) and a bare protocol-0 pickle written by hand.
    files["payload_protocol_5"] = write_zip(
        folder / "payload_protocol_5.npz", {"arr_0.npy": pickled_member(objarr(W, p, std), 5)}
    )
    raw = b"cbuiltins\nopen\n(V" + str(marker).encode() + b"\nVw\ntR."
    header = {"descr": "|O", "fortran_order": False, "shape": (3,)}
    files["payload_protocol_0"] = write_zip(
        folder / "payload_protocol_0.npz", {"arr_0.npy": npy_bytes(header, raw)}
    )
    return files


@pytest.fixture
def hostile(tmp_path):
    marker = tmp_path / "PWNED"
    folder = tmp_path / "files"
    folder.mkdir()
    return payload_files(folder, marker), marker


def lowdim(*args, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "lowdim.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


def assert_refused(result, marker: Path, *, one_line: bool = True) -> None:
    assert result.returncode == 2, (result.returncode, result.stderr[-2000:])
    assert "Traceback" not in result.stderr, result.stderr[-2000:]
    errors = [line for line in result.stderr.splitlines() if line.startswith("lowdim: error:")]
    assert len(errors) == 1, result.stderr
    if one_line:
        assert result.stderr.strip().splitlines() == errors, result.stderr
    assert not marker.exists(), "the payload ran"


def test_the_payload_is_live(tmp_path):
    # Guard for every test below: unpickling these files really would run the payload.
    marker = tmp_path / "live"
    files = payload_files(tmp_path, marker)
    with np.load(files["payload_as_W"], allow_pickle=True) as data:
        data["arr_0"]
    assert marker.exists()


def test_every_payload_position_is_refused_by_load_policy(hostile):
    files, marker = hostile
    for name, path in files.items():
        with pytest.raises(ValueError, match=r"Python objects|pickled|object array") as err:
            load_policy(path)
        message = str(err.value)
        assert "allow_pickle" not in message and "\n" not in message, name
        assert not marker.exists(), name
    with pytest.raises(ValueError) as err:
        load_policy(files["payload_as_mean"])
    message = str(err.value)
    assert "holds Python objects other than numeric arrays" in message
    assert "refusing to unpickle it" in message


@pytest.mark.slow
def test_lowdim_evaluate_refuses_every_payload(hostile):
    files, marker = hostile
    for path in files.values():
        assert_refused(lowdim("evaluate", path, "--env", "HalfCheetah"), marker)


def test_lowdim_train_init_refuses_payloads(hostile, tmp_path):
    files, marker = hostile
    for name in ("payload_as_W", "payload_as_member_W", "payload_protocol_0"):
        out = tmp_path / f"run-{name}"
        result = lowdim(
            "train", "--env", "HalfCheetah", "--epochs", "1", "--out", out, "--init", files[name]
        )
        assert_refused(result, marker)
        assert not out.exists(), "a refused start must not leave a run folder"


def resume_folder(tmp_path: Path, init: Path) -> Path:
    """A run folder written by hand whose config.json points ``init`` at ``init``."""
    from lowdim.run import TrainConfig

    folder = tmp_path / "shared-run"
    folder.mkdir(parents=True)
    config = TrainConfig(env="HalfCheetah", post="identity", epochs=2, seed=0, init=str(init))
    (folder / "config.json").write_text(json.dumps(config.to_dict()))
    return folder


def resume(folder: Path):
    return lowdim("train", "--resume", "--out", folder, "--env", "HalfCheetah", "--epochs", 2)


def test_lowdim_train_resume_refuses_a_config_pointing_at_a_payload(hostile, tmp_path):
    files, marker = hostile
    for name in ("payload_as_mean", "payload_as_member_b"):
        result = resume(resume_folder(tmp_path / name, files[name]))
        assert_refused(result, marker)


def test_lowdim_train_resume_refusal_is_the_only_line(hostile, tmp_path):
    files, marker = hostile
    assert_refused(resume(resume_folder(tmp_path, files["payload_as_W"])), marker)


# --------------------------------------------------------------------------------------------
# Genuine reference files still load


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_genuine_lin_policy_plus_loads_with_every_pickle_protocol(tmp_path, protocol):
    W, mean, std = good_arrays()
    W = np.asfortranarray(W)  # order and dtype survive too
    path = write_zip(
        tmp_path / "lin_policy_plus.npz",
        {"arr_0.npy": pickled_member(objarr(W, mean.astype(np.float32), std), protocol)},
    )
    policy = load_policy(path, env="HalfCheetah")
    np.testing.assert_array_equal(policy.W, W)
    np.testing.assert_array_equal(policy.mean, mean.astype(np.float32).astype(np.float64))
    np.testing.assert_allclose(policy.std, std, rtol=1e-15)
    np.testing.assert_array_equal(policy.b, np.zeros(N_ACT))


@pytest.mark.jitter
def test_genuine_lin_policy_plus_as_the_reference_writes_it(tmp_path):
    W, mean, std = good_arrays()
    np.savez(tmp_path / "lin_policy_plus.npz", np.asarray([W, mean, std], dtype=object))
    policy = load_policy(tmp_path / "lin_policy_plus.npz", env="HalfCheetah")
    np.testing.assert_array_equal(policy.W, W)
    np.testing.assert_array_equal(policy.mean, mean)
    np.testing.assert_allclose(policy.std, std, rtol=1e-15)
    packed = read_npz(tmp_path / "lin_policy_plus.npz", object_members=("arr_0",))["arr_0"]
    assert packed.dtype == object and packed.shape == (3,)
    for got, want in zip(packed, (W, mean, std), strict=True):
        assert got.dtype == want.dtype and np.array_equal(got, want)
    result = lowdim("evaluate", tmp_path / "lin_policy_plus.npz", "--env", "HalfCheetah",
                    "--episodes", 1, "--steps", 20, "--json")  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["episodes"] == 1


# --------------------------------------------------------------------------------------------
# Crafted pickles that use only whitelisted names


def test_whitelisted_globals_used_other_ways_are_refused(tmp_path):
    header = np.lib.format.header_data_from_array_1_0(objarr(1, 2, 3))
    crafted = {
        # _codecs.encode with a codec that is not latin1 (zlib_codec: a decompression bomb).
        "codec": b"\x80\x02c_codecs\nencode\nX\x01\x00\x00\x00xX\n\x00\x00\x00zlib_codec\x86R.",
        # numpy.dtype of an object-ish or structured code.
        "dtype": b"\x80\x02cnumpy\ndtype\nX\x02\x00\x00\x00V8\x89\x88\x87R.",
        # calling numpy.ndarray directly.
        "ndarray": b"\x80\x02cnumpy\nndarray\nK\x03\x85R.",
        # truncated stream, no STOP.
        "truncated": b"\x80\x02cnumpy\nndarray\n",
        # a memo index that was never stored.
        "memo": b"\x80\x02h\x05.",
        # a shape nested 15,000 tuples deep (describing it must not exhaust the recursion).
        "deep": b"\x80\x02cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\n)C\x01b\x87R"
        + b"(K\x01K\x00"
        + b"\x85" * 15000
        + b"cnumpy\ndtype\nX\x02\x00\x00\x00f8\x89\x88\x87R"
        + b"(K\x03X\x01\x00\x00\x00<NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb\x89C\x00tb.",
        # a global whose name carries terminal escape sequences and a newline.
        "escape": b"\x80\x02c\x1b[2J\x1b[31mevil\nrun\n.",
    }
    for name, raw in crafted.items():
        path = write_zip(tmp_path / f"{name}.npz", {"arr_0.npy": npy_bytes(header, raw)})
        with pytest.raises(ValueError, match="Python objects other than numeric arrays") as err:
            read_npz(path, object_members=("arr_0",))
        assert "\x1b" not in str(err.value) and "\n" not in str(err.value), name


def test_object_array_data_that_lies_about_its_size_is_refused(tmp_path):
    W, mean, std = good_arrays()
    raw = pickled_member(objarr(W, mean, std), 3)
    data = raw.replace(W.tobytes(), W.tobytes()[:-8])  # 8 bytes short, length prefix fixed below
    data = data.replace(
        len(W.tobytes()).to_bytes(4, "little"), (len(W.tobytes()) - 8).to_bytes(4, "little"), 1
    )
    path = write_zip(tmp_path / "short.npz", {"arr_0.npy": data})
    with pytest.raises(ValueError, match="data bytes"):
        read_npz(path, object_members=("arr_0",))


# --------------------------------------------------------------------------------------------
# Sizes, dtypes and ranks of policy members


def policy_arrays(**override):
    W, mean, std = good_arrays()
    arrays = {
        "W": W, "b": np.zeros(N_ACT), "mean": mean, "std": std, "env": np.array("HalfCheetah"),
        "count": np.array(10.0), "m2": std**2 * 10, "std_floor": np.array(1e-8),
    }  # fmt: skip
    arrays.update(override)
    return {k: v for k, v in arrays.items() if v is not None}


BAD_FIELDS = {
    "W_1d": (dict(W=np.zeros(N_OBS)), r"W must be a matrix"),
    "W_3d": (dict(W=np.zeros((2, 3, 4))), r"W must be a matrix"),
    "W_empty": (dict(W=np.zeros((0, N_OBS))), r"W of shape \(0, 17\) has no weights"),
    "W_text": (dict(W=np.full((N_ACT, N_OBS), "x")), r"W is not a numeric array"),
    "W_complex": (dict(W=np.ones((N_ACT, N_OBS), complex)), r"complex"),
    "W_bool": (dict(W=np.ones((N_ACT, N_OBS), bool)), r"W is not a numeric array \(dtype bool\)"),
    "W_inf": (dict(W=np.full((N_ACT, N_OBS), np.inf)), r"NaN or infinite"),
    "b_shape": (dict(b=np.zeros(N_ACT + 1)), r"b has shape \(7,\) but W needs \(6,\)"),
    "b_nan": (dict(b=np.full(N_ACT, np.nan)), r"NaN or infinite values in b"),
    "mean_shape": (dict(mean=np.zeros((N_OBS, 1))), r"mean has shape \(17, 1\)"),
    "m2_negative": (dict(m2=-np.ones(N_OBS)), r"m2 .* must be >= 0"),
    "count_array": (dict(count=np.ones(3)), r"count has shape \(3,\); expected a single number"),
    "count_negative": (dict(count=np.array(-1.0)), r"count is -1.0; expected a number >= 0"),
    "count_nan": (dict(count=np.array(np.nan)), r"count is nan"),
    "count_text": (dict(count=np.array("ten")), r"count is not a numeric array"),
    "std_floor_array": (dict(std_floor=np.ones((2, 2))), r"std_floor has shape \(2, 2\)"),
    "std_floor_zero": (dict(std_floor=np.array(0.0)), r"std_floor is 0.0; expected a positive"),
    "env_number": (dict(env=np.array(3)), r"env must be one string"),
    "env_array": (dict(env=np.array(["Hopper", "Walker2d"])), r"env must be one string"),
    "env_escape": (dict(env=np.array("\x1b[2J\x1b[31mHopper")), r"env is not an environment name"),
    "std_zero": (
        dict(count=None, m2=None, std=np.zeros(N_OBS)),
        r"std must be finite and positive",
    ),
    "std_huge": (dict(count=None, m2=None, std=np.full(N_OBS, 1e300)), r"std\*\*2 overflows"),
    # Known members are checked even where the loader would not use them (no m2: count unused;
    # no count: m2 unused; both present: std unused).
    "count_array_without_m2": (dict(count=np.ones(3), m2=None), r"count has shape \(3,\)"),
    "count_text_without_m2": (dict(count=np.array("ten"), m2=None), r"count is not a numeric"),
    "m2_shape_without_count": (dict(m2=np.ones(3), count=None), r"m2 has shape \(3,\)"),
    "m2_negative_without_count": (dict(m2=-np.ones(N_OBS), count=None), r"m2 .* must be >= 0"),
    "std_floor_without_stats": (
        dict(std_floor=np.array(-1.0), count=None, m2=None),
        r"std_floor is -1.0; expected a positive",
    ),
    "std_nan_beside_stats": (dict(std=np.full(N_OBS, np.nan)), r"NaN or infinite values in std"),
    "std_shape_beside_stats": (dict(std=np.ones(3)), r"std has shape \(3,\)"),
}


@pytest.mark.parametrize("case", sorted(BAD_FIELDS))
def test_bad_policy_fields_are_named(tmp_path, case):
    override, message = BAD_FIELDS[case]
    np.savez(tmp_path / "p.npz", **policy_arrays(**override))
    with pytest.raises(ValueError, match=message):
        load_policy(tmp_path / "p.npz", env="HalfCheetah")


def test_bad_policy_field_through_the_command_line(tmp_path):
    np.savez(tmp_path / "p.npz", **policy_arrays(count=np.ones(3)))
    result = lowdim("evaluate", tmp_path / "p.npz", "--env", "HalfCheetah")
    assert_refused(result, tmp_path / "no-marker")
    assert "count" in result.stderr


def test_genuine_policies_still_load(tmp_path):
    np.savez(tmp_path / "p.npz", **policy_arrays())
    policy = load_policy(tmp_path / "p.npz", env="HalfCheetah")
    assert policy.stats.count == 10.0 and policy.env == "HalfCheetah"
    LinearPolicy.zeros(N_OBS, N_ACT, "HalfCheetah").save(tmp_path / "zero.npz")
    assert load_policy(tmp_path / "zero.npz").stats.count == 0.0
    np.savez_compressed(tmp_path / "c.npz", **policy_arrays())  # deflated members read too
    np.testing.assert_array_equal(load_policy(tmp_path / "c.npz").W, policy.W)


def test_declared_sizes_are_checked_before_allocating(tmp_path):
    W = good_arrays()[0]
    members = {name + ".npy": _npy(arr) for name, arr in policy_arrays().items()}
    huge = {"descr": "<f8", "fortran_order": False, "shape": (10**8, 10**8)}  # 80 PB claimed
    path = write_zip(tmp_path / "huge.npz", {**members, "W.npy": npy_bytes(huge, b"\0" * 64)})
    with pytest.raises(ValueError, match=r"declares 10,000,000,000,000,000 values"):
        load_policy(path)
    lying = {"descr": "<f8", "fortran_order": False, "shape": (N_ACT, N_OBS + 1)}
    path = write_zip(tmp_path / "lying.npz", {**members, "W.npy": npy_bytes(lying, W.tobytes())})
    with pytest.raises(ValueError, match="damaged"):
        load_policy(path)
    big = np.zeros((1001, 1000))  # one million and a thousand weights: not a policy
    np.savez(tmp_path / "big.npz", **policy_arrays(W=big))
    with pytest.raises(ValueError, match=r"1,001,000 values .* at most 1,000,000"):
        load_policy(tmp_path / "big.npz")
    # Header first: 40 MB of (compressible) data behind a header that declares 5 million values
    # is refused without reading the data.
    zeros = io.BytesIO()
    np.lib.format.write_array(zeros, np.zeros(5_000_000))
    with zipfile.ZipFile(tmp_path / "bomb.npz", "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("W.npy", zeros.getvalue())
    assert (tmp_path / "bomb.npz").stat().st_size < 1_000_000
    with pytest.raises(ValueError, match="declares 5,000,000 values"):
        load_policy(tmp_path / "bomb.npz")
    np.savez(tmp_path / "few.npz", x=np.zeros(200))
    with pytest.raises(ValueError, match="declares 200 values"):
        read_npz(tmp_path / "few.npz", NpzLimits(max_elements=100))


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.asanyarray(arr), allow_pickle=False)
    return buf.getvalue()


def test_malformed_archives_are_one_line_errors(tmp_path):
    members = {name + ".npy": _npy(arr) for name, arr in policy_arrays().items()}
    cases = {
        "not_a_zip": b"PK but not really",
        "empty": b"",
    }
    for name, raw in cases.items():
        (tmp_path / f"{name}.npz").write_bytes(raw)
    write_zip(tmp_path / "text_member.npz", {**members, "notes.txt": b"hello"})
    write_zip(tmp_path / "bad_header.npz", {**members, "W.npy": b"\x93NUMPY\x01\x00\x04\x00{{{\n"})
    write_zip(tmp_path / "version3.npz", {**members, "W.npy": b"\x93NUMPY\x03\x00" + b"\0" * 20})
    with zipfile.ZipFile(tmp_path / "twice.npz", "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)
        with pytest.warns(UserWarning, match="Duplicate name"):
            archive.writestr("W.npy", _npy(np.zeros((N_ACT, N_OBS))))
    many = {f"m{i}.npy": _npy(np.zeros(1)) for i in range(100)}
    write_zip(tmp_path / "many.npz", many)
    expected = {
        "not_a_zip": "not an .npz file",
        "empty": "not an .npz file",
        "text_member": "not a .npy array",
        "bad_header": "malformed .npy header",
        "version3": "format version 3.0",
        "twice": "twice",
        "many": "100 members",
    }
    for name, message in expected.items():
        with pytest.raises(ValueError, match=message) as err:
            load_policy(tmp_path / f"{name}.npz")
        assert "\n" not in str(err.value)


def test_no_unsafe_load_left_in_the_package():
    source = Path(npz.__file__).parent
    for path in source.rglob("*.py"):
        text = path.read_text()
        assert "allow_pickle=True" not in text, path
        assert "pickle.load" not in text, path


# --------------------------------------------------------------------------------------------
# Trajectory files (lowdim dim)

runner = CliRunner()


def dim(path: Path, *args: str):
    return runner.invoke(app, ["dim", str(path), *args])


def assert_dim_refused(result, *fragments: str) -> None:
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("lowdim: error: "), lines
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def raw_npy(path: Path, descr: str, shape: tuple, data: bytes = b"") -> Path:
    path.write_bytes(npy_bytes({"descr": descr, "fortran_order": False, "shape": shape}, data))
    return path


def test_trajectory_headers_that_claim_too_much_are_refused(tmp_path):
    huge = raw_npy(tmp_path / "huge.npy", "<f8", (10**8, 10**8), b"\0" * 800)
    assert_dim_refused(dim(huge), "declares shape (100000000, 100000000)", "truncated")
    short = raw_npy(tmp_path / "short.npy", "<f8", (100, 3), b"\0" * 800)
    assert_dim_refused(dim(short), "holds 800 bytes of data")
    negative = raw_npy(tmp_path / "neg.npy", "<f8", (-1, 3))
    assert_dim_refused(dim(negative), "invalid shape")


def test_trajectory_that_would_not_fit_in_memory_is_refused_from_its_header(tmp_path, monkeypatch):
    x = np.cumsum(np.random.default_rng(0).normal(size=(2000, 10)), axis=0)
    np.save(tmp_path / "t.npy", x)
    np.savetxt(tmp_path / "t.csv", x, delimiter=",")
    monkeypatch.setattr(npz, "available_memory", lambda: 100_000)
    read = []
    monkeypatch.setattr(npz, "read_npy", lambda *a, **k: read.append(a))
    assert_dim_refused(dim(tmp_path / "t.npy"), "20,000 values", "of memory but only 97.7 KiB")
    assert_dim_refused(dim(tmp_path / "t.csv"), "of memory but only 97.7 KiB")
    assert read == []  # refused from the header: the data was never read
    monkeypatch.undo()
    assert dim(tmp_path / "t.npy").exit_code == 0


def test_trajectory_dtypes_and_ranks_are_refused(tmp_path):
    marker = tmp_path / "PWNED"
    np.save(tmp_path / "payload.npy", objarr(Payload(marker), 1.0), allow_pickle=True)
    np.save(tmp_path / "objects.npy", np.array([[1.0, None]] * 5, dtype=object), allow_pickle=True)
    np.save(tmp_path / "struct.npy", np.zeros(10, dtype=[("a", "f8"), ("b", "f8")]))
    np.save(tmp_path / "complex.npy", np.ones((10, 2), complex))
    np.save(tmp_path / "dates.npy", np.arange(10).astype("M8[s]"))
    np.save(tmp_path / "cube.npy", np.ones((4, 4, 4)))
    np.savez(tmp_path / "traj.npz", states=np.ones((10, 2)))
    expected = {
        "payload.npy": "dtype object",
        "objects.npy": "dtype object",
        "struct.npy": "structured dtype",
        "complex.npy": "complex128",
        "dates.npy": "datetime64",
        "cube.npy": "3-D",
        "traj.npz": "numpy.save",
    }
    for name, fragment in expected.items():
        assert_dim_refused(dim(tmp_path / name), fragment)
    assert not marker.exists()


def test_trajectory_fortran_order_big_endian_and_ints_read_right(tmp_path):
    x = np.cumsum(np.random.default_rng(1).normal(size=(500, 3)), axis=0)
    np.save(tmp_path / "c.npy", x)
    np.save(tmp_path / "f.npy", np.asfortranarray(x).astype(">f8"))
    np.save(tmp_path / "i.npy", np.round(x * 100).astype(np.int16))
    c, f = (json.loads(dim(tmp_path / n, "--json").stdout) for n in ("c.npy", "f.npy"))
    assert c == f
    i = dim(tmp_path / "i.npy", "--json")
    assert i.exit_code == 0 and json.loads(i.stdout)["n_states"] == 500


def test_normalize_handles_values_near_the_float64_limit(tmp_path):
    x = np.cumsum(np.random.default_rng(2).normal(size=(2000, 3)), axis=0)
    expected = json.loads(dim_of(tmp_path, "x.npy", x, "--normalize").stdout)
    for scale in (1e300 / np.abs(x).max(), 1e-300):
        out = json.loads(dim_of(tmp_path, "s.npy", x * scale, "--normalize").stdout)
        assert out["lower"] > 1.0  # it moves: not reported as standing still
        assert out["lower"] == pytest.approx(expected["lower"], abs=0.05)
        assert out["madogram"] == pytest.approx(expected["madogram"], abs=1e-9)
    # Unnormalised: the madogram is scale-free, so scaling every column alike changes nothing.
    plain = json.loads(dim_of(tmp_path, "p.npy", x).stdout)
    huge = json.loads(dim_of(tmp_path, "h.npy", x * (1e300 / np.abs(x).max())).stdout)
    assert huge["madogram"] == pytest.approx(plain["madogram"], abs=1e-9)
    assert huge["variogram"] == pytest.approx(plain["variogram"], abs=1e-9)


def dim_of(folder: Path, name: str, x: np.ndarray, *args: str):
    np.save(folder / name, x)
    result = dim(folder / name, "--json", *args)
    assert result.exit_code == 0, result.output
    return result
