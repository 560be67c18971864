"""A client of ``mp-serve``, in the shape of openpi's ``WebsocketClientPolicy``.

    from matchpolicy.serve import Client
    policy = Client("ws://127.0.0.1:8000")
    reply = policy.infer({"task": "mug-on-plate", "step": 1,
                          "object_points": obj_xyz, "placement_points": plate_xyz})
    reply["pick"], reply["preplace"], reply["place"]     # (4, 4) TCP poses, or None

Messages are msgpack with numpy arrays packed as openpi's ``msgpack_numpy``
packs them, so openpi's own client talks to the server too. The server's
metadata (tasks, steps, demos per key) is its first message:
``policy.get_server_metadata()``. A refused request (a malformed array, a
task the library lacks) raises ``RuntimeError`` with the server's reason;
a step the policy declines comes back with ``reply["refusal"]`` set and
the poses ``None``. The protocol: docs/serving.md.

Needs ``msgpack`` and ``websockets`` (``pip install msgpack websockets``).
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _pack_array(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in ("V", "O", "c"):
            raise ValueError(f"unsupported dtype: {obj.dtype}")
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def _unpack_array(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"]).copy()
    return obj


def packb(obj: Any) -> bytes:
    import msgpack

    return msgpack.packb(obj, default=_pack_array, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    import msgpack

    return msgpack.unpackb(data, object_hook=_unpack_array, raw=False)


class Client:
    """One connection to an ``mp-serve``; ``infer(obs) -> dict``."""

    def __init__(self, url: str = "ws://127.0.0.1:8000", timeout: float | None = 60.0) -> None:
        from websockets.sync.client import connect

        # Entered as the context manager newer websockets want it to be.
        self._conn = connect(url, compression=None, max_size=None, open_timeout=timeout)
        self._ws = self._conn.__enter__()
        self._timeout = timeout
        self._metadata = unpackb(self._ws.recv(timeout=timeout))

    def get_server_metadata(self) -> dict:
        return self._metadata

    def infer(self, obs: dict) -> dict:
        self._ws.send(packb(obs))
        reply = self._ws.recv(timeout=self._timeout)
        if isinstance(reply, str):
            raise RuntimeError(f"Error in inference server:\n{reply}")
        return unpackb(reply)

    def close(self) -> None:
        self._conn.__exit__(None, None, None)

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["Client", "packb", "unpackb"]
