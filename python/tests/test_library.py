"""ingest() into a library, and Library.samples() as a pyarrow Table."""

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import matchpolicy as mp
from conftest import DEMOS


def test_ingest_reports_each_input_and_skips_known_ones(sessions, tmp_path):
    demos = sorted(str(p) for p in (sessions / "demos").glob("*.mcap"))
    lib = tmp_path / "lib"
    first = mp.ingest(demos, lib)
    assert [r["status"] for r in first] == ["ingested"] * DEMOS
    assert all(r["samples"] == 3 * r["steps"] and r["steps"] >= 1 for r in first)
    assert all(r["path"].endswith(".parquet") for r in first)
    again = mp.ingest(demos, lib)
    assert [r["status"] for r in again] == ["known"] * DEMOS
    assert [r["hash"] for r in again] == [mp.content_hash(d) for d in demos]


def test_a_damaged_input_is_named_and_the_rest_goes_on(sessions, tmp_path):
    bad = tmp_path / "broken.mcap"
    bad.write_bytes(b"\x89MCAP0\r\nnot a recording")
    good = sorted(str(p) for p in (sessions / "demos").glob("*.mcap"))[0]
    lib = tmp_path / "lib"
    with pytest.raises(mp.MatchPolicyError, match="broken.mcap"):
        mp.ingest([bad, good], lib)
    # The good one was ingested all the same.
    assert len(mp.Library(lib).files()) == 1
    report = mp.ingest([bad], tmp_path / "lib2", strict=False)
    assert report[0]["status"] == "failed" and "broken.mcap" in report[0]["error"]


def test_samples_is_the_library_as_a_table(library):
    table = mp.Library(library).samples()
    assert isinstance(table, pa.Table)
    files = mp.Library(library).files()
    assert len(files) == DEMOS
    # The same rows pyarrow reads from the files themselves, plus the task.
    on_disk = sum(pq.read_metadata(f).num_rows for f in files)
    assert table.num_rows == on_disk
    assert set(table.column("task").to_pylist()) == {"phone-on-base"}
    assert set(table.column("phase").to_pylist()) == {"pick", "preplace", "place"}
    for col in ("t_a", "t_b"):
        m = mp.poses(table, col)
        assert m.shape == (table.num_rows, 4, 4) and np.isfinite(m).all()
        assert np.allclose(m[:, 3], [0, 0, 0, 1])
    # Pick samples hold the gripper at T_b = I.
    pick = table.filter(pa.compute.equal(table.column("phase"), "pick"))
    assert np.allclose(mp.poses(pick, "t_b"), np.eye(4))


def test_a_missing_library_raises_naming_it(tmp_path):
    with pytest.raises(mp.MatchPolicyError, match="nowhere"):
        mp.Policy(tmp_path / "nowhere")
