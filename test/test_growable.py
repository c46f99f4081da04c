import numpy as np

from posegraph_ros.core.growable import grow, grow_fields


def test_grow_returns_the_array_itself_while_it_fits():
    arr = np.arange(6.0).reshape(3, 2)
    assert grow(arr, 3) is arr
    assert grow(arr, 0, min_rows=64) is arr


def test_grow_doubles_keeps_rows_and_zero_fills():
    arr = np.arange(6, dtype=np.int64).reshape(3, 2)
    out = grow(arr, 4)
    assert out.shape == (6, 2) and out.dtype == np.int64
    np.testing.assert_array_equal(out[:3], arr)
    np.testing.assert_array_equal(out[3:], 0)
    assert grow(arr, 10).shape == (10, 2)  # more than double: exactly what is needed


def test_grow_from_empty_takes_the_minimum_capacity():
    info = np.zeros((0, 3, 3))
    assert grow(info, 1, min_rows=64).shape == (64, 3, 3)
    assert grow(info, 100, min_rows=64).shape == (100, 3, 3)
    assert grow(info, 1).shape == (1, 3, 3)


def test_grow_fields_grows_every_named_column_of_a_table():
    class Table:
        def __init__(self) -> None:
            self.a = np.ones(2)
            self.b = np.full((2, 3), 7, dtype=np.int8)
            self.c = np.ones(2)  # not named: untouched

    t = Table()
    grow_fields(t, ("a", "b"), 3)
    assert t.a.shape == (4,) and t.b.shape == (4, 3) and t.c.shape == (2,)
    np.testing.assert_array_equal(t.a, [1, 1, 0, 0])
    np.testing.assert_array_equal(t.b[:2], 7)
    np.testing.assert_array_equal(t.b[2:], 0)
