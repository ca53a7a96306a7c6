"""Box meshes (paper Section 2.1, Algorithm 1) and fast exact mesh sizes.

A *box mesh* of box size ``d`` covers a set of states with the axis-aligned boxes of an
infinite grid anchored at the origin: a state ``s`` belongs to the box whose integer key is
``round(s / d)`` (element-wise). Only the boxes that some state falls into are kept, with a
count per box, so a mesh is a hash table ``key -> count`` and building it is O(n). The *mesh
size* is the number of distinct keys; how it grows as ``d`` shrinks is what the mesh dimension
(:mod:`lowdim.dims.meshdim`) measures.

Rounding is NumPy's ``rint``: round half to even, exactly like Python's built-in ``round``, so
keys agree with a plain ``{tuple(round(v / d) for v in s)}`` per-point reference bit for bit.

Counting distinct keys fast, without a Python loop over states (:func:`mesh_sizes`):

1. The keys ``k = rint(x / d)`` are integers stored in float64. The range of column ``j`` is
   known without scanning the keys: rounding is monotone, so ``min_j k = rint(min_j x / d)``.
2. Shift each column to start at 0 and pack columns *mixed-radix* into codes: column ``j`` gets
   the stride ``prod(span of the columns before it in its chunk)``. A chunk holds columns until
   the product of their spans would pass 2**53, so every code is an integer below 2**53 and the
   packing is exact in float64 and collision-free by construction. Few chunks (the usual
   case) are packed by one small matrix product; wide data (thousands of columns, thousands
   of chunks) sums each chunk's weighted columns with ``np.add.reduceat`` instead, so no
   (chunks x columns) matrix is ever built.
3. One chunk: the codes are the keys; sort and count. Several chunks: combine the chunk codes
   with a multiplicative hash, keep its high bits and put the state's index in the low bits,
   sort these uint64 words and count distinct hashes. Distinct hashes imply distinct keys, so
   when every hash differs the count is exact. When some hashes repeat, the index bits say
   which states to compare, and the repeated pairs are checked code by code; a genuine
   collision (never seen in practice) falls back to ``np.unique(..., axis=0)`` on the codes.
   The count is therefore always exact.

Extra memory is a few arrays of the data's size, whatever the box size and however wide the
data (a 5 x 200,000 trajectory: tens of MB, not the square of its 200,000 columns).

Short trajectories (the training loop's 800 x 17 states) spend most of that time in NumPy's
per-call overhead, so :func:`lowdim.dims.mesh_dimension` counts them a block of box sizes at a
time (``_BlockMeshSizeCounter``): the same exact counts from a few calls on ``(box sizes,
states, dims)`` arrays, whose size is capped at ``_BLOCK_ELEMENTS``.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

__all__ = ["BoxMesh", "as_trajectory", "mesh_sizes"]

# Mixed-radix codes stay below this bound so float64 represents them (and all partial sums of
# the packing product) exactly.
_EXACT_FLOAT_INT = 2**53

# Up to this many states the hash keeps 40+ bits next to the state index (see _sort_hashes).
_TAGGED_SORT_MAX_STATES = 2**24

# Odd 64-bit multipliers for combining chunk codes (fixed: results never depend on a seed).
_HASH_MULTIPLIERS = np.array(
    [
        0x9E3779B97F4A7C15,
        0xC2B2AE3D27D4EB4F,
        0x165667B19E3779F9,
        0xD6E8FEB86659FD93,
        0xFF51AFD7ED558CCD,
        0xC4CEB9FE1A85EC53,
        0x94D049BB133111EB,
        0xBF58476D1CE4E5B9,
    ],
    dtype=np.uint64,
)


def as_trajectory(x: Any, min_states: int = 2, *, name: str = "x") -> np.ndarray:
    """Check a trajectory and return it as a float64 array of shape ``(n_states, n_dims)``.

    A 1-D array is one dimension (a column). Raises ``ValueError`` naming the problem for
    non-numeric data (strings, objects, complex numbers), arrays that are not 1-D or 2-D,
    arrays with no state or no dimension, fewer than ``min_states`` states, and NaN or inf.
    Every estimator in :mod:`lowdim.dims` validates through here, so other modules can call it
    to raise the same errors.
    """
    try:
        arr = np.asarray(x)
    except (ValueError, TypeError) as err:  # ragged nested lists, for instance
        raise ValueError(
            f"{name} must be an array of shape (n_states, n_dims); could not convert it: {err}"
        ) from None
    if arr.dtype.kind not in "biuf":
        raise ValueError(
            f"{name} must hold real numbers, got dtype {arr.dtype} "
            f"(convert strings or objects to floats first)"
        )
    if arr.ndim == 0:
        raise ValueError(f"{name} must be 1-D or 2-D (n_states, n_dims), got a scalar")
    if arr.ndim > 2:
        raise ValueError(
            f"{name} must be 1-D or 2-D (n_states, n_dims), got a {arr.ndim}-D array of "
            f"shape {arr.shape}; reshape it to (n_states, n_dims)"
        )
    if arr.ndim == 1:
        arr = arr.reshape(-1, 1)
    n_states, n_dims = arr.shape
    if n_states == 0:
        raise ValueError(f"{name} is empty (no states); need at least {min_states} states")
    if n_dims == 0:
        raise ValueError(f"{name} has {n_states} states but no dimensions (shape {arr.shape})")
    if n_states < min_states:
        raise ValueError(
            f"{name} has {n_states} state{'s' if n_states != 1 else ''}; "
            f"need at least {min_states} states"
        )
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if not np.isfinite(arr).all():
        n_nan = int(np.isnan(arr).sum())
        n_inf = int(np.isinf(arr).sum())
        what = " and ".join(
            part
            for part, count in (("NaN", n_nan), ("inf", n_inf))
            if count  # name only what is there
        )
        first_row = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise ValueError(
            f"{name} contains {what} ({n_nan + n_inf} non-finite values, first in state "
            f"{first_row}); drop or fill those states first"
        )
    return arr


def _check_box_size(d: Any) -> float:
    d = float(d)
    if not (np.isfinite(d) and d > 0):
        raise ValueError(f"box size must be a positive finite number, got {d!r}")
    return d


def _overflow_error(d: float, x_abs_max: float) -> ValueError:
    return ValueError(
        f"box size {d:g} is too small for states of magnitude {x_abs_max:g}: x / d overflows "
        f"float64; rescale the states or use a larger box size"
    )


class _MeshSizeCounter:
    """Counts the boxes of one trajectory for box size after box size.

    Holds what every box size reuses: the states transposed (so column operations run over
    contiguous memory), each column's min and max, and a scratch buffer for the keys.
    """

    def __init__(self, x: np.ndarray):
        self.states = x
        self.columns = np.ascontiguousarray(x.T)
        self.col_min = self.columns.min(axis=1)
        self.col_max = self.columns.max(axis=1)
        self.n_states = x.shape[0]
        self._keys = np.empty_like(self.columns)

    def count(self, d: float) -> int:
        n_states = self.n_states
        with np.errstate(over="ignore", invalid="ignore"):  # inf - inf: raised just below
            lo = np.rint(self.col_min / d)
            hi = np.rint(self.col_max / d)
            span = hi - lo + 1.0  # inf for keys near the float64 limit: the huge-key path
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise _overflow_error(d, float(np.abs(self.states).max()))
        varying = np.flatnonzero(span > 1.0)
        if varying.size == 0:
            return 1  # every state in one box
        if max(np.abs(lo).max(), np.abs(hi).max(), span.max()) >= _EXACT_FLOAT_INT:
            return self._count_huge_keys(d)

        keys = self._keys
        np.divide(self.columns, d, out=keys)
        np.rint(keys, out=keys)
        np.subtract(keys, lo[:, None], out=keys)  # each column now runs over 0 .. span - 1

        codes = _pack(keys, span, varying)  # (n_chunks, n_states), exact integers below 2**53
        int_codes = codes.astype(np.int64)
        del codes
        if int_codes.shape[0] == 1:
            return _count_distinct(int_codes[0])

        sorted_hashes, state = _sort_hashes(_combine(int_codes))
        same = np.flatnonzero(sorted_hashes[1:] == sorted_hashes[:-1])
        if same.size == 0:
            return n_states  # distinct hashes imply distinct keys
        first, second = state[same], state[same + 1]
        if _rows_equal(int_codes, first, second):
            return n_states - int(same.size)
        # A genuine collision of the truncated hash: count the exact codes instead.
        return int(np.unique(int_codes.T, axis=0).shape[0])

    def _count_huge_keys(self, d: float) -> int:
        # Keys beyond 2**53 cannot be packed exactly; compare the float keys row by row.
        # Adding 0.0 turns -0.0 into 0.0 so both spellings of zero are one key.
        keys = np.rint(self.states / d) + 0.0
        return int(np.unique(keys, axis=0).shape[0])


# Up to this many varying columns the chunks are cut greedily in Python (the tightest packing:
# one chunk whenever the codes fit one); beyond it, from a vectorised bit budget (see _chunks).
_GREEDY_CHUNK_COLUMNS = 64

# A dense (chunks x columns) stride matrix is used while it has at most this many entries; wider
# data sums each chunk's columns with np.add.reduceat, in memory linear in the data.
_DENSE_STRIDE_ENTRIES = 2**16


def _chunks(width: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mixed-radix strides and chunk starts for columns of integer ``width`` (each >= 2).

    Returns ``(stride, starts, chunk)``: column ``j`` of the varying columns gets ``stride[j]``
    and belongs to chunk ``chunk[j]``; chunk ``c`` is the run of columns
    ``starts[c] .. starts[c + 1] - 1``. Every chunk's product
    of widths is at most 2**53, so its codes (and the partial sums that make them) are exact
    integers in float64 and distinct keys give distinct codes. Few columns are cut greedily;
    many are cut by a bit budget: with ``bits_j = ceil(log2 width_j)`` (exact, from frexp),
    chunk ``c`` takes the columns whose preceding bit total lies in ``[c B, (c + 1) B)``,
    ``B = 54 - max bits``, so a chunk's bits sum below ``B + max bits`` and its product to at
    most 2**53.
    """
    n = width.shape[0]
    if n <= _GREEDY_CHUNK_COLUMNS:
        strides: list[float] = []
        chunk_of: list[int] = []
        starts = [0]
        current = 1
        for j, w in enumerate(width.tolist()):
            w = int(w)
            if current * w > _EXACT_FLOAT_INT:
                starts.append(j)
                current = 1
            strides.append(float(current))
            chunk_of.append(len(starts) - 1)
            current *= w
        return np.array(strides), np.array(starts, dtype=np.intp), np.array(chunk_of)
    mantissa, exponent = np.frexp(width)
    bits = exponent - (mantissa == 0.5)  # width <= 2**bits, exactly
    budget = 54 - int(bits.max())  # >= 1: every width is below 2**53
    before = np.cumsum(bits) - bits  # bits of the columns before each one
    chunk = before // budget
    starts = np.flatnonzero(np.r_[True, chunk[1:] != chunk[:-1]])
    # Strides: the running product of the widths before each column within its chunk. A chunk
    # holds at most 53 columns (each width >= 2), so this takes at most 53 vector steps, and
    # every partial product is an integer of at most 2**53 (exact).
    position = np.arange(n) - np.repeat(starts, np.diff(np.r_[starts, n]))
    stride = np.ones(n)
    for p in range(1, int(position.max()) + 1):
        at = np.flatnonzero(position == p)
        stride[at] = stride[at - 1] * width[at - 1]
    return stride, starts, np.searchsorted(starts, np.arange(n), side="right") - 1


def _pack(keys: np.ndarray, span: np.ndarray, varying: np.ndarray) -> np.ndarray:
    """Chunk codes ``(n_chunks, n_states)`` of shifted keys ``keys`` (dims x states).

    ``keys[j]`` runs over ``0 .. span[j] - 1``; constant columns (span 1) are left out. Memory
    is linear in the data whatever the number of chunks.
    """
    stride, starts, chunk_of = _chunks(span[varying])
    n_chunks = starts.shape[0]
    if n_chunks == 1:  # the usual case, kept lean: one vector-matrix product
        row = np.zeros((1, keys.shape[0]))
        row[0, varying] = stride
        return row @ keys
    if n_chunks * keys.shape[0] <= _DENSE_STRIDE_ENTRIES:
        # Few chunks (the usual case): one matrix product over all columns.
        dense = np.zeros((n_chunks, keys.shape[0]))
        dense[chunk_of, varying] = stride
        return dense @ keys
    weighted = keys[varying]
    weighted *= stride[:, None]
    return np.add.reduceat(weighted, starts, axis=0)


def _rows_equal(int_codes: np.ndarray, first: np.ndarray, second: np.ndarray) -> bool:
    """Do states ``first[i]`` and ``second[i]`` have equal codes in every chunk, for all i?"""
    step = max(1, _DENSE_STRIDE_ENTRIES // max(1, int_codes.shape[0]))
    for start in range(0, first.shape[0], step):  # bounded temporaries
        a, b = first[start : start + step], second[start : start + step]
        if not np.array_equal(int_codes[:, a], int_codes[:, b]):
            return False
    return True


# Short trajectories (the training loop's 800 x 17) are dominated by NumPy's per-call overhead
# when counted one box size at a time, so they are counted a block of box sizes at a time:
# at most this many key elements (box sizes x states x dims) per block, a few MB of float64.
_BLOCK_ELEMENTS = 2**19

# Blocks pay off only when several box sizes fit in one; larger data is counted per box size.
_MIN_BLOCK_SIZES = 4

# The block packing keeps a dense (chunks x dims) stride matrix and one product per chunk over
# all dims, so its cost grows with the square of the dims: wide data is counted per box size.
_BLOCK_MAX_DIMS = 64


class _BlockMeshSizeCounter:
    """Counts the boxes of one short trajectory for a block of box sizes in one pass.

    The same exact count as :meth:`_MeshSizeCounter.count`, vectorised over box sizes. The
    keys ``rint(x / d)`` of column ``j`` lie in ``-r_j .. r_j`` with ``r_j`` read off the
    column's extremes, and ``r_j`` only shrinks as ``d`` grows. So one *balanced* mixed-radix
    packing (digits ``-r .. r``, no shift to 0 needed), built for the smallest box size of a
    group, packs every box size of the group exactly and injectively into float64 chunk codes,
    all with one matrix product. Two groups: box sizes whose codes fit one chunk (counted by
    one sort of code-and-state-index words, exact by construction) and the others (chunk codes
    hashed to one uint64, every pair of equal adjacent hashes checked code by code, and a
    genuine collision counted by ``np.unique`` on that box size's codes). Box sizes whose keys
    overflow or pass 2**51 are left to the per-size counter (``None``), so its errors are
    raised exactly where the one-at-a-time search would raise them.
    """

    def __init__(self, counter: _MeshSizeCounter):
        self.counter = counter
        self.states = counter.states
        n_states, n_dims = counter.states.shape
        self.max_block = _BLOCK_ELEMENTS // (n_states * n_dims)
        self.index_bits = max(1, (n_states - 1).bit_length())
        # Codes below this bound leave room for the state index in the low bits of a uint64.
        self.tag_bound = float(2 ** (64 - self.index_bits))
        self.state_index = np.arange(n_states, dtype=np.uint64)

    @classmethod
    def applies(cls, counter: _MeshSizeCounter) -> bool:
        n_states, n_dims = counter.states.shape
        return (
            n_states * n_dims * _MIN_BLOCK_SIZES <= _BLOCK_ELEMENTS
            and n_states <= _TAGGED_SORT_MAX_STATES
            and n_dims <= _BLOCK_MAX_DIMS
        )

    def counts(self, box_sizes: list[float]) -> list[int | None]:
        """Mesh size for each box size (``None``: count it with ``counter.count``)."""
        result: list[int | None] = []
        for start in range(0, len(box_sizes), self.max_block):
            result.extend(self._block(box_sizes[start : start + self.max_block]))
        return result

    def _block(self, box_sizes: list[float]) -> list[int | None]:
        d = np.array(box_sizes)
        counter = self.counter
        with np.errstate(over="ignore"):
            lo = np.rint(counter.col_min / d[:, None])  # (k, n_dims), as count() computes it
            hi = np.rint(counter.col_max / d[:, None])
        radius = np.maximum(np.abs(lo), np.abs(hi))
        # Rows with huge keys (or overflow: count() raises) go back to the per-size counter.
        # Below 2**51, every width 2 * radius + 1 is below 2**52 and fits a chunk alone.
        with np.errstate(invalid="ignore"):
            regular = (radius < _EXACT_FLOAT_INT / 4).all(axis=1)  # False for inf
        result: list[int | None] = [None] * len(box_sizes)
        one_box = (lo == hi).all(axis=1)
        for row in np.flatnonzero(regular & one_box).tolist():
            result[row] = 1  # every state in one box
        with np.errstate(over="ignore", invalid="ignore"):
            width = 2.0 * radius + 1.0  # keys lie in -radius .. radius
            code_range = width.prod(axis=1)  # exact below 2**53 (all partial products are)
        todo = regular & ~one_box
        # Two groups: box sizes whose codes fit one chunk, and the rest. Widths only shrink as
        # d grows, so the strides of a group's smallest box size serve the whole group.
        groups = [np.flatnonzero(todo & (code_range >= _EXACT_FLOAT_INT))]
        groups.append(np.flatnonzero(todo & (code_range < _EXACT_FLOAT_INT)))
        for rows in groups:
            if rows.size:
                reference = int(rows[np.argmin(d[rows])])
                sizes = self._group_sizes(d[rows], width[reference], code_range[reference])
                for row, size in zip(rows.tolist(), sizes, strict=True):
                    result[row] = size
        return result

    def _group_sizes(self, d: np.ndarray, width: np.ndarray, code_range: float) -> list[int]:
        """Mesh sizes for box sizes ``d`` whose keys all lie within ``-r .. r`` (``width``)."""
        strides = _balanced_strides(width.tolist())  # (n_chunks, n_dims)
        n_states = self.states.shape[0]
        # (box sizes, dims, states); one vector-matrix product per chunk packs all box sizes.
        keys = np.divide(self.counter.columns[None, :, :], d[:, None, None])
        np.rint(keys, out=keys)
        codes = np.stack([chunk @ keys for chunk in strides])  # exact, magnitude < 2**52
        int_codes = codes.astype(np.int64).view(np.uint64)  # (chunks, box sizes, states)

        # One-chunk codes spanning fewer than 2**(64 - index_bits) values are exact next to
        # the state index; the others are hashed, and equal hashes verified.
        exact = strides.shape[0] == 1 and code_range < self.tag_bound
        shift = np.uint64(self.index_bits)
        if exact:
            tagged = int_codes[0] << shift
        else:
            tagged = (_block_hashes(int_codes) >> shift) << shift
        tagged |= self.state_index
        # Sorting the words as signed integers (faster) still puts equal high bits side by
        # side: all that counting needs.
        tagged.view(np.int64).sort(axis=1)
        ordered = tagged >> shift  # codes or hashes, grouped; the low bits name the states
        same = ordered[:, 1:] == ordered[:, :-1]
        sizes = n_states - np.count_nonzero(same, axis=1)
        if not exact:
            for i in self._collided(int_codes, tagged, same):
                # A genuine collision of the truncated hash: count the exact codes instead.
                sizes[i] = np.unique(int_codes[:, i].T, axis=0).shape[0]
        return sizes.tolist()

    def _collided(self, int_codes: np.ndarray, tagged: np.ndarray, same: np.ndarray) -> list[int]:
        """Box sizes where a pair of equal adjacent hashes has different codes.

        Distinct hashes imply distinct keys, and equal hashes of equal codes are equal keys,
        so every other box size's count ``n_states - (equal adjacent pairs)`` is exact.
        """
        row, pos = np.nonzero(same)
        if row.size == 0:
            return []
        low_bits = np.uint64((1 << self.index_bits) - 1)
        first = (tagged[row, pos] & low_bits).astype(np.intp)
        second = (tagged[row, pos + 1] & low_bits).astype(np.intp)
        differ = (int_codes[:, row, first] != int_codes[:, row, second]).any(axis=0)
        if not differ.any():
            return []
        return np.unique(row[differ]).tolist()


def _balanced_strides(width: list[float]) -> np.ndarray:
    """Balanced mixed-radix strides ``(n_chunks, n_dims)`` for keys in ``-r .. r`` per column.

    ``width`` is ``2 r + 1`` per column (each below 2**52). A chunk takes columns in order
    while the product of their widths stays below 2**53 (a float product of exact integers is
    below 2**53 exactly when the integer product is), so every code, and every partial sum of
    the packing product, is an integer of magnitude below 2**52: exact in float64 whatever
    order the matrix product sums in. Keys that lie in narrower ranges (larger box sizes) are
    packed as exactly and as injectively.
    """
    rows: list[list[float]] = []
    row = [0.0] * len(width)
    stride = 1.0
    for j, w in enumerate(width):
        if w == 1.0:
            continue  # keys all 0: stride 0
        if stride * w >= _EXACT_FLOAT_INT:
            rows.append(row)
            row = [0.0] * len(width)
            stride = 1.0
        row[j] = stride
        stride *= w
    rows.append(row)
    return np.array(rows)


def _block_hashes(int_codes: np.ndarray) -> np.ndarray:
    """One uint64 hash per (box size, state) from its chunk codes ``(chunks, k, n_states)``."""
    n_chunks = int_codes.shape[0]
    multipliers = np.resize(_HASH_MULTIPLIERS, n_chunks)
    hashes = int_codes[0] * multipliers[0]
    for i in range(1, n_chunks):
        hashes += int_codes[i] * multipliers[i]
        hashes ^= hashes >> np.uint64(29)  # mix high bits down so chunks do not cancel
    return hashes


def _combine(int_codes: np.ndarray) -> np.ndarray:
    """One uint64 hash per state from several chunk codes (wrapping multiply-add)."""
    codes = int_codes.view(np.uint64)
    n_chunks = codes.shape[0]
    if n_chunks > _HASH_MULTIPLIERS.shape[0]:
        return _combine_many(codes)
    multipliers = np.resize(_HASH_MULTIPLIERS, n_chunks)
    hashes = codes[0] * multipliers[0]
    for i in range(1, n_chunks):
        hashes += codes[i] * multipliers[i]
        hashes ^= hashes >> np.uint64(29)  # mix high bits down so chunks do not cancel
    return hashes


def _combine_many(codes: np.ndarray) -> np.ndarray:
    """The hash for wide data (thousands of chunks): each chunk code is mixed with its own
    multiplier and the results are summed (wrapping), all in a few whole-array operations
    instead of a Python loop over chunks. Equal sums of different codes are caught by the
    exact verification, like any other collision."""
    n_chunks = codes.shape[0]
    with np.errstate(over="ignore"):
        index = np.arange(n_chunks, dtype=np.uint64)[:, None]
        multipliers = (index * _HASH_MULTIPLIERS[0] + _HASH_MULTIPLIERS[3]) | np.uint64(1)
        mixed = codes * multipliers
        mixed ^= mixed >> np.uint64(29)
        mixed *= _HASH_MULTIPLIERS[4]
        mixed ^= mixed >> np.uint64(32)
        return mixed.sum(axis=0, dtype=np.uint64)


def _sort_hashes(hashes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sorted hashes and, for each, the state it came from.

    Up to ``_TAGGED_SORT_MAX_STATES`` states, hash and state index share one uint64 (hash in
    the high bits, index in the low ones), so one plain sort gives both; cheaper than an
    argsort. The hash loses the index's bits, which only makes a (verified) repeat a little
    likelier. Beyond that, the full hashes are argsorted.
    """
    n_states = hashes.shape[0]
    index_bits = max(1, (n_states - 1).bit_length())
    if n_states > _TAGGED_SORT_MAX_STATES:
        order = np.argsort(hashes)
        return hashes[order], order
    shift = np.uint64(index_bits)
    tagged = hashes >> shift
    tagged <<= shift
    tagged |= np.arange(n_states, dtype=np.uint64)
    tagged.sort()
    state = (tagged & np.uint64((1 << index_bits) - 1)).astype(np.intp)
    return tagged >> shift, state


def _count_distinct(values: np.ndarray) -> int:
    ordered = np.sort(values)
    return int(1 + np.count_nonzero(ordered[1:] != ordered[:-1]))


def mesh_sizes(x: Any, box_sizes: Any) -> np.ndarray:
    """Mesh size (number of occupied boxes) of trajectory ``x`` for each box size.

    Algorithm 1 of the paper, counted without building the hash table: see the module
    docstring. Exact: the result equals ``len({tuple(np.rint(s / d)) for s in x})`` for every
    ``d``. ``x`` is ``(n_states, n_dims)`` (1-D: one dimension); ``box_sizes`` is a positive
    number or array of them. Returns int64 counts shaped like ``box_sizes``.
    """
    states = as_trajectory(x)
    sizes = np.asarray(box_sizes, dtype=np.float64)
    counter = _MeshSizeCounter(states)
    counts = [counter.count(_check_box_size(d)) for d in sizes.ravel()]
    return np.array(counts, dtype=np.int64).reshape(sizes.shape)


class BoxMesh(Mapping):
    """Algorithm 1: the box mesh of trajectory ``x`` with box size ``d``, as ``key -> count``.

    Keys are tuples of Python ints, ``round(s / d)`` element-wise (a box's centre is
    ``key * d``); values are how many states fell in that box; ``len(mesh)`` is the mesh size.
    Iteration runs over keys in lexicographic order. The arrays behind the mapping are
    ``box_keys`` (n_boxes, n_dims) and ``box_counts`` (n_boxes,).
    """

    def __init__(self, x: Any, d: float):
        states = as_trajectory(x)
        self.box_size = _check_box_size(d)
        with np.errstate(over="ignore"):
            keys = np.rint(states / self.box_size) + 0.0  # + 0.0: -0.0 and 0.0 are one key
        if not np.isfinite(keys).all():
            raise _overflow_error(self.box_size, float(np.abs(states).max()))
        if np.abs(keys).max() < 2**62:
            keys = keys.astype(np.int64)
        self.box_keys, self.box_counts = np.unique(keys, axis=0, return_counts=True)
        self._table: dict[tuple[int, ...], int] | None = None

    @property
    def _lookup(self) -> dict[tuple[int, ...], int]:
        if self._table is None:  # built on first lookup: len() and the arrays need no dict
            keys = [tuple(int(v) for v in row) for row in self.box_keys.tolist()]
            self._table = dict(zip(keys, self.box_counts.tolist(), strict=True))
        return self._table

    def __getitem__(self, key: tuple[int, ...]) -> int:
        return self._lookup[tuple(key)]

    def __iter__(self) -> Iterator[tuple[int, ...]]:
        return iter(self._lookup)

    def __len__(self) -> int:
        return int(self.box_counts.shape[0])

    def centers(self) -> np.ndarray:
        """Box centres, ``key * d``, one row per box (the paper's form of the key)."""
        return self.box_keys * self.box_size

    def __repr__(self) -> str:
        return f"BoxMesh(d={self.box_size:g}, boxes={len(self)}, states={self.box_counts.sum()})"
