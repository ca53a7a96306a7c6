"""Reading the tensors of an untrusted PyTorch ``torch.save`` zip without torch or pickle.

A ``.pth`` written by ``torch.save(state_dict, f)`` (the zip format of torch >= 1.6, what a
Stable-Baselines3 ``.zip`` holds as ``policy.pth``) is a zip archive::

    <prefix>/data.pkl          a pickle of the state dict; each tensor is
                               torch._utils._rebuild_tensor_v2(storage, offset, size, stride,
                               requires_grad, OrderedDict()), the storage a persistent id
                               ("storage", torch.FloatStorage, key, location, numel)
    <prefix>/data/<key>        the raw bytes of storage <key>
    <prefix>/byteorder         "little" or "big" (absent in old files: little)

``torch.load`` unpickles ``data.pkl``, and unpickling runs whatever callable the file names.
:func:`read_state_dict` never does: it walks the opcodes :func:`pickletools.genops` decodes
(decoding executes nothing) with a small stack machine that knows exactly four globals,
``collections.OrderedDict`` (called with no arguments; its ``BUILD`` state, torch's
``_metadata``, is checked and dropped), ``torch._utils._rebuild_tensor_v2`` and
``_rebuild_parameter``, and the storage classes ``torch.<Dtype>Storage`` as names, mapped to
a numpy dtype. Any other global, or any opcode beyond the few such a file uses, is refused
with a ``ValueError`` before anything is built; nothing is ever imported or called. Each tensor
is then cut from its storage's bytes by :mod:`numpy` after its size, offset and strides are
checked against the storage, and the storage's declared byte count against
:class:`TensorLimits` *before* its member is read, so a header that declares a billion numbers
allocates nothing.

All errors are ``ValueError`` with one line that names ``where`` (the file and member).
"""

from __future__ import annotations

import io
import math
import pickletools
import zipfile
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["TensorLimits", "read_state_dict"]


@dataclass(frozen=True)
class TensorLimits:
    """What :func:`read_state_dict` accepts (a policy network is at most a few million numbers)."""

    max_elements: int = 16 * 10**6
    """Most numbers in all storages together."""
    max_storages: int = 4096
    max_members: int = 8192
    max_pickle_bytes: int = 16 * 2**20
    max_opcodes: int = 2_000_000


_STORAGES = {
    "FloatStorage": np.dtype("<f4"),
    "DoubleStorage": np.dtype("<f8"),
    "HalfStorage": np.dtype("<f2"),
    "LongStorage": np.dtype("<i8"),
    "IntStorage": np.dtype("<i4"),
    "ShortStorage": np.dtype("<i2"),
    "CharStorage": np.dtype("i1"),
    "ByteStorage": np.dtype("u1"),
    "BoolStorage": np.dtype("?"),
}

_CALLABLES = {
    ("collections", "OrderedDict"): "ordered_dict",
    ("torch._utils", "_rebuild_tensor_v2"): "rebuild_tensor",
    ("torch._utils", "_rebuild_parameter"): "rebuild_parameter",
}


class _Refused(ValueError):
    pass


@dataclass(frozen=True)
class _Global:
    role: str
    dtype: np.dtype | None = None


@dataclass(frozen=True)
class _Storage:
    key: str
    dtype: np.dtype
    numel: int


@dataclass(frozen=True)
class _Tensor:
    storage: _Storage
    offset: int
    size: tuple[int, ...]
    stride: tuple[int, ...]


class _Dict(dict):  # type: ignore[type-arg]
    """A dict the pickle built (an OrderedDict or a plain one); only plain values go in."""


_PUSH_CONST = {"NONE": None, "NEWTRUE": True, "NEWFALSE": False, "EMPTY_TUPLE": ()}
_PUSH_ARG = {"BININT", "BININT1", "BININT2", "LONG1", "SHORT_BINUNICODE", "BINUNICODE"}
_PUSH_ARG |= {"BINUNICODE8", "BINFLOAT"}
_TUPLE_N = {"TUPLE1": 1, "TUPLE2": 2, "TUPLE3": 3}


def _ascii(value: Any, n: int = 80) -> str:
    return ascii(value)[:n]


class _Machine:
    def __init__(self, limits: TensorLimits):
        self.limits = limits
        self.storages: dict[str, _Storage] = {}

    def run(self, data: bytes) -> Any:
        stack: list[Any] = []
        marks: list[int] = []
        memo: dict[int, Any] = {}
        try:
            for count, (opcode, arg, _pos) in enumerate(pickletools.genops(data)):
                if count >= self.limits.max_opcodes:
                    raise _Refused(f"more than {self.limits.max_opcodes:,} pickle operations")
                name = opcode.name
                if name == "STOP":
                    if len(stack) != 1 or marks:
                        raise _Refused("a malformed pickle")
                    return stack.pop()
                self._step(name, arg, stack, marks, memo)
        except _Refused:
            raise
        except (ValueError, IndexError, KeyError, TypeError, EOFError) as err:
            raise _Refused(f"a malformed pickle: {' '.join(str(err).split())[:120]}") from None
        raise _Refused("a pickle without STOP")

    def _step(
        self, name: str, arg: Any, stack: list[Any], marks: list[int], memo: dict[int, Any]
    ) -> None:
        if name == "PROTO":
            if not 2 <= arg <= 5:
                raise _Refused(f"pickle protocol {arg}")
        elif name == "FRAME":
            pass
        elif name in _PUSH_CONST:
            stack.append(_PUSH_CONST[name])
        elif name in _PUSH_ARG:
            stack.append(arg)
        elif name == "MARK":
            marks.append(len(stack))
        elif name in _TUPLE_N:
            n = _TUPLE_N[name]
            if len(stack) < n:
                raise _Refused("a malformed pickle")
            items = tuple(stack[len(stack) - n :])
            del stack[len(stack) - n :]
            stack.append(items)
        elif name == "TUPLE":
            start = marks.pop()
            items = tuple(stack[start:])
            del stack[start:]
            stack.append(items)
        elif name == "EMPTY_DICT":
            stack.append(_Dict())
        elif name == "SETITEM":
            value, key = stack.pop(), stack.pop()
            self._set(stack[-1], key, value)
        elif name == "SETITEMS":
            start = marks.pop()
            items = stack[start:]
            del stack[start:]
            if len(items) % 2:
                raise _Refused("a malformed pickle")
            for i in range(0, len(items), 2):
                self._set(stack[-1], items[i], items[i + 1])
        elif name in ("BINPUT", "LONG_BINPUT"):
            memo[arg] = stack[-1]
        elif name == "MEMOIZE":
            memo[len(memo)] = stack[-1]
        elif name in ("BINGET", "LONG_BINGET"):
            stack.append(memo[arg])
        elif name in ("GLOBAL", "STACK_GLOBAL"):
            if name == "GLOBAL":
                module, _, attr = str(arg).partition(" ")
            else:
                attr, module = stack.pop(), stack.pop()
                if not (isinstance(module, str) and isinstance(attr, str)):
                    raise _Refused("a malformed pickle")
            stack.append(self._global(module, attr))
        elif name == "BINPERSID":
            stack.append(self._storage(stack.pop()))
        elif name == "REDUCE":
            args, func = stack.pop(), stack.pop()
            if not (isinstance(func, _Global) and func.dtype is None and isinstance(args, tuple)):
                raise _Refused("a call torch.save does not write")
            stack.append(self._reduce(func.role, args))
        elif name == "BUILD":
            state = stack.pop()
            # OrderedDict's state: torch's _metadata (module versions), plain values only.
            if not (isinstance(stack[-1], _Dict) and isinstance(state, _Dict)):
                raise _Refused("a BUILD torch.save does not write")
            if set(state) - {"_metadata"}:
                raise _Refused(f"an object state {_ascii(sorted(state))}")
        else:
            raise _Refused(f"the pickle opcode {name}")

    def _global(self, module: str, attr: str) -> _Global:
        role = _CALLABLES.get((module, attr))
        if role is not None:
            return _Global(role)
        if module == "torch" and attr in _STORAGES:
            return _Global("storage", _STORAGES[attr])
        # ascii(): the names come from the file; no control characters reach a terminal.
        raise _Refused(f"it names {_ascii(f'{module}.{attr}', 160)}")

    @staticmethod
    def _set(target: Any, key: Any, value: Any) -> None:
        if not isinstance(target, _Dict) or not isinstance(key, str | int):
            raise _Refused("a malformed pickle")
        if isinstance(value, _Global):
            raise _Refused("a dict value torch.save does not write")
        target[key] = value

    def _storage(self, pid: Any) -> _Storage:
        if not (
            isinstance(pid, tuple)
            and len(pid) == 5
            and pid[0] == "storage"
            and isinstance(pid[1], _Global)
            and pid[1].dtype is not None
            and isinstance(pid[2], str)
            and isinstance(pid[3], str)
            and _count(pid[4])
        ):
            raise _Refused(f"a persistent id torch.save does not write ({_ascii(pid)})")
        key, dtype, numel = pid[2], pid[1].dtype, pid[4]
        if not (key.isascii() and key.isalnum()):
            raise _Refused(f"the storage key {_ascii(key)}")
        known = self.storages.get(key)
        if known is None:
            if len(self.storages) >= self.limits.max_storages:
                raise _Refused(f"more than {self.limits.max_storages} storages")
            known = self.storages[key] = _Storage(key, dtype, numel)
            total = sum(s.numel for s in self.storages.values())
            if total > self.limits.max_elements:
                raise _Refused(
                    f"storages of {total:,} numbers; at most {self.limits.max_elements:,} are "
                    "read (a policy network is far smaller)"
                )
        elif known != _Storage(key, dtype, numel):
            raise _Refused(f"storage {key} declared twice, differently")
        return known

    def _reduce(self, role: str, args: tuple[Any, ...]) -> Any:
        if role == "ordered_dict":
            if args != ():
                raise _Refused("a call of OrderedDict torch.save does not write")
            return _Dict()
        if role == "rebuild_tensor":
            # (storage, offset, size, stride, requires_grad, backward_hooks[, metadata])
            if not (
                len(args) in (6, 7)
                and isinstance(args[0], _Storage)
                and _count(args[1])
                and _ints(args[2])
                and _ints(args[3])
                and len(args[2]) == len(args[3])
                and isinstance(args[4], bool)
                and isinstance(args[5], _Dict)
                and not args[5]
                and (len(args) == 6 or args[6] is None or isinstance(args[6], _Dict))
            ):
                raise _Refused("a call of _rebuild_tensor_v2 torch.save does not write")
            return _Tensor(args[0], args[1], args[2], args[3])
        if role == "rebuild_parameter":
            if not (len(args) == 3 and isinstance(args[0], _Tensor) and isinstance(args[2], _Dict)):
                raise _Refused("a call of _rebuild_parameter torch.save does not write")
            return args[0]
        raise _Refused(f"a call of {role}")


def _count(n: Any) -> bool:
    return isinstance(n, int) and not isinstance(n, bool) and n >= 0


def _ints(t: Any) -> bool:
    return isinstance(t, tuple) and len(t) <= 8 and all(_count(n) for n in t)


def read_state_dict(
    data: bytes, where: str, limits: TensorLimits = TensorLimits()
) -> dict[str, np.ndarray]:
    """The tensors of the ``torch.save`` zip ``data`` (bytes), by state-dict key, as numpy
    arrays of the tensors' dtypes; non-tensor values are left out. See the module docstring."""
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile as err:
        raise ValueError(f"{where} is not a torch.save zip archive ({err})") from None
    with archive:
        try:
            return _read_archive(archive, where, limits)
        except _Refused as err:
            raise ValueError(
                f"{where} holds something other than plain tensors ({err}); lowdim never "
                "unpickles a file, refusing it"
            ) from None
        except (zipfile.BadZipFile, OSError, EOFError, RuntimeError, NotImplementedError) as err:
            raise ValueError(f"{where} is damaged ({' '.join(str(err).split())[:120]})") from None


def _read_archive(
    archive: zipfile.ZipFile, where: str, limits: TensorLimits
) -> dict[str, np.ndarray]:
    infos = archive.infolist()
    if len(infos) > limits.max_members:
        raise ValueError(f"{where} holds {len(infos)} members; at most {limits.max_members}")
    by_name = {info.filename: info for info in infos}
    pickles = [name for name in by_name if name.endswith("/data.pkl") and name.count("/") == 1]
    if len(pickles) != 1:
        raise ValueError(
            f"{where} is not a torch.save archive (it has {len(pickles)} <name>/data.pkl members)"
        )
    prefix = pickles[0][: -len("data.pkl")]
    info = by_name[pickles[0]]
    if info.file_size > limits.max_pickle_bytes:
        raise ValueError(f"{where}: its data.pkl declares {info.file_size:,} bytes; too large")
    order = "little"
    if prefix + "byteorder" in by_name:
        order = archive.read(prefix + "byteorder").decode("ascii", "replace").strip()
        if order not in ("little", "big"):
            raise ValueError(f"{where}: byteorder {_ascii(order)} is neither little nor big")
    machine = _Machine(limits)
    state = machine.run(archive.read(info))
    if not isinstance(state, _Dict):
        raise ValueError(f"{where} does not hold a state dict (a dict of tensors)")
    arrays: dict[str, np.ndarray] = {}
    buffers: dict[str, np.ndarray] = {}
    for key, value in state.items():
        if not isinstance(value, _Tensor):
            continue
        storage = value.storage
        if storage.key not in buffers:
            buffers[storage.key] = _storage_bytes(archive, by_name, prefix, storage, order, where)
        arrays[str(key)] = _cut(buffers[storage.key], value, f"{where} tensor {_ascii(key)}")
    return arrays


def _storage_bytes(
    archive: zipfile.ZipFile,
    by_name: dict[str, zipfile.ZipInfo],
    prefix: str,
    storage: _Storage,
    order: str,
    where: str,
) -> np.ndarray:
    name = f"{prefix}data/{storage.key}"
    info = by_name.get(name)
    if info is None:
        raise ValueError(f"{where} lacks the storage member {_ascii(name)}")
    nbytes = storage.numel * storage.dtype.itemsize
    # Both sizes are checked before a byte is read: the declared one (bounded by the limits
    # when it was parsed) and the one the zip directory gives.
    if info.file_size != nbytes:
        raise ValueError(
            f"{where}: storage {storage.key} declares {storage.numel:,} values "
            f"({nbytes:,} bytes) but its member holds {info.file_size:,} bytes; the file is "
            "damaged"
        )
    with archive.open(info) as f:
        raw = f.read(nbytes + 1)
    if len(raw) != nbytes:
        raise ValueError(f"{where}: storage {storage.key} ends early; the file is damaged")
    dtype = storage.dtype if order == "little" else storage.dtype.newbyteorder(">")
    return np.frombuffer(raw, dtype=dtype).astype(storage.dtype.newbyteorder("="))


def _cut(flat: np.ndarray, tensor: _Tensor, where: str) -> np.ndarray:
    """The tensor's view of its storage, after checking that it lies inside it."""
    size, stride = tensor.size, tensor.stride
    n = math.prod(size)
    if n == 0:
        return np.zeros(size, dtype=flat.dtype)
    last = tensor.offset + sum((s - 1) * st for s, st in zip(size, stride, strict=True))
    if last >= flat.size:
        raise ValueError(
            f"{where} of shape {size} reaches element {last:,} of a storage of {flat.size:,}; "
            "the file is damaged"
        )
    item = flat.itemsize
    view = np.lib.stride_tricks.as_strided(
        flat[tensor.offset :], shape=size, strides=tuple(st * item for st in stride)
    )
    return np.array(view)  # a copy: no array shares the file's buffer
