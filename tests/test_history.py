"""History: live (one row per trigger, any slice size) == offline lagged arrays, row by row."""

import numpy as np
import pytest

from fsae_wheelload.history import DEFAULT_LAGS, History, lagged


def test_live_equals_offline_row_by_row():
    rng = np.random.default_rng(0)
    rows = rng.standard_normal((173, 7)).astype(np.float32)
    off = lagged(rows, DEFAULT_LAGS)
    assert off.shape == (173, len(DEFAULT_LAGS), 7)
    h = History(DEFAULT_LAGS, 7)
    for i in range(rows.shape[0]):
        np.testing.assert_array_equal(h.push(rows[i:i + 1])[0], off[i])
    # slices of mixed sizes, including ones shorter and longer than the deepest lag
    h.reset()
    got, i = [], 0
    for n in (1, 3, 60, 2, 51, 1, 55):
        got.append(h.push(rows[i:i + n]).copy())
        i += n
    np.testing.assert_array_equal(np.concatenate(got), off[:i])


def test_edge_padding_and_lags():
    rows = np.arange(60, dtype=np.float32)[:, None]
    off = lagged(rows, (0, 5, 50))
    assert off[0].ravel().tolist() == [0, 0, 0]
    assert off[7].ravel().tolist() == [7, 2, 0]
    assert off[59].ravel().tolist() == [59, 54, 9]
    with pytest.raises(ValueError):
        lagged(rows, (5, 10))


def test_lag_index_then_append_equals_push():
    """The fused graph's way (gather [ring; row] at lag_index_into, compute the row, append it) ==
    push, row by row from a run's first row, mixed with pushes of slices; tail() == the last rows."""
    rng = np.random.default_rng(1)
    rows = rng.standard_normal((140, 5)).astype(np.float32)
    off = lagged(rows, DEFAULT_LAGS)
    h = History(DEFAULT_LAGS, 5)
    idx = np.zeros(len(DEFAULT_LAGS), np.int64)
    i = 0
    while i < rows.shape[0]:
        if i % 37 == 36:  # a slice through push between single rows
            h.push(rows[i:i + 3])
            i += 3
            continue
        h.lag_index_into(idx)
        np.testing.assert_array_equal(np.concatenate([h.ring, rows[i:i + 1]])[idx], off[i])
        h.append(rows[i])
        i += 1
        keep = min(i, h.depth)
        np.testing.assert_array_equal(h.tail(), rows[i - keep:i])
    assert h.count == rows.shape[0]


def test_hold_keeps_lags_in_samples():
    """A shed trigger (no row computed) holds the last row: the next row's lags still count samples."""
    rows = np.arange(30, dtype=np.float32)[:, None]
    h = History((0, 2, 5), 1)
    for i in range(10):
        h.push(rows[i:i + 1])
    h.hold()  # sample 10 shed: row 9 stands in
    h.hold()  # sample 11 shed
    out = h.push(rows[12:13])[0].ravel().tolist()
    assert h.count == 13
    assert out == [12, 9, 7]  # lag 2 -> sample 10 (held row 9), lag 5 -> sample 7
    h.reset()
    h.hold()  # nothing to hold at a run's start
    assert h.count == 0
