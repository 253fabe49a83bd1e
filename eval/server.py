"""`onevla serve`: a policy behind a websocket, on openpi's wire protocol (eval/wire.py, docs/serving.md).

The server wraps the policy that `onevla eval` rolls out (`make_policy`: a checkpoint, its blind twin, or
`random`), so chunk queueing, normalisation and post-processing are the same code as in process. Each
connection is its own episode stream: a `session()` of the loaded policy, reset with a seed, then asked for
one action per observation. One model serves every connection: model calls run one at a time on one
worker thread, off the event loop, so a slow call never stalls the handshakes, pings and other clients'
messages (the blocking that openpi#717 reports). `GET /healthz` answers JSON; any other path but `/` is a
404 naming the two. A refused message gets an error text frame and the connection keeps serving; a
message over `max_message_mb` closes that connection (websocket code 1009) and the server keeps serving.

Loopback by default: binding another address exposes the policy to the network, so it takes
`--allow-remote`.
"""

import asyncio
import ipaddress
import json
import sys
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from http import HTTPStatus

import numpy as np

from onevla import __version__
from onevla.errors import ConfigError, OneVLAError, ProtocolError
from onevla.eval import wire
from onevla.eval.policies import (
    CHECKPOINT_FORMS,
    CHECKPOINT_KINDS,
    is_valid_policy,
    make_policy,
    policy_identity,
)
from onevla.eval.policy_config import PolicyConfig
from onevla.sim import contracts as C

HEALTH_PATH = "/healthz"
POLICY_PATH = "/"
SERVABLE = ("random", *CHECKPOINT_FORMS)  # the expert needs the simulator's state: it cannot be served


@dataclass(frozen=True)
class ServeConfig:
    """Serve a policy over a websocket (openpi's protocol) for clients in other processes or machines."""

    # The policy: checkpoint:RUN[/STEP] (a trained OneVLA), blind:RUN[/STEP], or random (to test a client).
    policy: str = "random"
    host: str = "127.0.0.1"  # address to bind; anything but loopback needs --allow-remote
    port: int = 8000  # TCP port; 0 picks a free one (printed)
    allow_remote: bool = False  # bind a non-loopback host (the policy is then reachable from the network)
    max_message_mb: float = 16.0  # [MiB] larger messages close their connection (code 1009)
    # How a checkpoint policy acts (chunks, ensembling, gripper, STOP threshold, CoT, weights, threads).
    checkpoint: PolicyConfig = field(default_factory=PolicyConfig)

    def __post_init__(self):
        kind = self.policy.partition(":")[0]
        if not is_valid_policy(self.policy) or kind not in ("random", *CHECKPOINT_KINDS):
            raise ConfigError(
                f"cannot serve policy {self.policy!r}; servable: {', '.join(SERVABLE)} (the expert reads the "
                "simulator's state, which a remote client does not send)"
            )
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"port must be in 0..65535 (0: any free port); got {self.port}")
        if not self.max_message_mb > 0:
            raise ConfigError(f"max_message_mb must be > 0; got {self.max_message_mb}")
        if not self.allow_remote and not is_loopback(self.host):
            raise ConfigError(
                f"host {self.host!r} is not a loopback address: serving there exposes the policy to the "
                "network; pass --allow-remote to do so on purpose, or use 127.0.0.1"
            )


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def model_facts(policy) -> dict:
    """What a client needs to know of the model behind `policy` to send it what it reads: the cameras per
    task type, the image sizes, the chunk horizon and how many actions run per chunk; for a policy without
    a model (random), none of these."""
    model = getattr(policy, "model", None)
    if model is None:
        return {"cameras": {}, "image_size": None, "history_image_size": None, "horizon": 1, "execute": 1}
    config = model.config
    return {
        "cameras": {task: list(config.cameras(task)) for task in C.TASK_TYPES},
        "image_size": config.vision.image_size,
        "history_image_size": config.vision.history_image_size,
        "max_history_frames": config.max_history_frames,
        "horizon": policy.horizon,
        "execute": 1 if policy.config.ensemble else policy.config.execute,
        "preset": config.preset,
    }


def metadata(name: str, policy, max_message_bytes: int) -> dict:
    """The map a client receives on connect (every value msgpack-able)."""
    from onevla.eval.evaluate import code_revision

    return {
        "protocol": wire.PROTOCOL,
        "server": f"onevla-sim {__version__}",
        "code_revision": code_revision(),
        "policy": name,
        "identity": policy_identity(policy),
        "action": {
            "dim": C.ACTION_DIM,
            "names": list(C.ACTION_NAMES),
            "low": C.ACTION_LOW.tolist(),
            "high": C.ACTION_HIGH.tolist(),
        },
        "observation": {"keys": list(C.OBS_KEYS), "state_dim": C.STATE_DIM, "task_types": list(C.TASK_TYPES)},
        **model_facts(policy),
        "max_message_bytes": max_message_bytes,
    }


class PolicyServer:
    """One policy served to any number of connections; `run()` serves until `stop()` (thread-safe)."""

    def __init__(self, name: str, policy, host: str = "127.0.0.1", port: int = 0, max_message_mb: float = 16):
        self.name, self.policy, self.host, self.port = name, policy, host, port
        self.max_message_bytes = int(max_message_mb * 2**20)
        self.metadata = metadata(name, policy, self.max_message_bytes)
        self._packed_metadata = wire.packb(self.metadata)
        self._model = ThreadPoolExecutor(1, thread_name_prefix="onevla-policy")  # model calls, one at a time
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Future | None = None
        self.connections = self.requests = 0

    # --- http: health and unknown paths -------------------------------------------------------------------
    def _process_request(self, connection, request):
        if request.path == HEALTH_PATH:
            body = {"status": "ok", "policy": self.name, "protocol": wire.PROTOCOL,
                    "connections": self.connections, "requests": self.requests}  # fmt: skip
            response = connection.respond(HTTPStatus.OK, json.dumps(body) + "\n")
            response.headers["Content-Type"] = "application/json"
            return response
        if request.path != POLICY_PATH:
            return connection.respond(
                HTTPStatus.NOT_FOUND,
                f"unknown path {request.path!r}: the policy is a websocket at {POLICY_PATH}, "
                f"health at {HEALTH_PATH}\n",
            )
        return None

    # --- websocket: one episode stream per connection -----------------------------------------------------
    async def _handler(self, ws) -> None:
        self.connections += 1
        try:
            session = self.policy.session()
            await ws.send(self._packed_metadata)
            episode = {"seed": None, "step": 0}
            async for message in ws:
                received = time.perf_counter()
                try:
                    reply = await self._answer(session, episode, message)
                except OneVLAError as exc:
                    await ws.send(wire.error_text(exc))
                    continue
                except Exception as exc:  # a fault of the policy: named to the client, logged, still serving
                    traceback.print_exc(file=sys.stderr)
                    await ws.send(
                        wire.error_text(RuntimeError(f"the policy failed: {type(exc).__name__}: {exc}"))
                    )
                    continue
                reply[wire.TIMING]["total_ms"] = 1000 * (time.perf_counter() - received)
                await ws.send(wire.packb(reply))
        finally:
            self.connections -= 1

    async def _answer(self, session, episode: dict, message) -> dict:
        loop = asyncio.get_running_loop()
        decoded = wire.unpackb(message)
        if not isinstance(decoded, dict):
            raise ProtocolError(
                f"a message must be a map (an observation or a reset); got a {type(decoded).__name__}"
            )
        self.requests += 1
        seed = wire.reset_seed(decoded)
        if seed is not None:
            await loop.run_in_executor(self._model, session.reset, None, seed)
            episode.update(seed=seed, step=0)
            return {wire.RESET: {wire.SEED: seed}, wire.TIMING: {"infer_ms": 0.0}}
        obs = wire.observation_from_message(decoded)
        if episode["seed"] is None:
            raise ProtocolError(
                f"send {{'{wire.RESET}': {{'{wire.SEED}': N}}}} before the first observation: the episode "
                "seed fixes the policy's noise, so a seed decides the episode as in `onevla eval`"
            )
        queued = time.perf_counter()
        action, infer_s, text = await loop.run_in_executor(self._model, _act, session, obs)
        reply = {wire.ACTIONS: action[None], wire.STEP: episode["step"],
                 wire.TIMING: {"infer_ms": 1000 * infer_s,
                               "wait_ms": 1000 * (time.perf_counter() - queued - infer_s)}}  # fmt: skip
        if text is not None:
            reply[wire.TEXT] = text
        episode["step"] += 1
        return reply

    # --- lifetime -----------------------------------------------------------------------------------------
    async def run(self, ready=None) -> None:
        """Serve until `stop()`; `ready(port)` is called once listening (the bound port, when 0 was asked)."""
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stop = self._loop.create_future()
        async with serve(self._handler, self.host, self.port, process_request=self._process_request,
                         max_size=self.max_message_bytes, compression=None) as server:  # fmt: skip
            self.port = server.sockets[0].getsockname()[1]
            if ready is not None:
                ready(self.port)
            await self._stop
        self._model.shutdown(wait=True)

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(lambda: self._stop.done() or self._stop.set_result(None))

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"


def _act(session, obs: dict) -> tuple[np.ndarray, float, str | None]:
    """One step of `session` (on the model thread): the action, the seconds it took, the chain of thought
    of the model call that made it (when the policy generates one)."""
    started = time.perf_counter()
    calls = len(getattr(session, "texts", ()))
    action = np.asarray(session.act(obs), np.float32)
    texts = getattr(session, "texts", ())
    return action, time.perf_counter() - started, texts[-1] if len(texts) > calls else None


class ServerThread:
    """A PolicyServer on a background thread (tests, the bench, notebooks): `with ServerThread(...) as s:`
    serves at `s.url` until the block ends, then releases the port."""

    def __init__(self, server: PolicyServer):
        self.server = server
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="onevla-serve", daemon=True)

    def _run(self) -> None:
        try:
            asyncio.run(self.server.run(ready=lambda _: self._ready.set()))
        except BaseException as exc:  # reported by start()
            self._error = exc
            self._ready.set()

    def start(self) -> "ServerThread":
        self._thread.start()
        if not self._ready.wait(60):
            raise RuntimeError(f"the policy server on port {self.server.port} did not start in 60 s")
        if self._error is not None:
            raise self._error
        return self

    def close(self) -> None:
        self.server.stop()
        self._thread.join(30)

    @property
    def url(self) -> str:
        return self.server.url

    def __enter__(self) -> "ServerThread":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


def serve_main(config: ServeConfig) -> None:
    """`onevla serve`: load the policy, serve it until Ctrl-C or SIGTERM."""
    import signal

    policy = make_policy(config.policy, config.checkpoint)
    server = PolicyServer(config.policy, policy, config.host, config.port, config.max_message_mb)

    def ready(port: int) -> None:
        url = server.url
        print(f"serving {config.policy} at {url}/ (protocol {wire.PROTOCOL}); health at "
              f"http://{url.removeprefix('ws://')}{HEALTH_PATH}; Ctrl-C stops", flush=True)  # fmt: skip

    async def main() -> None:
        loop = asyncio.get_running_loop()
        loop.add_signal_handler(signal.SIGTERM, server.stop)
        try:
            await server.run(ready)
        except OSError as exc:  # the port is taken, the address is not this machine's
            raise ConfigError(
                f"cannot listen on {config.host}:{config.port}: {exc.strerror or exc}"
            ) from None

    try:
        asyncio.run(main())
    except KeyboardInterrupt:
        pass
    print("server stopped", flush=True)
