"""Type stubs for matchpolicy's Rust core."""

from os import PathLike
from typing import Any, Sequence

import numpy as np
import numpy.typing as npt
import pyarrow as pa

__version__: str

class MatchPolicyError(Exception):
    """An error from the Rust core; the message names the file, topic or
    argument and the cause."""

class RegistrationResult:
    @property
    def transform(self) -> npt.NDArray[np.float64]:
        """4x4 transform mapping the source onto the target."""
    @property
    def fitness(self) -> float:
        """Share of source points with a target point within 1.5 voxels."""
    @property
    def inlier_rmse(self) -> float: ...
    @property
    def score(self) -> float:
        """The two-way truncated Chamfer distance (metres) it was chosen on."""
    @property
    def strategy(self) -> str: ...
    @property
    def timings_ms(self) -> dict[str, float]: ...

def register(
    source: npt.ArrayLike,
    target: npt.ArrayLike,
    voxel: float = 0.004,
    seed: int = 0,
    source_colors: npt.ArrayLike | None = None,
    target_colors: npt.ArrayLike | None = None,
) -> RegistrationResult:
    """Registers `source` onto `target` ((N, 3) arrays, metres). Colours
    are (N, 3), integers 0-255 (uint8, int64, ...) or floats in [0, 1]."""

def ingest(
    paths: Sequence[str | PathLike[str]],
    library: str | PathLike[str],
    profile: str | PathLike[str] | None = None,
    task: str | None = None,
    force: bool = False,
    strict: bool = True,
) -> list[dict[str, Any]]:
    """Ingests recordings into the library; one dict per input (status
    'ingested', 'known' or 'failed'). With `strict`, a failed input raises
    after the rest were ingested."""

def generate(task: str, out: str | PathLike[str], episodes: int = 1, seed: int = 0) -> list[str]:
    """Synthetic sessions of `task` as MCAP files under `out`; their paths."""

def content_hash(path: str | PathLike[str]) -> str:
    """A recording's content hash (the library's `source_hash`)."""

class Library:
    def __init__(self, path: str | PathLike[str]) -> None: ...
    @property
    def path(self) -> str: ...
    def samples(self) -> pa.Table:
        """Every demo sample, one row each."""
    def files(self) -> list[str]: ...

class Policy:
    def __init__(
        self,
        library: str | PathLike[str],
        seeds: int = 5,
        demos: int | None = None,
        min_fitness: float = 0.3,
        threads: int | None = None,
        all_demos: bool = False,
    ) -> None: ...
    def tasks(self) -> list[str]: ...
    def predict(
        self,
        log_path: str | PathLike[str],
        profile: str | PathLike[str] | None = None,
        task: str | None = None,
    ) -> pa.Table:
        """Predictions for one log, in `mp-infer --out`'s schema."""

def replay_requests(
    path: str | PathLike[str], metadata: bytes, cameras: bool = False
) -> list[tuple[int, str, str, bytes | None, str | None]]:
    """A recorded session's requests to an mp-serve with this metadata
    (msgpack), one per step: (step, object, placement, request, reason)."""
