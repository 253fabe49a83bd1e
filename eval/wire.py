"""The policy server's wire format, openpi's: msgpack messages over a websocket, numpy arrays as maps.

An array travels as the map {b"__ndarray__": True, b"data": raw bytes, b"dtype": numpy dtype string,
b"shape": [ints]}, a numpy scalar as {b"__npgeneric__": True, b"data": value, b"dtype": string}: the
encoding of openpi's `openpi_client.msgpack_numpy`, so its client and ours read each other's messages (the
keys may also come as text strings, for clients in languages where bytes keys are awkward).
Nothing is ever unpickled: decoding accepts only bool, integer, float and string dtypes, and an array whose
bytes do not match its dtype and shape exactly is refused. The messages themselves (docs/serving.md):

- server -> client, once on connect: the metadata map (`PROTOCOL`, the action layout, cameras, image size,
  horizon, the policy's identity, the code revision);
- client -> server: `{"reset": {"seed": N}}` starts an episode on this connection; an observation map
  (the env's keys: images, instruction, state, task) asks for the action of the episode's next step;
- server -> client: `{"reset": {"seed": N}, "server_timing": ...}` or
  `{"actions": float32 (1, 11), "step": t, "server_timing": {"infer_ms", "total_ms"}}`: a chunk of one
  action, since the server does the chunking (queue or ensemble) itself, as the in-process policy does;
- an error is a text frame, "error: what was wrong; what would be right", and the connection keeps serving
  (openpi's client raises it as a RuntimeError).

This module imports no torch and no websockets: a client in another process needs only numpy, msgpack and
Pillow.
"""

import math

import msgpack
import numpy as np

from onevla.errors import ProtocolError
from onevla.images import resize_square
from onevla.sim import contracts as C

PROTOCOL = "onevla-policy/1"  # the metadata's "protocol": a client refuses a server of another
RESET = "reset"
SEED = "seed"
ACTIONS = "actions"
STEP = "step"
TEXT = "text"  # chain of thought of the call that made this step's chunk (a server with cot only)
TIMING = "server_timing"
ERROR_PREFIX = "error: "

_ARRAY, _GENERIC = b"__ndarray__", b"__npgeneric__"
_DTYPE_KINDS = "biufUS"  # bool, int, uint, float, unicode and byte strings: nothing that needs pickle
_KINDS_TEXT = "bool, integer, float or string"
MAX_IMAGE_SIDE = 4096  # [px]
MAX_INSTRUCTION_CHARS = 10_000


def _pack_default(obj):
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind not in _DTYPE_KINDS:
        raise ProtocolError(f"cannot send an array of dtype {obj.dtype}; send {_KINDS_TEXT} arrays")
    if isinstance(obj, np.ndarray):
        obj = np.ascontiguousarray(obj)
        return {_ARRAY: True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {_GENERIC: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise ProtocolError(f"cannot send a {type(obj).__name__}; send maps, lists, numbers, strings and arrays")


def packb(message) -> bytes:
    """`message` (maps, lists, numbers, strings, numpy arrays) as one msgpack message."""
    return msgpack.packb(message, default=_pack_default, use_bin_type=True)


def _dtype(value) -> np.dtype:
    text = value.decode() if isinstance(value, bytes) else value
    if not isinstance(text, str):
        raise ProtocolError(f"an array's dtype must be a numpy dtype string such as '<f4'; got {value!r}")
    try:
        dtype = np.dtype(text)
    except TypeError as exc:
        raise ProtocolError(f"an array's dtype {text!r} is not a numpy dtype: {exc}") from None
    if dtype.kind not in _DTYPE_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise ProtocolError(f"an array's dtype must be {_KINDS_TEXT}; got {text!r} (never objects)")
    return dtype


def _unpack_hook(obj: dict):
    if "__ndarray__" in obj or "__npgeneric__" in obj:  # a client that packs the keys as text: the same map
        obj = {(k.encode() if isinstance(k, str) else k): v for k, v in obj.items()}
    if _ARRAY in obj:
        dtype, data, shape = _dtype(obj.get(b"dtype")), obj.get(b"data"), obj.get(b"shape")
        if not isinstance(data, bytes):
            raise ProtocolError("an array's data must be raw bytes (msgpack bin)")
        if not isinstance(shape, list | tuple) or not all(isinstance(n, int) and n >= 0 for n in shape):
            raise ProtocolError(f"an array's shape must be a list of non-negative integers; got {shape!r}")
        if math.prod(shape) * dtype.itemsize != len(data):
            raise ProtocolError(
                f"an array of shape {tuple(shape)} and dtype {dtype.str} holds "
                f"{math.prod(shape) * dtype.itemsize} bytes; its data has {len(data)}"
            )
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if _GENERIC in obj:
        dtype = _dtype(obj.get(b"dtype"))
        try:
            return dtype.type(obj.get(b"data"))
        except (TypeError, ValueError, OverflowError) as exc:
            raise ProtocolError(f"a numpy scalar of dtype {dtype.str} cannot hold {obj.get(b'data')!r}: "
                                f"{exc}") from None  # fmt: skip
    return obj


def unpackb(data) -> object:
    """One message as Python objects and read-only numpy arrays; anything that is not such a message is a
    ProtocolError naming what was wrong (malformed msgpack, a refused dtype, bytes that do not fit)."""
    if isinstance(data, str):
        raise ProtocolError("messages must be binary msgpack frames, not text")
    try:
        return msgpack.unpackb(data, object_hook=_unpack_hook, raw=False, strict_map_key=True)
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack's own errors: ExtraData, FormatError, StackError, ValueError, ...
        raise ProtocolError(f"the message is not valid msgpack: {type(exc).__name__}: {exc}") from None


def error_text(exc: Exception) -> str:
    """The text frame that answers a refused message."""
    return f"{ERROR_PREFIX}{exc}"


# --- observations -------------------------------------------------------------------------------------------
def observation_message(obs: dict, cameras=None, image_size: int | None = None) -> dict:
    """An env observation as the client sends it: only `cameras` (None: all) of its images, each larger than
    `image_size` px (when given) resized to that square by the model's own resize, so the model sees the
    same pixels (a smaller one is sent as it is: the model resizes it the same way), uint8; the state as
    float32; instruction and task as strings."""
    images = obs[C.OBS_IMAGES]
    keep = list(images) if cameras is None else [c for c in cameras if c in images]
    out = {}
    for camera in keep:
        image = np.asarray(images[camera])
        larger = image_size is not None and max(image.shape[:2]) > image_size
        out[camera] = resize_square(image, image_size) if larger else image
    return {
        C.OBS_IMAGES: out,
        C.OBS_INSTRUCTION: str(obs[C.OBS_INSTRUCTION]),
        C.OBS_STATE: np.asarray(obs[C.OBS_STATE], np.float32),
        C.OBS_TASK: str(obs[C.OBS_TASK]),
    }


def observation_from_message(message: dict) -> dict:
    """The env-style observation in a decoded client message, checked: exactly the keys images,
    instruction, state and task; images a map of camera name -> uint8 (H, W, 3); the state float
    (STATE_DIM,) and finite; the task one of the task types. A ProtocolError names the first fault."""
    missing = [k for k in C.OBS_KEYS if k not in message]
    unknown = sorted(map(str, set(message) - set(C.OBS_KEYS)))
    if missing or unknown:
        raise ProtocolError(
            f"an observation has exactly the keys {', '.join(C.OBS_KEYS)} (or is {{'{RESET}': "
            f"{{'{SEED}': N}}}}); missing {missing or 'none'}, unknown {unknown or 'none'}"
        )
    images = message[C.OBS_IMAGES]
    if not isinstance(images, dict) or not images:
        raise ProtocolError(f"'{C.OBS_IMAGES}' must be a non-empty map camera name -> uint8 (H, W, 3) array")
    for camera, image in images.items():
        if not isinstance(camera, str):
            raise ProtocolError(f"camera names must be strings; got {camera!r}")
        if (
            not isinstance(image, np.ndarray)
            or image.dtype != np.uint8
            or image.ndim != 3
            or image.shape[2] != 3
        ):
            got = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
            raise ProtocolError(f"image {camera!r} must be a uint8 (H, W, 3) array; got {got}")
        if not (0 < image.shape[0] <= MAX_IMAGE_SIDE and 0 < image.shape[1] <= MAX_IMAGE_SIDE):
            raise ProtocolError(f"image {camera!r} must be 1..{MAX_IMAGE_SIDE} px a side; got {image.shape}")
    instruction = message[C.OBS_INSTRUCTION]
    if not isinstance(instruction, str) or len(instruction) > MAX_INSTRUCTION_CHARS:
        raise ProtocolError(
            f"'{C.OBS_INSTRUCTION}' must be a string of at most {MAX_INSTRUCTION_CHARS} chars"
        )
    state = message[C.OBS_STATE]
    if not isinstance(state, np.ndarray) or state.dtype.kind != "f" or state.shape != (C.STATE_DIM,):
        got = f"{state.dtype} {state.shape}" if isinstance(state, np.ndarray) else type(state).__name__
        raise ProtocolError(f"'{C.OBS_STATE}' must be a float array of shape ({C.STATE_DIM},); got {got}")
    if not np.all(np.isfinite(state)):
        raise ProtocolError(f"'{C.OBS_STATE}' has non-finite values at {np.flatnonzero(~np.isfinite(state))}")
    task = message[C.OBS_TASK]
    if task not in C.TASK_TYPES:
        raise ProtocolError(f"'{C.OBS_TASK}' must be one of {', '.join(C.TASK_TYPES)}; got {task!r}")
    return {C.OBS_IMAGES: images, C.OBS_INSTRUCTION: instruction,
            C.OBS_STATE: state.astype(np.float32), C.OBS_TASK: task}  # fmt: skip


def reset_seed(message: dict) -> int | None:
    """The seed of a reset message, None for any other message; a malformed reset is a ProtocolError."""
    if RESET not in message:
        return None
    body = message[RESET]
    if len(message) != 1 or not isinstance(body, dict) or set(body) != {SEED}:
        raise ProtocolError(f"a reset message is exactly {{'{RESET}': {{'{SEED}': N}}}}; got keys "
                            f"{sorted(map(str, message))}")  # fmt: skip
    seed = body[SEED]
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or not 0 <= seed < 2**63:
        raise ProtocolError(f"a reset's seed must be an integer in [0, 2**63); got {seed!r}")
    return int(seed)


def action_from_reply(reply) -> np.ndarray:
    """The (11,) float32 action of an infer reply (the one row of its "actions")."""
    actions = reply.get(ACTIONS) if isinstance(reply, dict) else None
    if not isinstance(actions, np.ndarray) or actions.shape not in ((1, C.ACTION_DIM), (C.ACTION_DIM,)):
        got = f"{actions.dtype} {actions.shape}" if isinstance(actions, np.ndarray) else repr(actions)[:80]
        raise ProtocolError(f"a reply's '{ACTIONS}' must be a (1, {C.ACTION_DIM}) array; got {got}")
    return np.asarray(actions, np.float32).reshape(C.ACTION_DIM)
