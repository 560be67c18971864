"""Fixtures: synthetic sessions from mp-datasets and a library made from
them with the package's own ``ingest``. The binaries come from the
workspace's release build (``MP_BIN_DIR``, else cargo's target directory).
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

import matchpolicy as mp

REPO = Path(__file__).resolve().parents[2]
DEMOS = 2
TESTS = 20


def bin_dir() -> Path:
    if os.environ.get("MP_BIN_DIR"):
        return Path(os.environ["MP_BIN_DIR"])
    meta = subprocess.run(
        ["cargo", "metadata", "--format-version", "1", "--no-deps"],
        cwd=REPO,
        check=True,
        capture_output=True,
        text=True,
    )
    return Path(json.loads(meta.stdout)["target_directory"]) / "release"


@pytest.fixture(scope="session")
def bins() -> Path:
    d = bin_dir()
    for name in ("mp-datasets", "mp-infer"):
        if not (d / name).exists():
            pytest.fail(f"{d / name} is missing: run `cargo test --workspace --release --no-run` first")
    return d


@pytest.fixture(scope="session")
def sessions(bins, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sessions")
    gen = bins / "mp-datasets"
    subprocess.run(
        [gen, "generate", "--task", "phone-on-base", "--episodes", str(DEMOS), "--seed", "0", "--out", root / "demos"],
        check=True,
        capture_output=True,
    )
    subprocess.run(
        [gen, "generate", "--task", "phone-on-base", "--episodes", str(TESTS), "--seed", "100", "--out", root / "test"],
        check=True,
        capture_output=True,
    )
    return root


@pytest.fixture(scope="session")
def library(sessions) -> Path:
    lib = sessions / "lib"
    mp.ingest([str(sessions / "demos" / "*.mcap")], lib)
    return lib


@pytest.fixture(scope="session")
def test_logs(sessions) -> list[str]:
    return sorted(str(p) for p in (sessions / "test").glob("*.mcap"))
