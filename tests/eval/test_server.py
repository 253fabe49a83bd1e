"""`onevla serve` and `remote:` policies: openpi's client against our server, the same episodes through the
server as in process, bad input answered and survived, several clients, reconnects, timeouts and the port
released, on an untrained tiny checkpoint (its actions are deterministic, which is all these tests need)."""

import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import msgpack
import numpy as np
import pytest
from websockets.sync.client import connect

from onevla.errors import ConfigError, RemoteError
from onevla.eval import wire
from onevla.eval.checkpoint_policy import CheckpointPolicy
from onevla.eval.evaluate import EvalConfig, evaluate
from onevla.eval.policies import make_policy
from onevla.eval.policy_config import PolicyConfig
from onevla.eval.remote import RemotePolicy
from onevla.eval.server import PolicyServer, ServeConfig, ServerThread
from onevla.model.config import make_config
from onevla.sim import contracts as C
from onevla.tools.bench_model import untrained_model

TASK = "OneVLA/WidowX-PutCarrotOnPlate-v0"
MODEL_SIZE = 64  # [px] the model's image size; the envs below render at 112, so the client resizes


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("serve") / "tiny"
    untrained_model(make_config("tiny", vision={"image_size": MODEL_SIZE})).save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def server(model_dir):
    """The checkpoint served on an ephemeral loopback port for the whole module."""
    policy = make_policy(f"checkpoint:{model_dir}", PolicyConfig(weights="raw"))
    with ServerThread(PolicyServer(f"checkpoint:{model_dir}", policy, port=0)) as running:
        yield running


def _obs(task: str = C.TASK_MANI, size: int = 112, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    cameras = C.CAMERAS if task == C.TASK_MANI else C.NAV_CAMERAS
    return {
        C.OBS_IMAGES: {c: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in cameras},
        C.OBS_INSTRUCTION: "put the carrot on the plate" if task == C.TASK_MANI else "walk to the sofa",
        C.OBS_STATE: rng.normal(size=C.STATE_DIM).astype(np.float32),
        C.OBS_TASK: task,
    }


def _in_process_actions(model_dir, observations: list[dict], seed: int) -> list[np.ndarray]:
    policy = CheckpointPolicy(str(model_dir), PolicyConfig(weights="raw"))
    policy.reset(None, seed)
    return [policy.act(obs) for obs in observations]


def _episodes(out) -> list[dict]:
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in ("policy", "policy_identity")} for r in rows]


# --- the protocol, through openpi's own client --------------------------------------------------------------
def test_openpi_client_reads_the_metadata_and_gets_the_in_process_actions(server, model_dir):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    client = WebsocketClientPolicy(host="127.0.0.1", port=server.server.port)
    meta = client.get_server_metadata()
    assert meta["protocol"] == wire.PROTOCOL and meta["action"]["names"] == list(C.ACTION_NAMES)
    assert meta["image_size"] == MODEL_SIZE and meta["cameras"][C.TASK_MANI] == [C.CAM_THIRD_PERSON]
    assert (
        meta["horizon"] == 5 and meta["execute"] == 1 and meta["identity"]["weights"] == "model.safetensors"
    )
    assert client.infer({"reset": {"seed": 7}})["reset"] == {"seed": 7}
    observations = [_obs(seed=i) for i in range(3)]
    replies = [client.infer(obs) for obs in observations]
    assert [r["step"] for r in replies] == [0, 1, 2]
    assert all(r["actions"].shape == (1, C.ACTION_DIM) and r["actions"].dtype == np.float32 for r in replies)
    assert all(r["server_timing"]["infer_ms"] >= 0 and r["server_timing"]["total_ms"] > 0 for r in replies)
    expected = _in_process_actions(model_dir, observations, seed=7)
    np.testing.assert_array_equal(np.stack([r["actions"][0] for r in replies]), np.stack(expected))
    with pytest.raises(RuntimeError, match="an observation has exactly the keys"):
        client.infer({"prompt": "hello"})  # openpi's client raises an error reply
    assert client.infer(observations[0])["step"] == 3  # and the connection still serves
    client._ws.close()


def test_our_codec_and_openpis_read_each_other():
    from openpi_client import msgpack_numpy

    message = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.uint8(3), "c": ["x", 1.5]}
    for decoded in (wire.unpackb(msgpack_numpy.packb(message)), msgpack_numpy.unpackb(wire.packb(message))):
        np.testing.assert_array_equal(decoded["a"], message["a"])
        assert decoded["b"] == 3 and decoded["b"].dtype == np.uint8 and decoded["c"] == ["x", 1.5]
    text_keys = {"__ndarray__": True, "data": np.float32([1, 2]).tobytes(), "dtype": "<f4", "shape": [2]}
    np.testing.assert_array_equal(wire.unpackb(msgpack.packb(text_keys)), [1, 2])  # other languages' clients


# --- the same episodes as in process ------------------------------------------------------------------------
@pytest.mark.parametrize("suite", ["bridge", "r2r"])
def test_remote_evaluation_gives_the_in_process_episodes(server, model_dir, tmp_path, suite):
    common = {"suite": suite, "episodes": 2, "max_steps": 8, "image_size": 112, "seed": 3,
              "checkpoint": PolicyConfig(weights="raw")}  # fmt: skip
    if suite == "bridge":
        common["tasks"] = ("PutCarrotOnPlate",)
    local = evaluate(EvalConfig(policy=(f"checkpoint:{model_dir}",), out=str(tmp_path / "local"), **common))
    remote = evaluate(EvalConfig(policy=(f"remote:{server.url}",), out=str(tmp_path / "remote"), **common))
    assert _episodes(tmp_path / "local") == _episodes(tmp_path / "remote")
    (env_id,) = local["policies"][f"checkpoint:{model_dir}"]["tasks"]
    identity = remote["checkpoints"][f"remote:{server.url}"]
    assert (
        identity["served"]["weights_sha256"]
        == local["checkpoints"][f"checkpoint:{model_dir}"]["weights_sha256"]
    )
    assert env_id in remote["policies"][f"remote:{server.url}"]["tasks"]


def test_client_side_resizing_sends_only_the_model_cameras_at_the_model_size(server):
    policy = RemotePolicy(server.url)
    policy.reset(None, 0)
    policy.act(_obs(size=224))
    resized = policy.bytes_sent
    full = len(wire.packb(wire.observation_message(_obs(size=224))))
    assert resized < full / 20  # one camera of two, at 64 px instead of 224
    assert resized > MODEL_SIZE * MODEL_SIZE * 3
    policy.close()


def test_several_clients_at_once_get_their_own_episodes(server, model_dir):
    observations = [_obs(seed=i) for i in range(4)]
    results: dict[int, list] = {}

    def client(seed: int) -> None:
        policy = RemotePolicy(server.url)
        policy.reset(None, seed)
        results[seed] = [policy.act(obs) for obs in observations]
        policy.close()

    threads = [threading.Thread(target=client, args=(seed,)) for seed in (0, 1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    for seed in (0, 1, 2):
        np.testing.assert_array_equal(
            np.stack(results[seed]), np.stack(_in_process_actions(model_dir, observations, seed))
        )
    assert not np.array_equal(np.stack(results[0]), np.stack(results[1]))  # seeds decide the noise


# --- bad input: an error reply, and the connection keeps serving --------------------------------------------
def _raw_array(dtype: str, shape, data: bytes) -> dict:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": list(shape)}


def _with(**changes) -> bytes:
    obs = wire.observation_message(_obs(size=MODEL_SIZE))
    obs.update(changes)
    return wire.packb(obs)


BAD_MESSAGES = {
    "not msgpack": (b"\xc1\xff\x00", "not valid msgpack"),
    "text frame": ("hello", "binary msgpack"),
    "a list": (msgpack.packb([1, 2]), "must be a map"),
    "wrong keys": (msgpack.packb({"obs": 1}), "missing ['images', 'instruction', 'state', 'task']"),
    "object dtype": (msgpack.packb({"state": _raw_array("|O", (1,), b"\x00" * 8)}), "never objects"),
    "bytes do not fit": (
        msgpack.packb({"state": _raw_array("<f4", (14,), b"\x00" * 8)}),
        "holds 56 bytes; its data has 8",
    ),
    "image of 4 channels": (
        _with(images={"third_person": np.zeros((8, 8, 4), np.uint8)}),
        "must be a uint8 (H, W, 3) array; got uint8 (8, 8, 4)",
    ),
    "float image": (_with(images={"third_person": np.zeros((8, 8, 3), np.float32)}), "got float32"),
    "state of 3": (_with(state=np.zeros(3, np.float32)), "shape (14,); got float32 (3,)"),
    "nan state": (_with(state=np.full(14, np.nan, np.float32)), "non-finite"),
    "unknown task": (_with(task="fly"), "must be one of navi, mani"),
    "missing camera": (
        _with(images={"wrist": np.zeros((8, 8, 3), np.uint8)}),
        "lacks camera(s) ['third_person']",
    ),
    "bad reset": (msgpack.packb({"reset": {"seed": -1}}), "seed must be an integer"),
}


@pytest.mark.parametrize("case", list(BAD_MESSAGES))
def test_bad_input_gets_an_error_reply_and_the_connection_keeps_serving(server, case):
    message, expected = BAD_MESSAGES[case]
    with connect(server.url, proxy=None, max_size=None) as ws:
        ws.recv(timeout=10)  # metadata
        ws.send(wire.packb({"reset": {"seed": 0}}))
        ws.recv(timeout=10)
        ws.send(message)
        reply = ws.recv(timeout=10)
        assert isinstance(reply, str) and reply.startswith(wire.ERROR_PREFIX) and expected in reply, reply
        ws.send(_with())
        assert wire.unpackb(ws.recv(timeout=30))["step"] == 0


def test_an_observation_before_any_reset_is_refused(server):
    with connect(server.url, proxy=None) as ws:
        ws.recv(timeout=10)
        ws.send(_with())
        assert "before the first observation" in ws.recv(timeout=10)


def test_an_oversize_message_closes_only_its_connection(model_dir):
    from websockets.exceptions import ConnectionClosed

    server = PolicyServer("random", make_policy("random"), port=0, max_message_mb=0.01)
    with ServerThread(server) as running:
        with connect(running.url, proxy=None, max_size=None) as ws:
            ws.recv(timeout=10)
            ws.send(b"\x00" * 20_000)
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=10)
            assert closed.value.rcvd.code == 1009  # message too big
        policy = RemotePolicy(running.url)  # the server still serves
        policy.reset(None, 0)
        assert policy.act(_obs(size=8)).shape == (C.ACTION_DIM,)
        policy.close()


def test_health_and_unknown_paths_over_http(server):
    http = server.url.replace("ws://", "http://")
    health = json.loads(urllib.request.urlopen(f"{http}/healthz", timeout=10).read())
    assert (
        health["status"] == "ok"
        and health["protocol"] == wire.PROTOCOL
        and health["policy"].startswith("checkpoint:")
    )
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(f"{http}/infer", timeout=10)
    assert err.value.code == 404 and "/healthz" in err.value.read().decode()


# --- the client's faults: unreachable, silent, lost ---------------------------------------------------------
def _bind(port: int) -> None:
    """Bind `port` as a new server would (SO_REUSEADDR, as asyncio's servers set): only a listener still
    holding it makes this fail, not the closed connections' TIME_WAIT."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_unreachable_server_is_a_clear_error_not_a_hang():
    started = time.perf_counter()
    with pytest.raises(RemoteError, match=r"cannot reach a policy server at .*`onevla serve"):
        RemotePolicy(f"ws://127.0.0.1:{_free_port()}", connect_timeout_s=2)
    assert time.perf_counter() - started < 10


def test_a_silent_server_times_out():
    from websockets.sync.server import serve

    def handler(ws):  # metadata, then never a reply
        ws.send(wire.packb({"protocol": wire.PROTOCOL}))
        for _ in ws:
            pass

    with serve(handler, "127.0.0.1", 0) as silent:
        threading.Thread(target=silent.serve_forever, daemon=True).start()
        policy = RemotePolicy(f"ws://127.0.0.1:{silent.socket.getsockname()[1]}", reply_timeout_s=0.5)
        with pytest.raises(RemoteError, match=r"no reply within 0\.5 s"):
            policy.reset(None, 0)
        policy.close()
        silent.shutdown()


def test_a_server_that_speaks_another_protocol_is_refused():
    from websockets.sync.server import serve

    with serve(lambda ws: ws.send(wire.packb({"protocol": "other/9"})), "127.0.0.1", 0) as other:
        threading.Thread(target=other.serve_forever, daemon=True).start()
        with pytest.raises(RemoteError, match="speaks protocol 'other/9'"):
            RemotePolicy(f"ws://127.0.0.1:{other.socket.getsockname()[1]}")
        other.shutdown()


def test_a_lost_connection_is_reopened_and_the_episode_replayed(model_dir):
    policy_config = PolicyConfig(weights="raw")
    observations = [_obs(seed=i) for i in range(5)]
    first = ServerThread(
        PolicyServer("ckpt", make_policy(f"checkpoint:{model_dir}", policy_config), port=0)
    ).start()
    port = first.server.port
    client = RemotePolicy(first.url)
    client.reset(None, 11)
    actions = [client.act(obs) for obs in observations[:3]]
    first.close()  # the server goes away mid-episode ...
    _bind(port)  # ... and releases its port
    second = ServerThread(
        PolicyServer("ckpt", make_policy(f"checkpoint:{model_dir}", policy_config), port=port)
    )
    with second:
        actions += [client.act(obs) for obs in observations[3:]]
        client.close()
    np.testing.assert_array_equal(
        np.stack(actions), np.stack(_in_process_actions(model_dir, observations, 11))
    )


# --- the command line ---------------------------------------------------------------------------------------
def test_serve_config_refuses_the_expert_an_exposed_host_and_a_bad_port():
    with pytest.raises(ConfigError, match="cannot serve policy 'expert'"):
        ServeConfig(policy="expert")
    with pytest.raises(ConfigError, match="--allow-remote"):
        ServeConfig(host="0.0.0.0")
    assert ServeConfig(host="0.0.0.0", allow_remote=True).host == "0.0.0.0"
    with pytest.raises(ConfigError, match=r"port must be in 0\.\.65535"):
        ServeConfig(port=70000)


def test_onevla_serve_serves_until_sigterm_and_releases_its_port():
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    command = [sys.executable, "-m", "onevla.tools.cli", "serve", "--policy", "random", "--port", "0"]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 60)
        assert ready, "onevla serve printed nothing in 60 s"
        line = proc.stdout.readline()
        url = line.split(" at ")[1].split("/ ")[0]
        policy = RemotePolicy(url)
        policy.reset(None, 0)
        assert policy.act(_obs(size=8)).shape == (C.ACTION_DIM,)
        policy.close()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "server stopped" in out
    _bind(int(url.rsplit(":", 1)[1]))


def test_onevla_serve_names_a_missing_checkpoint(tmp_path):
    command = [sys.executable, "-m", "onevla.tools.cli", "serve", "--policy", f"checkpoint:{tmp_path}/none"]
    proc = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "onevla serve: error: no checkpoint at" in proc.stderr
    assert "Traceback" not in proc.stderr
