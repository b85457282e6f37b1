"""How arrays live in SQL: little-endian float64 bytes, exact and decoded with one `np.frombuffer`."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

F64 = np.dtype("<f8")


def pack(values: Any) -> bytes:
    return np.ascontiguousarray(np.asarray(values, dtype=F64)).tobytes()


def unpack(data: bytes | None) -> NDArray[np.float64]:
    return np.frombuffer(data or b"", dtype=F64).copy()


def column(blobs: Sequence[bytes], n: int) -> NDArray[np.float64]:
    """Rows of packed float64 vectors (all the same length) as one (n, d) array."""
    flat = np.frombuffer(b"".join(blobs), dtype=F64)
    return flat.reshape(n, -1).copy() if n else np.zeros((0, 0))
