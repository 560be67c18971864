import numpy as np
import numpy.typing as npt
import pyarrow as pa

from ._native import (
    Library as Library,
    MatchPolicyError as MatchPolicyError,
    Policy as Policy,
    RegistrationResult as RegistrationResult,
    __version__ as __version__,
    content_hash as content_hash,
    generate as generate,
    ingest as ingest,
    register as register,
)

def poses(table: pa.Table, column: str = "tcp") -> npt.NDArray[np.float64]: ...
