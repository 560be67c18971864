"""Match Policy over a fleet of logs on Ray.

    python -m matchpolicy.ray_infer --library L --out DIR 'logs/**/*.mcap'

Each log is one Ray task that calls the Python API in-process. The library
is broadcast once through the object store (its files' bytes), so workers
need no shared filesystem for it; each worker process opens it once into a
``Policy`` and keeps it for every task it runs. A log that fails (damaged,
a task the library lacks) is an error row in the output, not a retry; a
task whose worker dies is retried by Ray (``--retries``).

The output is ``DIR/predictions.parquet``: ``mp-infer --out``'s columns,
plus ``error`` (null, or why that log has no predictions), in the order
the logs were given (globs sorted). With the same library, seeds and
demos, the predictions equal one ``mp-infer`` run's, bit for bit.
"""

from __future__ import annotations

import argparse
import glob
import hashlib
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

# Per worker process: library key -> (directory, Policy). Ray reuses a
# worker for many tasks, so the demo bank is prepared once per process.
_POLICIES: dict = {}


def expand(patterns: list[str]) -> list[str]:
    """As ``mp-infer`` expands its inputs: a glob (recursive ``**``) by its
    matches, sorted; a pattern that matches nothing, and any other path,
    as given (it becomes that log's error row)."""
    out: list[str] = []
    for p in patterns:
        found = sorted(glob.glob(p, recursive=True)) if any(ch in p for ch in "*?[") else []
        out.extend(found or [p])
    return out


def library_blob(root: str) -> dict[str, bytes]:
    """The library's Parquet files (relative path -> bytes): what is
    broadcast to every worker."""
    blob = {}
    for path in sorted(Path(root).rglob("*.parquet")):
        rel = path.relative_to(root)
        if any(part.startswith(".") for part in rel.parts):
            continue
        blob[str(rel)] = path.read_bytes()
    if not blob:
        raise SystemExit(f"{root}: the library is empty (matchpolicy.ingest adds demos)")
    return blob


def _policy(key: str, blob_ref: list, seeds: int, demos: int | None, threads: int):
    import ray

    from . import Policy

    cached = _POLICIES.get((key, seeds, demos, threads))
    if cached is not None:
        return cached[1]
    blob = ray.get(blob_ref[0])
    root = tempfile.mkdtemp(prefix=f"matchpolicy-lib-{key[:12]}-")
    for rel, data in blob.items():
        dest = Path(root) / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_bytes(data)
    try:
        policy = Policy(root, seeds=seeds, demos=demos, threads=threads)
    finally:
        # The policy holds the demos in memory: the copy can go.
        shutil.rmtree(root, ignore_errors=True)
    _POLICIES[(key, seeds, demos, threads)] = (root, policy)
    return policy


def infer_one(key: str, blob_ref: list, log: str, seeds: int, demos: int | None, threads: int):
    """One log: (log, predictions table or None, error or None, seconds)."""
    from . import MatchPolicyError

    started = time.perf_counter()
    policy = _policy(key, blob_ref, seeds, demos, threads)
    try:
        table = policy.predict(log)
        return log, table, None, time.perf_counter() - started
    except MatchPolicyError as e:
        # The log's own fault: deterministic, so an error row, not a retry.
        return log, None, str(e), time.perf_counter() - started


def output_schema(schema: pa.Schema) -> pa.Schema:
    fields = [f.with_nullable(True) for f in schema]
    return pa.schema(fields + [pa.field("error", pa.string())])


def assemble(results) -> pa.Table:
    """Prediction tables and error rows, in input order, as one table."""
    base = next((t.schema for _, t, _, _ in results if t is not None), None)
    if base is None:
        base = pa.schema([("episode", pa.string())])
    schema = output_schema(base.remove_metadata())
    parts = []
    for log, table, error, _ in results:
        if table is not None:
            cols = {f.name: table.column(f.name) for f in base}
            cols["error"] = pa.nulls(len(table), pa.string())
            parts.append(pa.table(cols, schema=schema))
        else:
            row = {f.name: [None] for f in schema}
            row["episode"] = [log]
            row["error"] = [error]
            parts.append(pa.table(row, schema=schema))
    return pa.concat_tables(parts) if parts else schema.empty_table()


def write_atomic(table: pa.Table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        pq.write_table(table, tmp, compression="zstd")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def run(args) -> int:
    import ray

    logs = expand(args.logs)
    if not logs:
        print("no logs matched", file=sys.stderr)
        return 1
    blob = library_blob(args.library)
    size = sum(len(b) for b in blob.values())
    # The key names the library's content, so a worker never mixes two.
    h = hashlib.sha256()
    for rel, data in blob.items():
        h.update(rel.encode())
        h.update(hashlib.sha256(data).digest())
    key = h.hexdigest()

    init = dict(include_dashboard=False, log_to_driver=True, configure_logging=False)
    if args.address:
        init["address"] = args.address
    else:
        init["num_cpus"] = args.num_cpus
    ray.init(**init)
    started = time.perf_counter()
    blob_ref = [ray.put(blob)]
    task = ray.remote(num_cpus=args.cpus_per_task, max_retries=args.retries)(infer_one)
    refs = [
        task.remote(key, blob_ref, log, args.seeds, args.demos, args.cpus_per_task) for log in logs
    ]
    results = []
    for i, ref in enumerate(refs):
        try:
            results.append(ray.get(ref))
        except Exception as e:  # a task that failed after its retries
            results.append((logs[i], None, f"task failed ({e})", 0.0))
        if not args.quiet:
            log, table, error, secs = results[-1]
            status = f"error: {error}" if error else f"{len(table)} predictions"
            print(f"[{i + 1}/{len(logs)}] {log}: {status} ({secs:.2f} s)", file=sys.stderr)
    wall = time.perf_counter() - started

    # Written before the cluster goes: tables from `ray.get` may still view
    # its object store.
    table = assemble(results)
    out = Path(args.out) / "predictions.parquet"
    write_atomic(table, out)
    ray.shutdown()
    failed = sum(1 for r in results if r[2] is not None)
    task_secs = sum(r[3] for r in results)
    print(
        f"{len(logs) - failed} of {len(logs)} logs inferred in {wall:.1f} s "
        f"({len(logs) / wall:.2f} episodes/s; {task_secs / len(logs):.2f} s per task); "
        f"library broadcast {size / 1e6:.1f} MB; wrote {out}"
    )
    return 0 if failed == 0 else 2


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m matchpolicy.ray_infer",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Exit status: 0 when every log was inferred; 2 when some logs failed (error rows in the "
        "output, named on stderr); 1 when the run could not start.",
    )
    p.add_argument("logs", nargs="+", help="MCAP files, rosbag2 directories or glob patterns (quote them)")
    p.add_argument("--library", required=True, help="the demo library directory")
    p.add_argument("--out", required=True, help="output directory (predictions.parquet is written there)")
    p.add_argument("--seeds", type=int, default=5, help="RANSAC seeds per demo (default 5)")
    p.add_argument("--demos", type=int, default=None, help="use the first N demos per key")
    p.add_argument("--address", default=None, help="a running Ray cluster (default: start a local one)")
    p.add_argument("--num-cpus", type=int, default=os.cpu_count(), help="CPUs of the local cluster")
    p.add_argument("--cpus-per-task", type=int, default=1, help="CPUs (and threads) per log (default 1)")
    p.add_argument("--retries", type=int, default=3, help="retries of a task whose worker died (default 3)")
    p.add_argument("--quiet", action="store_true", help="no per-log lines")
    args = p.parse_args(argv)
    try:
        return run(args)
    except SystemExit:
        raise
    except Exception as e:
        print(f"ray_infer: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
