"""Reads mp-infer's predictions file as a user would, with DuckDB and pandas,
and checks its demo candidates: every row lists the demos registered for
its key, and the chosen demo is the one of the lowest score among them.

usage: read_predictions.py PREDICTIONS.parquet MIN_ROWS
"""
import sys

import duckdb
import pandas as pd
import pyarrow.parquet as pq

path, min_rows = sys.argv[1], int(sys.argv[2])

rows = pq.read_table(path).to_pylist()
assert len(rows) >= min_rows, f"{len(rows)} rows, expected at least {min_rows}"
for r in rows:
    cands = r["candidates"]
    assert cands, f"step {r['step']} {r['phase']}: no candidates"
    best = min(cands, key=lambda c: c["score"])
    assert best["demo"] == r["demo"], f"chosen {r['demo']}, lowest score {best}"
    assert all(0.0 <= c["fitness"] <= 1.0 and c["score"] >= 0.0 for c in cands), cands

# DuckDB reads the nested column as a list of structs, unnested in SQL.
con = duckdb.connect()
n, listed, chosen = con.execute(
    """SELECT count(DISTINCT (episode, step, phase)), count(*), count(*) FILTER (WHERE c.demo = demo)
       FROM (SELECT episode, step, phase, demo, unnest(candidates) AS c FROM read_parquet(?))""",
    [path],
).fetchone()
assert n == len(rows), (n, len(rows))
assert listed == sum(len(r["candidates"]) for r in rows), listed
assert chosen == len(rows), "each row's chosen demo is among its candidates once"

# pandas: a list of dicts per row.
df = pd.read_parquet(path)
assert list(df["candidates"].map(len)) == [len(r["candidates"]) for r in rows]
print(f"predictions: {len(rows)} rows, {listed} demo candidates, read by pyarrow, DuckDB and pandas")
