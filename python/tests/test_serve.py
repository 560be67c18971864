"""mp-serve through the Python client: metadata first, a demo's own scene
answered with that demo's pick, refusals as errors that leave the
connection usable, /healthz on the same port."""

from __future__ import annotations

import socket
import subprocess
import time
import urllib.request

import numpy as np
import pytest

import matchpolicy as mp

serve = pytest.importorskip("matchpolicy.serve")
pytest.importorskip("websockets")
pytest.importorskip("msgpack")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def demo_scene(library):
    """A demo's pick sample and its own scene as a clouds-form request."""
    samples = mp.Library(library).samples().to_pylist()
    pick = next(s for s in samples if s["phase"] == "pick")
    place = next(s for s in samples if s["phase"] == "place" and s["episode"] == pick["episode"])
    return pick, {
        "task": "phone-on-base",
        "step": 1,
        "object_points": np.asarray(pick["b_points"], dtype=np.float32),
        "object_colors": np.asarray(pick["b_colors"], dtype=np.uint8),
        "placement_points": np.asarray(place["a_points"], dtype=np.float32),
        "placement_colors": np.asarray(place["a_colors"], dtype=np.uint8),
    }


@pytest.fixture(scope="module")
def server(bins, library):
    port = free_port()
    proc = subprocess.Popen(
        [bins / "mp-serve", "--library", library, "--bind", f"127.0.0.1:{port}", "--seeds", "2"],
        stderr=subprocess.PIPE,
    )
    url = f"ws://127.0.0.1:{port}"
    for _ in range(200):
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                break
        except OSError:
            time.sleep(0.05)
    yield url, port
    proc.terminate()
    proc.wait(timeout=10)


def test_metadata_lists_the_librarys_tasks_and_demos(server, library):
    url, _ = server
    with serve.Client(url) as c:
        meta = c.get_server_metadata()
    assert meta["server"] == "matchpolicy"
    steps = meta["tasks"]["phone-on-base"]
    assert [s["step"] for s in steps] == [1]
    samples = mp.Library(library).samples().to_pylist()
    for key, n in meta["demos_per_key"].items():
        assert n == sum(1 for s in samples if s["key"] == key), key


def test_a_demos_own_scene_gets_that_demos_pick(server, library):
    url, _ = server
    pick, obs = demo_scene(library)
    with serve.Client(url) as c:
        reply = c.infer(obs)
    assert reply["refusal"] is None, reply["refusal"]
    got = np.asarray(reply["pick"])
    want = np.asarray(pick["t_a"]).reshape(4, 4)
    assert np.linalg.norm(got[:3, 3] - want[:3, 3]) < 1e-3, (got, want)
    turn = np.degrees(np.arccos(np.clip((np.trace(got[:3, :3].T @ want[:3, :3]) - 1) / 2, -1, 1)))
    assert turn < 1.0, turn
    assert reply["pick_demo"] and reply["server_timing"]["infer_ms"] > 0


def test_openpis_own_client_talks_to_the_server(server, library):
    """openpi's WebsocketClientPolicy, unchanged: it reads the metadata
    first, packs numpy arrays its own way, gets the reply our client gets,
    and a refusal as its RuntimeError."""
    wcp = pytest.importorskip("openpi_client.websocket_client_policy")
    url, _ = server
    _, obs = demo_scene(library)
    policy = wcp.WebsocketClientPolicy(url)
    assert policy.get_server_metadata()["server"] == "matchpolicy"
    got = policy.infer(obs)
    with serve.Client(url) as c:
        want = c.infer(obs)
    assert got["refusal"] is None, got["refusal"]
    for k in ("pick", "preplace", "place"):
        assert np.array_equal(np.asarray(got[k]), np.asarray(want[k])), k
    assert got["pick_demo"] == want["pick_demo"]
    with pytest.raises(RuntimeError, match="not in the library"):
        policy.infer({**obs, "task": "fold-laundry"})
    assert policy.infer(obs)["pick_demo"] == want["pick_demo"]


def test_bad_requests_are_refused_and_the_connection_goes_on(server):
    url, _ = server
    with serve.Client(url) as c:
        with pytest.raises(RuntimeError, match="shape"):
            c.infer({"task": "phone-on-base", "object_points": np.zeros((5, 2)), "placement_points": np.zeros((5, 3))})
        with pytest.raises(RuntimeError, match="non-finite"):
            pts = np.zeros((5, 3))
            pts[2, 1] = np.nan
            c.infer({"task": "phone-on-base", "object_points": pts, "placement_points": np.zeros((5, 3))})
        with pytest.raises(RuntimeError, match="not in the library"):
            c.infer({"task": "fold-laundry", "object_points": np.zeros((5, 3)), "placement_points": np.zeros((5, 3))})
        c._ws.send(b"\xdd\xff\xff\xff\xff")  # an array header declaring 4 billion elements
        assert "malformed msgpack" in c._ws.recv(timeout=10)
        assert c.get_server_metadata()["tasks"]


def test_healthz_answers_on_the_same_port(server):
    _, port = server
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5) as r:
        assert r.status == 200 and r.read() == b"ok\n"


def test_a_replay_from_python_gives_the_policys_poses(server, library, test_logs):
    url, _ = server
    logs = test_logs[:2]
    rows = serve.replay(logs, url)
    policy = mp.Policy(library, seeds=2)
    for log in logs:
        want = mp.poses(policy.predict(log))
        got = np.stack([r["tcp"] for r in rows if r["episode"] == log])
        assert got.shape == want.shape
        assert np.array_equal(got, want), log
    cams = serve.replay(logs[:1], url, cameras=True)
    assert all(np.array_equal(a["tcp"], b["tcp"]) for a, b in zip(cams, rows))
