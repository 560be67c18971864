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

``replay(sessions, url, csv=...)`` streams recorded sessions to a server
step by step, as ``mp-serve replay`` does.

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
        return self._infer_bytes(packb(obs))

    def _infer_bytes(self, request: bytes) -> dict:
        self._ws.send(request)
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


PHASES = ("pick", "preplace", "place")


def replay(sessions, url: str = "ws://127.0.0.1:8000", csv: str | None = None, cameras: bool = False) -> list[dict]:
    """Streams recorded sessions to a server as a robot would, step by step
    at the keyframes' observations (``mp-serve replay``'s requests, from
    ``mp-infer``'s front end; with ``cameras``, the camera form). One dict
    per step and phase: ``episode``, ``step``, ``phase``, ``tcp`` ((4, 4) or
    None), ``demo``, ``fitness``, ``message``. With ``csv``, also writes
    ``mp-infer --csv``'s columns (the same numbers; floats in Python's
    repr)."""
    from . import _native

    rows: list[dict] = []
    with Client(url) as c:
        meta = packb(c.get_server_metadata())
        for path in sessions:
            for step, _obj, _plc, req, why in _native.replay_requests(str(path), meta, cameras):
                reply, error = None, why
                if req is not None:
                    try:
                        reply = c._infer_bytes(req)
                    except RuntimeError as e:
                        error = str(e)
                for phase in PHASES:
                    tcp = None if reply is None else reply.get(phase)
                    rows.append(
                        {
                            "episode": str(path),
                            "step": step,
                            "phase": phase,
                            "tcp": None if tcp is None else np.asarray(tcp),
                            "demo": None if reply is None else reply.get(f"{phase}_demo"),
                            "fitness": None if reply is None else reply.get(f"{phase}_fitness"),
                            "message": error if reply is None else reply.get("refusal"),
                        }
                    )
    if csv is not None:
        with open(csv, "w") as f:
            f.write("episode,step,phase," + ",".join(f"m{r}{c}" for r in range(4) for c in range(4)) + "\n")
            for r in rows:
                if r["tcp"] is not None:
                    f.write(f"{r['episode']},{r['step']},{r['phase']}," + ",".join(repr(float(x)) for x in r["tcp"].flatten()) + "\n")
    return rows


__all__ = ["Client", "packb", "replay", "unpackb"]
