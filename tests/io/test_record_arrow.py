"""The estimates table's columns built from their buffers are what pyarrow.array builds (record.arrow_array)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from grf_audit.io.store import arrow_array


def test_arrow_array_is_pyarrows() -> None:
    rng = np.random.default_rng(2)
    for n in (0, 1, 7, 8, 9, 1001):
        x = rng.normal(size=(n, 3))
        x[rng.random((n, 3)) < 0.1] = np.nan
        cases = [
            x[:, 1],  # strided, with NaN
            np.ascontiguousarray(x[:, 0]),
            rng.integers(-(2**62), 2**62, n),
            rng.random(n) < 0.5,  # bits, any length
            rng.random(n).astype(np.float32),  # another dtype: pyarrow's own conversion
        ]
        for v in cases:
            got, ref = arrow_array(v), pa.array(v)
            assert got.type == ref.type and got.null_count == 0
            assert got.equals(ref) or (
                np.isnan(v).any() and np.array_equal(got.to_numpy(), v, equal_nan=True)
            )
