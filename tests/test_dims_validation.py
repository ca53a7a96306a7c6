"""Every estimator rejects bad trajectories with a ValueError that names the problem."""

from __future__ import annotations

import numpy as np
import pytest

from lowdim.dims import (
    BoxMesh,
    as_trajectory,
    madogram,
    mesh_dimension,
    mesh_sizes,
    variation_dimension,
    variogram,
)

ESTIMATORS = {
    "BoxMesh": lambda x: BoxMesh(x, 0.1),
    "mesh_sizes": lambda x: mesh_sizes(x, [0.1, 1.0]),
    "mesh_dimension": mesh_dimension,
    "madogram": madogram,
    "variogram": variogram,
    "variation_dimension": lambda x: variation_dimension(x, 1.5, norm="authors"),
}

with_nan = np.ones((10, 3))
with_nan[4, 1] = np.nan
with_inf = np.ones((10, 3))
with_inf[2, 0] = -np.inf

BAD = {
    "nan": (with_nan, "NaN"),
    "inf": (with_inf, "inf"),
    "empty": (np.empty((0, 3)), "empty"),
    "empty-1d": ([], "empty"),
    "one state": (np.ones((1, 3)), "1 state;"),
    "3-D": (np.ones((4, 3, 2)), "3-D"),
    "strings": (np.array([["a", "b"], ["c", "d"], ["e", "f"]]), "real numbers"),
    "objects": (np.array([{}, {}, {}], dtype=object), "real numbers"),
    "complex": (np.ones((5, 2), dtype=complex), "real numbers"),
    "scalar": (3.0, "scalar"),
    "no dims": (np.empty((5, 0)), "no dimensions"),
    "ragged": ([[1.0, 2.0], [3.0]], "could not convert"),
}


@pytest.mark.parametrize("estimator", list(ESTIMATORS))
@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_raises_value_error_naming_the_problem(estimator, case):
    x, match = BAD[case]
    with pytest.raises(ValueError, match=match):
        ESTIMATORS[estimator](x)


def test_as_trajectory_shapes_and_dtypes():
    assert as_trajectory([1, 2, 3]).shape == (3, 1)
    out = as_trajectory(np.arange(6, dtype=np.int32).reshape(3, 2))
    assert out.dtype == np.float64 and out.flags.c_contiguous
    assert as_trajectory(np.array([[True], [False]])).tolist() == [[1.0], [0.0]]
    with pytest.raises(ValueError, match="need at least 3 states"):
        as_trajectory(np.zeros((2, 2)), min_states=3)
    with pytest.raises(ValueError, match=r"^obs contains NaN"):
        as_trajectory(with_nan, name="obs")


def test_nan_message_says_where():
    with pytest.raises(ValueError, match="first in state 4"):
        mesh_dimension(with_nan)
