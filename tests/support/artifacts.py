"""A reference artifact for store tests: every dtype the stages write, and its digest."""

import numpy as np


def result():
    return {
        "flag": np.array([True, False, True]),
        "count": np.arange(-3, 4, dtype=np.int64) * (1 << 40),
        "xyz": np.array([[1.5, -0.0, np.nan], [np.inf, 1e-30, 3]], dtype=np.float32),
        "name": np.array(["héllo", "", "ünïcødé ✓"]),
        "scalar": np.float64(2.5),
        "zero_d": np.array(7, dtype=np.int16),
        "empty": np.zeros((0, 3), np.float32),
        "empty_str": np.array([], dtype="<U4"),
        "cams/c1/depth": np.arange(12, dtype=np.uint16).reshape(3, 4),
        "big": np.arange(1_100_000, dtype=np.float32),  # over 4 MB: more than one chunk
        "attrs": {"points_in": 6, "n": np.int64(3), "pair": (1, 2), "nested": {"k": [0.5, None, True]},
                  "partitions": ["0", "1"], "flags": [{"kind": "dark"}]},
    }


ATTRS_BACK = {"points_in": 6, "n": 3, "pair": [1, 2], "nested": {"k": [0.5, None, True]},
              "partitions": ["0", "1"], "flags": [{"kind": "dark"}]}
# The output digest of result(), as the store computed it before it had backends: a change of
# the digest recipe would rebuild every store, so it must be deliberate.
GOLDEN = "d65d4ff67b946b8f64f52fe8a6b94dd9"


def same_array(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype.str == b.dtype.str and a.shape == b.shape and a.tobytes() == b.tobytes()
