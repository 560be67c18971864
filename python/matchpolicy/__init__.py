"""Match Policy from Python: the registration engine, ingest, the demo
library and the policy, over matchpolicy's Rust core.

    import matchpolicy as mp
    r = mp.register(source_xyz, target_xyz)          # numpy (N, 3), metres
    mp.ingest(["demos/*.mcap"], "lib/")              # recordings -> library
    table = mp.Library("lib/").samples()             # pyarrow.Table
    policy = mp.Policy("lib/", seeds=5)
    preds = policy.predict("test/ep0.mcap")          # pyarrow.Table
    mp.poses(preds)                                  # (rows, 4, 4), NaN where none

Rust errors raise ``MatchPolicyError`` with the Rust message (file, topic
and cause). Every call releases the GIL while Rust works.
"""

from __future__ import annotations

import numpy as np

from ._native import (
    Library,
    MatchPolicyError,
    Policy,
    RegistrationResult,
    __version__,
    content_hash,
    generate,
    ingest,
    register,
)

__all__ = [
    "Library",
    "MatchPolicyError",
    "Policy",
    "RegistrationResult",
    "__version__",
    "content_hash",
    "generate",
    "ingest",
    "poses",
    "register",
]


def poses(table, column: str = "tcp") -> np.ndarray:
    """A pose column (row-major 4x4 lists, as the library and the
    predictions store them) as an (N, 4, 4) array; NaN where null."""
    col = table.column(column).combine_chunks()
    n = len(col)
    out = np.full((n, 4, 4), np.nan)
    if n == 0:
        return out
    # A fixed-size list keeps 16 slots per row, nulls included.
    values = col.values.slice(col.offset * 16, n * 16)
    flat = np.asarray(values.to_numpy(zero_copy_only=False), dtype=float)
    out[:] = flat.reshape(n, 4, 4)
    out[np.asarray(col.is_null().to_numpy(zero_copy_only=False), dtype=bool)] = np.nan
    return out
