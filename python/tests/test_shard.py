"""mp-infer --shard I/N: a partition by content, written as hive partitions."""

import subprocess

import pyarrow.dataset as ds
import pyarrow.parquet as pq

N = 3


def test_shards_partition_the_logs_by_content(bins, library, test_logs, tmp_path):
    logs = test_logs[:9]
    full = tmp_path / "full.parquet"
    infer = [bins / "mp-infer", "--library", library, "--seeds", "1"]
    subprocess.run([*infer, "--out", full, *logs], check=True, capture_output=True)
    out = tmp_path / "shards"
    for i in range(N):
        # Each shard is given the logs in another order.
        order = logs[i:] + logs[:i]
        subprocess.run([*infer, "--shard", f"{i}/{N}", "--out", out, *order], check=True, capture_output=True)
    per_shard = [
        set(pq.read_table(out / f"shard_count={N}" / f"shard={i}" / "predictions.parquet").column("episode").to_pylist())
        for i in range(N)
    ]
    # Every log in exactly one shard, and more than one shard used.
    assert sum(len(s) for s in per_shard) == len(logs)
    assert set().union(*per_shard) == set(logs)
    assert sum(1 for s in per_shard if s) >= 2
    # The directory reads as one hive-partitioned dataset equal to the full run.
    table = ds.dataset(out, format="parquet", partitioning="hive").to_table()
    assert set(table.column_names) >= {"shard", "shard_count", "episode", "tcp"}
    key = lambda t: sorted(zip(t.column("episode").to_pylist(), t.column("phase").to_pylist(), t.column("tcp").to_pylist()))
    assert key(table) == key(pq.read_table(full))
    # A renamed copy of a log lands in the same shard: content, not name.
    copy = tmp_path / "renamed-copy.mcap"
    copy.write_bytes(open(logs[0], "rb").read())
    home = next(i for i, s in enumerate(per_shard) if logs[0] in s)
    again = tmp_path / "again"
    subprocess.run([*infer, "--shard", f"{home}/{N}", "--out", again, str(copy)], check=True, capture_output=True)
    got = pq.read_table(again / f"shard_count={N}" / f"shard={home}" / "predictions.parquet")
    assert got.column("episode").to_pylist() == [str(copy)] * 3
