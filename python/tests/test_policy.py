"""Policy.predict(): the same predictions as mp-infer, near the expert's,
and the GIL released while it works."""

import subprocess
import threading
import time

import numpy as np
import pyarrow.parquet as pq
import pytest

import matchpolicy as mp


@pytest.fixture(scope="module")
def policy(library):
    return mp.Policy(library, seeds=2)


def test_predictions_match_mp_infer_bit_for_bit(bins, library, policy, test_logs, tmp_path):
    logs = test_logs[:3]
    out = tmp_path / "p.parquet"
    subprocess.run(
        [bins / "mp-infer", "--library", library, "--seeds", "2", "--out", out, *logs],
        check=True,
        capture_output=True,
    )
    cli = pq.read_table(out)
    ours = [policy.predict(log) for log in logs]
    assert sum(t.num_rows for t in ours) == cli.num_rows
    import pyarrow as pa

    py = pa.concat_tables([t.replace_schema_metadata(None) for t in ours])
    assert py.column("episode").to_pylist() == cli.column("episode").to_pylist()
    assert py.column("phase").to_pylist() == cli.column("phase").to_pylist()
    # The demos each key weighed, with their fitness and score, alike too.
    assert py.column("candidates").to_pylist() == cli.column("candidates").to_pylist()
    assert all(row for row in cli.column("candidates").to_pylist())
    a, b = mp.poses(py), mp.poses(cli)
    assert np.array_equal(np.isnan(a), np.isnan(b))
    assert np.array_equal(a[~np.isnan(a)], b[~np.isnan(b)])


def test_predictions_are_near_the_experts(policy, test_logs):
    t = policy.predict(test_logs[0])
    assert t.num_rows == 3 and t.column("phase").to_pylist() == ["pick", "preplace", "place"]
    tcp, expert = mp.poses(t, "tcp"), mp.poses(t, "expert")
    assert np.isfinite(expert).all()
    close = [np.linalg.norm(tcp[i, :3, 3] - expert[i, :3, 3]) < 0.01 for i in range(3)]
    assert sum(close) >= 2, (tcp[:, :3, 3], expert[:, :3, 3])
    assert b"warnings" in t.schema.metadata


def test_a_bad_log_raises_naming_it(policy, tmp_path):
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n")
    with pytest.raises(mp.MatchPolicyError, match="cut.mcap"):
        policy.predict(bad)


def test_the_gil_is_released_while_rust_works(policy, test_logs):
    # Each thread notes when its call starts and ends. Were the GIL held
    # through a call, the other thread could not even note its start
    # until that call returned: the two spans could not overlap.
    spans = {}

    def run(k):
        start = time.perf_counter()
        policy.predict(test_logs[k])
        spans[k] = (start, time.perf_counter())

    threads = [threading.Thread(target=run, args=(k,)) for k in (1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    (a0, a1), (b0, b1) = spans[1], spans[2]
    assert a0 < b1 and b0 < a1, spans


def test_all_demos_matches_mp_infer_all_demos(bins, library, test_logs, tmp_path):
    # The exhaustive run (no stopping once a match is sure) is the same
    # configuration from Python as from the command line.
    log = test_logs[0]
    out = tmp_path / "all.parquet"
    subprocess.run(
        [bins / "mp-infer", "--library", library, "--seeds", "2", "--all-demos", "--out", out, log],
        check=True,
        capture_output=True,
    )
    cli = pq.read_table(out)
    ours = mp.Policy(library, seeds=2, all_demos=True).predict(log)
    assert ours.column("demo").to_pylist() == cli.column("demo").to_pylist()
    a, b = mp.poses(ours), mp.poses(cli)
    assert np.array_equal(np.isnan(a), np.isnan(b))
    assert np.array_equal(a[~np.isnan(a)], b[~np.isnan(b)])
