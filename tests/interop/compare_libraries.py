"""Two libraries ingested from the same session written by different
writers must hold the same demo samples: same keys, parts and poses (the
source name, hash and creation time may differ).

With --colour-tolerance X (a lossy codec between them), colours may
differ by a mean of X levels (but must differ: the codec was used), and
everything else must still be identical.

usage: compare_libraries.py LIB_A LIB_B [--colour-tolerance X]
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


def main(a, b, tol=None):
    ra, rb = rows(a), rows(b)
    worst = 0.0
    assert len(ra) == len(rb), (len(ra), len(rb))
    points = 0
    for x, y in zip(ra, rb):
        for c in SAME:
            assert x[c] == y[c], (c, x[c], y[c])
        for c in CLOUDS:
            assert (x[c] is None) == (y[c] is None), c
            if x[c] is None:
                continue
            u, v = np.asarray(x[c], dtype=float), np.asarray(y[c], dtype=float)
            if tol is not None and c.endswith("colors"):
                assert u.shape == v.shape, (c, x["key"])
                err = float(np.abs(u - v).mean())
                assert err <= tol, (c, x["key"], err)
                worst = max(worst, err)
            else:
                assert np.array_equal(u, v), (c, x["key"])
        for c in ["t_a", "t_b"]:
            assert np.allclose(x[c], y[c], atol=1e-12), (c, x["key"])
        points += len(x["a_points"]) + len(x["b_points"])
    if tol is None:
        print(f"{len(ra)} samples identical ({points} points) from both writers")
    else:
        assert worst > 0, "colours are identical: the lossy topics were not the ones read"
        print(f"{len(ra)} samples with identical geometry ({points} points), colours within {worst:.2f} levels")


if __name__ == "__main__":
    tol = float(sys.argv[4]) if len(sys.argv) > 4 and sys.argv[3] == "--colour-tolerance" else None
    main(sys.argv[1], sys.argv[2], tol)
