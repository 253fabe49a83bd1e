"""`remote:ws://HOST:PORT`: a policy served elsewhere (`onevla serve`, or any server speaking its protocol,
eval/wire.py) behind the eval `Policy` protocol, so `onevla eval` rolls it through every suite.

Small payloads: only the cameras the server's metadata names for the task are sent, each resized here to
the server's image size when larger (the model's own resize, so the model sees the same pixels), as uint8.
The same per-episode results as in process: a reset sends the episode seed, which seeds the server's noise.
(Navigation history frames are kept by the server at the size they arrive: with the env rendering at the
model's image size, the default, nothing is resized and every frame is the in-process one.)

Faults: an unreachable server is a RemoteError naming it after `connect_timeout_s`; a reply slower than
`reply_timeout_s` is one too (never a hang). A connection lost mid-episode is reopened (up to `reconnects`
times) and the episode so far replayed to the server's new session: the server is deterministic per seed,
so its replayed actions must equal those already taken, which is checked, as is that the server still
serves the same policy. An error reply ("error: ...") is raised as a RemoteError with the server's words.
"""

import time

import numpy as np

from onevla.errors import ProtocolError, RemoteError
from onevla.eval import wire
from onevla.sim import contracts as C

PREFIX = "remote"
FORM = f"{PREFIX}:ws://HOST:PORT"
CONNECT_TIMEOUT_S = 10.0
REPLY_TIMEOUT_S = 300.0  # a paper-size model on a CPU takes seconds per chunk; a lost server still ends
RECONNECTS = 3


def remote_url(name: str) -> str | None:
    """The server URL of a "remote:ws://..." (or wss://) policy name, else None."""
    kind, sep, url = name.partition(":")
    return url if sep and kind == PREFIX and url.startswith(("ws://", "wss://")) and len(url) > 6 else None


class RemotePolicy:
    """The policy a server at `url` serves, acting through one websocket connection."""

    name = PREFIX

    def __init__(self, url: str, connect_timeout_s: float = CONNECT_TIMEOUT_S,
                 reply_timeout_s: float = REPLY_TIMEOUT_S, reconnects: int = RECONNECTS):  # fmt: skip
        self.url = url
        self.connect_timeout_s, self.reply_timeout_s = connect_timeout_s, reply_timeout_s
        self.reconnects = reconnects
        self._ws = None
        self.metadata = self._connect()
        self._sent: list[bytes] = []  # this episode's messages, the reset first: replayed after a reconnect
        self._actions: list[np.ndarray] = []  # the actions they got
        self.texts: list[str] = []
        self.bytes_sent = self.calls = 0

    # --- connection ---------------------------------------------------------------------------------------
    def _connect(self) -> dict:
        from websockets.exceptions import InvalidHandshake, InvalidURI
        from websockets.sync.client import connect

        try:
            self._ws = connect(self.url, open_timeout=self.connect_timeout_s, max_size=None, compression=None,
                               proxy=None, legacy=True)  # fmt: skip
            metadata = wire.unpackb(self._ws.recv(timeout=self.connect_timeout_s))
        except (OSError, TimeoutError, InvalidHandshake, InvalidURI) as exc:
            self.close()
            raise RemoteError(
                f"cannot reach a policy server at {self.url}: {type(exc).__name__}: {exc}; start one with "
                "`onevla serve --policy checkpoint:RUN --port PORT` and give its URL as remote:ws://HOST:PORT"
            ) from None
        except ProtocolError as exc:
            self.close()
            raise RemoteError(f"{self.url} is not a policy server: its first message {exc}") from None
        if not isinstance(metadata, dict) or metadata.get("protocol") != wire.PROTOCOL:
            got = metadata.get("protocol") if isinstance(metadata, dict) else type(metadata).__name__
            self.close()
            raise RemoteError(f"{self.url} speaks protocol {got!r}; this client speaks {wire.PROTOCOL!r}")
        return metadata

    def _reconnect(self, cause: Exception) -> None:
        before = self.metadata.get("identity")
        for attempt in range(self.reconnects):
            time.sleep(min(2.0**attempt, 10.0) * 0.5)
            try:
                self.metadata = self._connect()
                break
            except RemoteError:
                if attempt == self.reconnects - 1:
                    raise RemoteError(
                        f"lost the connection to {self.url} ({type(cause).__name__}: {cause}) and could not "
                        f"reconnect in {self.reconnects} tries"
                    ) from None
        if self.metadata.get("identity") != before:
            raise RemoteError(f"{self.url} serves another policy since the connection was lost; the episode "
                              "cannot go on with it")  # fmt: skip

    def close(self) -> None:
        if self._ws is not None:
            self._ws.close()
            self._ws = None

    def _exchange(self, data: bytes) -> dict:
        """Send one message and return the decoded reply; an error reply is a RemoteError."""
        self._ws.send(data)
        try:
            reply = self._ws.recv(timeout=self.reply_timeout_s)
        except TimeoutError:
            raise RemoteError(f"{self.url} sent no reply within {self.reply_timeout_s:g} s") from None
        if isinstance(reply, str):
            raise RemoteError(f"the policy server {self.url} refused a message: {reply}")
        return wire.unpackb(reply)

    def _call(self, data: bytes) -> dict:
        """Exchange `data` as the next message of the episode, reconnecting and replaying on a lost link."""
        from websockets.exceptions import ConnectionClosed

        self._sent.append(data)
        try:
            return self._exchange(data)
        except (ConnectionClosed, OSError) as exc:
            self._reconnect(exc)
        try:
            reply = self._exchange(self._sent[0])  # the reset, then every observation since
            for i, message in enumerate(self._sent[1:]):
                reply = self._exchange(message)
                replayed = wire.action_from_reply(reply)
                if i < len(self._actions) and not np.array_equal(replayed, self._actions[i]):
                    raise RemoteError(f"{self.url} replayed step {i} of the episode with another action: the "
                                      "server is not deterministic per seed")  # fmt: skip
        except (ConnectionClosed, OSError) as exc:
            raise RemoteError(f"lost the connection to {self.url} again while replaying: {exc}") from None
        return reply

    # --- the Policy protocol ------------------------------------------------------------------------------
    def reset(self, env, seed: int) -> None:
        """Start an episode on the server with `seed` (`env` is not sent: the server sees observations)."""
        self._sent, self._actions, self.texts = [], [], []
        self._call(wire.packb({wire.RESET: {wire.SEED: int(seed)}}))

    def act(self, obs: dict) -> np.ndarray:
        if not self._sent:
            raise RemoteError("call reset(env, seed) before act(obs): the server needs the seed first")
        cameras = self.metadata.get("cameras", {}).get(obs[C.OBS_TASK])
        data = wire.packb(wire.observation_message(obs, cameras, self.metadata.get("image_size")))
        reply = self._call(data)
        action = wire.action_from_reply(reply)
        self._actions.append(action)
        if wire.TEXT in reply:
            self.texts.append(str(reply[wire.TEXT]))
        self.calls += 1
        self.bytes_sent += len(data)
        return action

    def info(self) -> dict:
        """JSON-able: the URL and the served policy's identity (as the server reports it), so a rerun into
        the same eval directory is refused when the server now serves another checkpoint."""
        return {"policy": PREFIX, "url": self.url, "served": self.metadata.get("identity"),
                "protocol": self.metadata.get("protocol")}  # fmt: skip
