"""Two libraries ingested from the same session written by different
writers must hold the same demo samples: same keys, parts and poses (the
source name, hash and creation time may differ).

usage: compare_libraries.py LIB_A LIB_B
"""

import sys

import numpy as np
import pyarrow.dataset as ds

SAME = ["task", "step", "phase", "key", "object", "placement", "voxel"]
CLOUDS = ["a_points", "b_points", "a_colors", "b_colors"]


def rows(root):
    t = ds.dataset(root, format="parquet", partitioning="hive").to_table()
    out = sorted(t.to_pylist(), key=lambda r: (r["step"], r["phase"]))
    assert out, f"{root}: no samples"
    return out


def main(a, b):
    ra, rb = rows(a), rows(b)
    assert len(ra) == len(rb), (len(ra), len(rb))
    points = 0
    for x, y in zip(ra, rb):
        for c in SAME:
            assert x[c] == y[c], (c, x[c], y[c])
        for c in CLOUDS:
            assert (x[c] is None) == (y[c] is None), c
            if x[c] is not None:
                assert np.array_equal(np.asarray(x[c]), np.asarray(y[c])), (c, x["key"])
        for c in ["t_a", "t_b"]:
            assert np.allclose(x[c], y[c], atol=1e-12), (c, x["key"])
        points += len(x["a_points"]) + len(x["b_points"])
    print(f"{len(ra)} samples identical ({points} points) from both writers")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
