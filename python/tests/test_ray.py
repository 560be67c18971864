"""The Ray driver on a local cluster: the same predictions as one mp-infer run."""

import subprocess

import numpy as np
import pyarrow.parquet as pq
import pytest

import matchpolicy as mp

ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'matchpolicy[ray]')")


def test_ray_gives_mp_infers_predictions(bins, library, test_logs, tmp_path):
    assert len(test_logs) >= 20
    bad = tmp_path / "damaged.mcap"
    bad.write_bytes(b"\x89MCAP0\r\ngarbage")
    logs = test_logs + [str(bad)]
    cli_out = tmp_path / "cli.parquet"
    r = subprocess.run(
        [bins / "mp-infer", "--library", library, "--seeds", "2", "--out", cli_out, *logs],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2, r.stdout + r.stderr  # the damaged log fails, the rest go on
    from matchpolicy import ray_infer

    out = tmp_path / "ray"
    code = ray_infer.main(
        ["--library", str(library), "--out", str(out), "--seeds", "2", "--num-cpus", "2", "--quiet", *logs]
    )
    assert code == 2
    got = pq.read_table(out / "predictions.parquet")
    cli = pq.read_table(cli_out)
    errors = got.filter(got.column("error").is_valid())
    assert errors.column("episode").to_pylist() == [str(bad)]
    assert "damaged.mcap" in errors.column("error")[0].as_py()
    preds = got.filter(got.column("error").is_null())
    assert preds.column("episode").to_pylist() == cli.column("episode").to_pylist()
    assert preds.column("phase").to_pylist() == cli.column("phase").to_pylist()
    a, b = mp.poses(preds), mp.poses(cli)
    assert np.array_equal(np.isnan(a), np.isnan(b))
    assert np.array_equal(a[~np.isnan(a)], b[~np.isnan(b)])
    assert preds.column("fitness").to_pylist() == cli.column("fitness").to_pylist()
