"""The policy server: openpi's wire format and handshake, round trips equal to `Policy.act`, batching of concurrent
clients, every kind of bad request answered while the server keeps serving, the API key, and openpi's own client."""

import socket
import threading
import time
import urllib.request

import jax
import numpy as np
import pytest
import websockets

from tests.tiny_policy import PROMPTS, S, tiny_policy
from vipra_jax.policy.policy import Policy
from vipra_jax.serving import wire
from vipra_jax.serving.client import PolicyClient, ServerError, wait_until_ready
from vipra_jax.serving.request import RequestError, parse_request
from vipra_jax.serving.server import PolicyServer, ServeConfig


@pytest.fixture(scope="module")
def policy() -> Policy:
    return tiny_policy(flow_steps=10)


@pytest.fixture(scope="module")
def server(policy):
    cfg = ServeConfig(batch_sizes=(1, 2, 4, 8), window_ms=30.0, api_key=None, max_message_bytes=2**17)
    srv = PolicyServer(policy, {"artifact": "finetune/test"}, cfg).start()
    yield srv
    srv.stop()


def _frames(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (2, S, S, 3), dtype=np.uint8)


def _uri(srv) -> str:
    return f"ws://127.0.0.1:{srv.port}"


def _at_once(n: int, call) -> dict[int, dict]:
    """`call(i)` for i < n from n threads released together (a barrier), each reply under its i."""
    go, replies = threading.Barrier(n), {}

    def robot(i):
        go.wait()
        replies[i] = call(i)

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    return replies


def test_wire_format_is_openpis_msgpack_numpy():
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    msg = {"images": a, "n": np.int64(3), "prompt": "x", "nested": {"b": np.array([True, False])}}
    back = wire.unpackb(wire.packb(msg))
    np.testing.assert_array_equal(back["images"], a)
    assert back["images"].dtype == np.float32 and back["n"] == 3 and back["n"].dtype == np.int64
    assert back["prompt"] == "x" and back["nested"]["b"].tolist() == [True, False]
    # the tagged map, byte for byte as openpi_client.msgpack_numpy.pack_array writes it
    import msgpack

    tagged = {b"__ndarray__": True, b"data": a.tobytes(), b"dtype": "<f4", b"shape": (3, 4)}
    assert wire.packb({"images": a}) == msgpack.packb({"images": tagged})
    with pytest.raises(wire.WireError, match="dtype object"):
        wire.packb({"x": np.array([None])})
    with pytest.raises(wire.WireError, match="message: not msgpack"):
        wire.unpackb(b"\xc1")
    with pytest.raises(wire.WireError, match="message: a malformed array"):
        wire.unpackb(msgpack.packb({b"__ndarray__": True, b"data": b"abc", b"dtype": "<f4", b"shape": (2,)}))
    with pytest.raises(wire.WireError, match="got a text frame"):
        wire.unpackb("hello")


def test_requests_are_checked_field_by_field():
    f = _frames(0)
    ok = parse_request({"images": f, "prompt": "put carrot on plate", "seed": 7}, S)
    np.testing.assert_array_equal(ok.previous, f[0])
    np.testing.assert_array_equal(ok.image, f[1])
    np.testing.assert_array_equal(ok.key, np.asarray(jax.random.PRNGKey(7)))  # 'seed' is PRNGKey(seed)
    for bad, fragment in (
        ([1, 2], "observation: expected a map"),
        ({"images": f, "prompt": "x", "imgs": f}, "observation.imgs: not a key of the protocol"),
        ({"prompt": "x"}, "exactly one of 'images'.*got neither"),
        ({"images": f, "image": f[0], "prompt": "x"}, "got both"),
        (
            {"images": f.astype(np.float32), "prompt": "x"},
            r"observation.images: expected uint8 \[2, 24, 24, 3\].*float32",
        ),
        ({"images": f[:, :12], "prompt": "x"}, r"observation.images: .*got uint8 \[2, 12, 24, 3\]"),
        ({"image": f, "prompt": "x"}, r"observation.image: expected uint8 \[24, 24, 3\]"),
        ({"images": f}, "observation.prompt: expected the instruction.*got NoneType"),
        ({"images": f, "prompt": ""}, "observation.prompt: .*got 0 characters"),
        ({"images": f, "prompt": "x" * 1001}, "observation.prompt: .*got 1001 characters"),
        ({"images": f, "prompt": "x", "state": np.full(8, np.nan)}, "observation.state: .*non-finite"),
        ({"images": f, "prompt": "x", "state": np.zeros(7)}, r"observation.state: expected finite float \[8\]"),
        ({"images": f, "prompt": "x", "rng": np.zeros(2, np.int64)}, r"observation.rng: expected uint32 \[2\]"),
        ({"images": f, "prompt": "x", "seed": -1}, r"observation.seed: expected an int in \[0, 2\*\*32\)"),
        ({"images": f, "prompt": "x", "seed": 2**40}, "observation.seed"),
        ({"images": f, "prompt": "x", "seed": 1, "rng": np.zeros(2, np.uint32)}, "not both"),
        ({"images": f, "prompt": "x", "reset": 1}, "observation.reset: expected a bool"),
    ):
        with pytest.raises(RequestError, match=fragment):
            parse_request(bad, S)


def test_handshake_and_a_round_trip_equal_policy_act(server, policy):
    with PolicyClient(_uri(server)) as c:
        m = c.metadata
        assert m["protocol"] == "openpi-websocket/msgpack-numpy" and m["artifact"] == "finetune/test"
        assert (m["chunk_length"], m["action_dim"], m["image_size"]) == (14, 7, S)
        assert m["action_meaning"][-1] == "gripper" and m["batch_sizes"] == [1, 2, 4, 8]
        f = _frames(1)
        reply = c.infer({"images": f, "prompt": PROMPTS[0], "rng": np.array([3, 4], np.uint32)})
        want = policy.act(f[None], PROMPTS[:1], seed=np.array([[3, 4]], np.uint32))[0]
        assert reply["actions"].dtype == np.float32 and reply["actions"].shape == (14, 7)
        np.testing.assert_array_equal(reply["actions"], want)  # alone in its batch: the same computation
        t = reply["server_timing"]
        assert t["batch"] == 1 and t["padded_to"] == 1 and t["infer_ms"] > 0 and t["queue_ms"] >= 0
        by_seed = c.infer({"images": f, "prompt": PROMPTS[0], "seed": 5})["actions"]
        np.testing.assert_array_equal(by_seed, policy.act(f[None], PROMPTS[:1], seed=5)[0])


def test_image_mode_keeps_the_previous_frame_per_connection(server, policy):
    f0, f1 = _frames(2), _frames(3)
    seed = {"rng": np.array([0, 9], np.uint32)}
    key = np.array([[0, 9]], np.uint32)
    with PolicyClient(_uri(server)) as c, PolicyClient(_uri(server)) as other:
        first = c.infer({"image": f0[1], "prompt": PROMPTS[1], **seed})["actions"]
        pair = np.stack([f0[1], f0[1]])[None]  # the first frame stands in for t-1
        np.testing.assert_array_equal(first, policy.act(pair, PROMPTS[1:], seed=key)[0])
        other.infer({"image": f1[0], "prompt": PROMPTS[1], **seed})  # another connection's frames stay its own
        second = c.infer({"image": f1[1], "prompt": PROMPTS[1], **seed})["actions"]
        pair = np.stack([f0[1], f1[1]])[None]
        np.testing.assert_array_equal(second, policy.act(pair, PROMPTS[1:], seed=key)[0])
        again = c.infer({"image": f1[1], "prompt": PROMPTS[1], "reset": True, **seed})["actions"]
        pair = np.stack([f1[1], f1[1]])[None]
        np.testing.assert_array_equal(again, policy.act(pair, PROMPTS[1:], seed=key)[0])


def test_concurrent_clients_are_batched_and_get_their_own_answers(server, policy):
    n = 6
    frames = [_frames(10 + i) for i in range(n)]
    clients = [PolicyClient(_uri(server)) for _ in range(n)]
    replies = _at_once(n, lambda i: clients[i].infer({"images": frames[i], "prompt": PROMPTS[i % 2], "seed": 100 + i}))
    for c in clients:
        c.close()
    assert sorted(replies) == list(range(n))
    assert max(r["server_timing"]["batch"] for r in replies.values()) > 1  # they shared a batch (30 ms window)
    assert all(r["server_timing"]["padded_to"] in (1, 2, 4, 8) for r in replies.values())
    for i, r in replies.items():
        want = policy.act(frames[i][None], [PROMPTS[i % 2]], seed=np.asarray(jax.random.PRNGKey(100 + i))[None])[0]
        # batched with others: the same per-example keys; XLA may order a batched reduction differently
        np.testing.assert_allclose(r["actions"], want, rtol=0, atol=1e-5)
        assert not np.allclose(r["actions"], replies[(i + 1) % n]["actions"])  # each its own answer


def test_bad_requests_get_one_line_and_the_server_keeps_serving(server):
    f = _frames(4)
    good = {"images": f, "prompt": PROMPTS[0], "seed": 1}
    before = dict(server.stats)
    with PolicyClient(_uri(server)) as c:
        want = c.infer(good)["actions"]
        for bad, fragment in (
            ({"images": f.astype(np.float64), "prompt": "x"}, "error: observation.images: expected uint8"),
            ({"images": f, "prompt": 3}, "error: observation.prompt"),
            ({"image": f[0], "prompt": "x", "state": np.full(8, np.inf)}, "error: observation.state"),
            ({"images": f, "prompt": "x", "camera": "wrist"}, "error: observation.camera: not a key"),
        ):
            with pytest.raises(ServerError, match=fragment):
                c.infer(bad)
        assert c.send_raw(b"\xc1\xc1").startswith("error: message: not msgpack")
        assert c.send_raw("a text frame").startswith("error: message: expected a binary frame")
        np.testing.assert_array_equal(c.infer(good)["actions"], want)  # the same connection still serves
    assert server.stats["errors"] - before["errors"] == 6

    # too big for the server's 128 KiB limit: websocket close 1009 for that client only
    big = PolicyClient(_uri(server))
    with pytest.raises(websockets.ConnectionClosed) as e:
        big.send_raw(wire.packb({"images": np.zeros((2, 200, 200, 3), np.uint8), "prompt": "x"}))
    assert e.value.rcvd is not None and e.value.rcvd.code == 1009
    # a client that sends and disconnects before its answer
    gone = PolicyClient(_uri(server))
    gone._ws.send(wire.packb(good))
    gone.close()
    time.sleep(0.2)
    with PolicyClient(_uri(server)) as c:
        np.testing.assert_array_equal(c.infer(good)["actions"], want)


def test_a_lone_client_skips_the_window_and_a_second_connection_restores_it(policy):
    """A request waits out the batch window only while another open connection could still join its batch."""
    cfg = ServeConfig(batch_sizes=(1, 2), window_ms=400.0)
    with PolicyServer(policy, {"artifact": "finetune/test"}, cfg).start() as srv:
        ask = {"images": _frames(6), "prompt": PROMPTS[0], "seed": 1}
        with PolicyClient(_uri(srv)) as c:
            c.infer(ask)
            alone = [c.infer(ask)["server_timing"]["queue_ms"] for _ in range(3)]
            assert max(alone) < 200, alone  # the 400 ms window was not waited out
            with PolicyClient(_uri(srv)):  # connected, silent: it could have sent a request
                t = c.infer(ask)["server_timing"]
            assert t["queue_ms"] >= 350 and t["batch"] == 1, t
            time.sleep(0.2)  # the silent connection's close reaches the server
            assert c.infer(ask)["server_timing"]["queue_ms"] < 200


def test_a_full_batch_runs_without_waiting_out_the_window(policy):
    """Two requests fill the largest compiled batch (2): they run at once though a third connection is open."""
    cfg = ServeConfig(batch_sizes=(1, 2), window_ms=600.0)
    with PolicyServer(policy, {"artifact": "finetune/test"}, cfg).start() as srv:
        clients = [PolicyClient(_uri(srv)) for _ in range(3)]  # the third stays silent
        replies = _at_once(2, lambda i: clients[i].infer({"images": _frames(20 + i), "prompt": PROMPTS[i], "seed": i}))
        timings = {i: r["server_timing"] for i, r in replies.items()}
        for c in clients:
            c.close()
    both = [t for t in timings.values() if t["batch"] == 2]
    assert both and all(t["queue_ms"] < 300 for t in both), timings  # not the 600 ms window


def test_device_text_rows_are_the_policys_and_bounded(policy):
    from vipra_jax.serving import server as server_lib

    srv = PolicyServer(policy, {}, ServeConfig(batch_sizes=(1, 2)))
    pair = (PROMPTS[0], PROMPTS[1])
    for got, want in zip(jax.tree.leaves(srv._text_rows(pair)), jax.tree.leaves(policy.text_rows(pair)), strict=True):
        np.testing.assert_array_equal(np.asarray(got), want)
    for i in range(server_lib.TEXT_CACHE + 6):
        srv._text_rows((f"prompt {i}",))
        assert len(srv._text) <= server_lib.TEXT_CACHE


def test_api_key_and_health_check(policy):
    cfg = ServeConfig(batch_sizes=(1,), window_ms=0.0, api_key="s3cret")
    with PolicyServer(policy, {"artifact": "finetune/test"}, cfg).start(warm=False) as srv:
        with pytest.raises(websockets.InvalidStatus) as e:
            PolicyClient(_uri(srv))
        assert e.value.response.status_code == 401
        with pytest.raises(websockets.InvalidStatus):
            PolicyClient(_uri(srv), api_key="wrong")
        with PolicyClient(_uri(srv), api_key="s3cret") as c:
            assert c.infer({"images": _frames(5), "prompt": PROMPTS[0]})["actions"].shape == (14, 7)
        with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/healthz", timeout=5) as r:
            assert r.status == 200 and r.read() == b"OK\n"


def test_serve_config_refuses_impossible_settings():
    for kw, fragment in (
        ({"batch_sizes": ()}, "batch sizes"),
        ({"batch_sizes": (4, 2)}, "batch sizes"),
        ({"batch_sizes": (0, 1)}, "batch sizes"),
        ({"window_ms": -1.0}, "window"),
        ({"max_message_bytes": 10}, "max message size"),
    ):
        with pytest.raises(ValueError, match=fragment):
            ServeConfig(**kw)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


OPENPI_CLIENT = "openpi-client==0.1.2"
# its websocket client imports typing_extensions, which its metadata does not declare
OPENPI_EXTRA = "typing-extensions"
OPENPI_SCRIPT = """
import sys
import numpy as np
from openpi_client import msgpack_numpy, websocket_client_policy
port, frames_path, out = int(sys.argv[1]), sys.argv[2], sys.argv[3]
frames = np.load(frames_path)
client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
meta = client.get_server_metadata()
obs = {"images": frames, "prompt": "put carrot on plate", "rng": np.array([3, 4], np.uint32)}
first = client.infer(obs)
try:
    client.infer({"images": frames.astype(np.float32), "prompt": "x"})
    err = ""
except RuntimeError as e:
    err = str(e)
again = client.infer(obs)
packed = np.frombuffer(msgpack_numpy.packb({"images": frames}), np.uint8)
np.savez(out, actions=first["actions"], again=again["actions"], infer_ms=first["server_timing"]["infer_ms"],
         chunk=meta["chunk_length"], numpy=np.__version__, err=err, packed=packed)
"""


@pytest.fixture(scope="session")
def openpi_python(tmp_path_factory) -> str:
    """Python of a separate virtual environment with the real openpi-client (it pins numpy < 2)."""
    import subprocess
    import venv

    root = tmp_path_factory.mktemp("openpi_client_venv")
    venv.EnvBuilder(with_pip=True).create(root)
    py = str(root / "bin" / "python")
    pip = subprocess.run(
        [py, "-m", "pip", "install", "-q", "--disable-pip-version-check", OPENPI_CLIENT, OPENPI_EXTRA],
        capture_output=True,
        text=True,
        timeout=600,
    )
    if pip.returncode != 0:  # no package index reachable: the rest of this file still tests the protocol
        pytest.skip(f"pip install {OPENPI_CLIENT} failed: {(pip.stderr or pip.stdout).strip().splitlines()[-1:]}")
    return py


@pytest.mark.slow
def test_openpis_own_client_talks_to_the_server(server, policy, openpi_python, tmp_path):
    import subprocess

    frames = _frames(6)
    np.save(tmp_path / "frames.npy", frames)
    run = subprocess.run(
        [openpi_python, "-c", OPENPI_SCRIPT, str(server.port), str(tmp_path / "frames.npy"), str(tmp_path / "o.npz")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    got = np.load(tmp_path / "o.npz")
    assert str(got["numpy"]).startswith("1.")  # really the other environment
    want = policy.act(frames[None], PROMPTS[:1], seed=np.array([[3, 4]], np.uint32))[0]
    np.testing.assert_array_equal(got["actions"], want)
    np.testing.assert_array_equal(got["again"], want)  # the connection survived the bad request
    assert int(got["chunk"]) == 14 and float(got["infer_ms"]) > 0
    assert "observation.images: expected uint8" in str(got["err"])
    assert got["packed"].tobytes() == wire.packb({"images": frames})  # openpi's encoder writes our bytes


@pytest.mark.slow
def test_vipra_serve_and_eval_remote_reproduce_the_in_process_eval(evaluated, tmp_path):
    """`vipra serve` on the tiny finetune artifact; `vipra eval-remote --like` its `make eval` with 2 robots."""
    import json
    import os
    import subprocess
    import sys

    from stages import serve

    store, ev = evaluated
    port = _free_port()
    cmd = [sys.executable, "-m", "stages.cli", "serve", "--policy", f"finetune/{ev.inputs['policy']}"]
    cmd += ["--store", str(store.root), "--port", str(port), "--batch-sizes", "1,2,4", "--window-ms", "5"]
    with open(tmp_path / "serve.log", "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=os.environ.copy())
    try:
        try:
            wait_until_ready("127.0.0.1", port, proc, timeout=600)
        except RuntimeError as e:
            raise AssertionError(f"{e}: " + (tmp_path / "serve.log").read_text()[-2000:]) from None
        out = tmp_path / "remote"
        argv = ["--server", f"ws://127.0.0.1:{port}", "--like", f"eval/{ev.id}", "--store", str(store.root)]
        rc = serve.eval_remote_main([*argv, "--clients", "2", "--out", str(out)])
        summary = json.loads((out / "summary.json").read_text())
        assert summary["episodes"] == 8 and summary["server_timing"]["requests"] == 8 * 5  # 5 replans each
        assert summary["server_timing"]["batch"]["mean"] > 1  # the two robots' requests were batched
        with np.load(ev.file("actions.npz")) as a, np.load(out / "actions.npz") as b:
            # the executed actions of every episode: batches of 1-2 on the server vs 8 in-process
            diff = float(np.abs(a["actions"] - b["actions"][: len(a["actions"])]).max())
        assert diff < 1e-4, diff
        assert rc == 0  # the success table equals the in-process one
        assert summary["table"] == json.loads(ev.file("summary.json").read_text())["table"]
    finally:
        proc.terminate()
        proc.wait(30)
    text = (tmp_path / "serve.log").read_text()
    assert "compiled batch sizes 1,2,4" in text and "(ready)" in text
