"""The wire format: msgpack maps with a kind, a schema version and typed fields; tensors as raw bytes.

Every payload is one msgpack map

    {"kind": str, "v": int, "run": str, "sender": int, ...the kind's fields}

and a tensor is the map {"dtype": "float32"|"float64"|"int64"|"int32"|"uint8", "shape": [int, ...],
"data": bin} with the elements in C order, little-endian. Nothing is pickled, so a plain Zenoh
subscriber with msgpack in any language can follow a swarm (docs/WIRE.md has every schema).

`decode` checks everything a payload can get wrong on its own: msgpack that does not parse or is
truncated, a missing or extra field, a wrong type, a wrong schema version, a wrong run, a sender
that is not the one the key names, a tensor whose dtype or number of dimensions is not the
schema's or whose bytes do not match its shape. Receivers check what depends on their state
(rows of the current batch, classes of the model) themselves. Every failure is a
WireError; `listener` turns it into a drop, counted per kind in a `Drops` and logged once per kind,
so that no payload can crash a process.
"""
from __future__ import annotations

import logging
import math
import sys
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Mapping

import msgpack
import numpy as np

if TYPE_CHECKING:
    import torch

log = logging.getLogger("maic.bus")

# The wire's dtypes, little-endian whatever the host. torch is not imported here: a process that only routes,
# watches or supervises (`maic swarm`'s supervisor, `maic watch`) never loads it; tensors decode to torch
# tensors where torch is loaded (any process holding one), to NumPy arrays in the others.
DTYPES = {
    "float32": np.dtype("<f4"),
    "float64": np.dtype("<f8"),
    "int64": np.dtype("<i8"),
    "int32": np.dtype("<i4"),
    "uint8": np.dtype("u1"),
}

MODES = ("train", "eval")
CONSENSUS = ("exact", "ratio")  # how a batch's agents agree: records relayed until all N are held, or ratio consensus
POLICIES = ("greedy", "sample", "uniform")  # the behaviour policies a batch may name (one home: everyone imports these)
COMMANDS = ("abort", "stop")
HEADER = ("kind", "v", "run", "sender")


class WireError(ValueError):
    """A payload that is not a valid message of its kind; the message says what is wrong."""


# --------------------------------------------------------------------------------------- tensors


def encode_tensor(t: torch.Tensor | np.ndarray) -> dict[str, Any]:
    torch = sys.modules.get("torch")  # a torch tensor exists only where torch is loaded
    if torch is not None and isinstance(t, torch.Tensor):
        name = str(t.dtype).removeprefix("torch.")
        if name not in DTYPES:
            raise WireError(f"cannot send a {t.dtype} tensor (dtypes: {', '.join(DTYPES)})")
        array = t.detach().cpu().contiguous().numpy()
    else:
        array = np.asarray(t)
        name = next((n for n, d in DTYPES.items() if d == array.dtype.newbyteorder("<")), None)
        if name is None:
            raise WireError(f"cannot send a {array.dtype} array (dtypes: {', '.join(DTYPES)})")
    data = np.ascontiguousarray(array, dtype=DTYPES[name]).tobytes()
    return {"dtype": name, "shape": list(array.shape), "data": data}


def decode_tensor(obj: Any, where: str = "tensor") -> torch.Tensor:
    """A torch tensor (a NumPy array in a process that has not loaded torch: see DTYPES)."""
    if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
        raise WireError(f"{where}: not a tensor map {{dtype, shape, data}}")
    name, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if name not in DTYPES:
        raise WireError(f"{where}: unknown dtype {name!r}")
    if not isinstance(shape, list) or not all(_is_int(s) and s >= 0 for s in shape):
        raise WireError(f"{where}: shape must be a list of non-negative integers, got {shape!r}")
    if not isinstance(data, bytes):
        raise WireError(f"{where}: data must be bytes")
    np_dtype = DTYPES[name]
    count = math.prod(shape)
    if len(data) != count * np_dtype.itemsize:
        raise WireError(f"{where}: {len(data)} bytes for shape {shape} of {name} (expected {count * np_dtype.itemsize})")
    array = np.frombuffer(data, dtype=np_dtype).reshape(shape).astype(np_dtype.newbyteorder("="), copy=True)
    torch = sys.modules.get("torch")
    return torch.from_numpy(array) if torch is not None else array


# --------------------------------------------------------------------------------------- schemas


@dataclass(frozen=True)
class Tensor:
    """A tensor field: allowed dtypes and number of dimensions."""

    dtypes: tuple[str, ...]
    ndim: int


@dataclass(frozen=True)
class Choice:
    values: tuple[str, ...]


TENSOR_MAP = "tensor-map"  # {name: tensor}
PLAIN_MAP = "plain-map"  # {name: int | float | str | bool}

F32, F64, I64 = ("float32",), ("float64",), ("int64",)
FLOATS = ("float32", "float64")


@dataclass(frozen=True)
class Kind:
    version: int
    fields: Mapping[str, Any]


KINDS: dict[str, Kind] = {
    "episodes": Kind(4, {
        "batch": int, "slot": int, "epoch_end": bool, "epoch": int, "stage": int, "mode": Choice(MODES), "policy": Choice(POLICIES),
        "version": int, "seed": int, "communicate": bool,
        "window": int, "stride": int, "horizon": int, "consensus": Choice(CONSENSUS), "tol": float, "max_rounds": int,
        "image_ids": Tensor(I64, 1), "images": Tensor(F32, 4), "poses0": Tensor(I64, 4),
    }),
    "msg": Kind(1, {"batch": int, "step": int, "message": Tensor(F32, 2)}),
    "consensus": Kind(1, {
        "batch": int, "round": int, "sigma_y": Tensor(FLOATS, 2), "sigma_z": Tensor(FLOATS, 0),
        "max": Tensor(FLOATS, 2), "min": Tensor(FLOATS, 2),
        "complete": bool, "done": bool, "converged": bool, "spread": float,
    }),
    "records": Kind(1, {  # exact consensus (agents/exact_consensus.py), on the same key as `consensus`
        "batch": int, "round": int, "agents": Tensor(I64, 1), "q": Tensor(F32, 3),
        "held": Tensor(("uint8",), 1), "done_mask": Tensor(("uint8",), 1), "done": bool, "last": bool,
    }),
    "result": Kind(1, {
        "batch": int, "version": int, "error": str, "classes": Tensor(I64, 1), "rounds": int, "converged": bool,
        "spread": float, "steps_seconds": float, "exchange_seconds": float, "consensus_seconds": float,
    }),
    "trajectory": Kind(1, {
        "batch": int, "version": int, "policy": Choice(POLICIES),
        "poses": Tensor(I64, 3), "actions": Tensor(I64, 2), "log_prob": Tensor(F32, 1), "q": Tensor(F32, 2),
    }),
    "weights": Kind(1, {"version": int, "batch": int, "model_config": PLAIN_MAP, "tensors": TENSOR_MAP}),
    "status": Kind(2, {
        "version": int, "batch": int, "epoch": int, "stage": int, "updates": int, "loss": float, "reward": float,
        "logprob_gap": float, "q_gap": float, "staleness": int, "note": str,
        "train_epoch": int, "train_correct": float, "train_seen": int,
    }),
    "outcome": Kind(1, {
        "batch": int, "ok": bool, "reason": str, "labels": Tensor(I64, 1), "predicted": Tensor(I64, 1),
        "agree": bool, "seconds": float,
    }),
    "control": Kind(1, {"batch": int, "command": Choice(COMMANDS), "reason": str}),
    "trace": Kind(1, {
        "batch": int, "step": int, "horizon": int, "window": int, "rows": Tensor(I64, 1), "image": Tensor(I64, 1),
        "image_ids": Tensor(I64, 1), "pose": Tensor(I64, 2), "action": Tensor(I64, 1), "scores": Tensor(F32, 2),
        "ins": Tensor(I64, 1), "pixels": Tensor(("uint8",), 4),
    }),
    "rounds": Kind(1, {"batch": int, "rows": Tensor(I64, 1), "ratio": Tensor(F32, 3)}),
}


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _encode_field(spec: Any, value: Any, where: str) -> Any:
    if isinstance(spec, Tensor):  # a tensor, or one encode_tensor already made (a field sent many times)
        out = value if isinstance(value, dict) else encode_tensor(value)
        if out["dtype"] not in spec.dtypes or len(out["shape"]) != spec.ndim:
            raise WireError(f"{where}: {out['dtype']} tensor of shape {out['shape']} (schema: {spec.dtypes}, {spec.ndim}-d)")
        return out
    if spec == TENSOR_MAP:
        return {str(k): encode_tensor(v) for k, v in value.items()}
    if spec is float:
        return float(value)
    if spec is int:
        return int(value)
    if spec is bool:
        return bool(value)
    if spec is str or isinstance(spec, Choice):
        return str(value)
    return value


def _check_field(spec: Any, value: Any, where: str) -> Any:
    if isinstance(spec, Tensor):
        t = decode_tensor(value, where)
        if value["dtype"] not in spec.dtypes:
            raise WireError(f"{where}: dtype {value['dtype']} (schema: {' or '.join(spec.dtypes)})")
        if t.ndim != spec.ndim:
            raise WireError(f"{where}: {t.ndim}-d tensor of shape {list(t.shape)} (schema: {spec.ndim}-d)")
        return t
    if spec == TENSOR_MAP:
        if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
            raise WireError(f"{where}: not a map of named tensors")
        return {k: decode_tensor(v, f"{where}.{k}") for k, v in value.items()}
    if spec == PLAIN_MAP:
        if not isinstance(value, dict) or not all(
            isinstance(k, str) and isinstance(v, (int, float, str, bool)) for k, v in value.items()
        ):
            raise WireError(f"{where}: not a map of plain values")
        return dict(value)
    if isinstance(spec, Choice):
        if value not in spec.values:
            raise WireError(f"{where}: {value!r} is not one of {', '.join(spec.values)}")
        return value
    if spec is int:
        if not _is_int(value):
            raise WireError(f"{where}: expected an integer, got {type(value).__name__}")
        return value
    if spec is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise WireError(f"{where}: expected a number, got {type(value).__name__}")
        return float(value)
    if spec is bool:
        if not isinstance(value, bool):
            raise WireError(f"{where}: expected true or false, got {type(value).__name__}")
        return value
    if spec is str:
        if not isinstance(value, str):
            raise WireError(f"{where}: expected a string, got {type(value).__name__}")
        return value
    raise AssertionError(spec)  # pragma: no cover - a schema typo


def encode(kind: str, run: str, sender: int, **fields: Any) -> bytes:
    """One payload of `kind`; every schema field must be given (and nothing else)."""
    schema = KINDS[kind]
    missing, extra = set(schema.fields) - set(fields), set(fields) - set(schema.fields)
    if missing or extra:
        raise WireError(f"{kind}: missing {sorted(missing)}, unexpected {sorted(extra)}")
    body = {"kind": kind, "v": schema.version, "run": run, "sender": int(sender)}
    for name, spec in schema.fields.items():
        body[name] = _encode_field(spec, fields[name], f"{kind}.{name}")
    return msgpack.packb(body, use_bin_type=True)


def decode(kind: str | tuple[str, ...], raw: bytes, run: str | None = None, sender: int | None = None) -> dict[str, Any]:
    """The validated fields of a `kind` payload (tensors as torch tensors), or WireError. `kind` may name
    several kinds that share a key (`consensus` and `records`): the payload's own kind must be one of them."""
    kinds = (kind,) if isinstance(kind, str) else tuple(kind)
    try:
        body = msgpack.unpackb(raw, raw=False, strict_map_key=True)
    except Exception as exc:  # ExtraData, FormatError, StackError, UnicodeDecodeError, ValueError...
        raise WireError(f"not msgpack ({type(exc).__name__}: {exc})") from None
    if not isinstance(body, dict):
        raise WireError(f"not a msgpack map (got {type(body).__name__})")
    if body.get("kind") not in kinds:
        raise WireError(f"kind {body.get('kind')!r} on a {'/'.join(kinds)} key")
    kind = body["kind"]
    schema = KINDS[kind]
    if body.get("v") != schema.version:
        raise WireError(f"{kind} schema version {body.get('v')!r} (this maic speaks {schema.version})")
    if run is not None and body.get("run") != run:
        raise WireError(f"run {body.get('run')!r} (expected {run!r})")
    if not _is_int(body.get("sender")):
        raise WireError("sender must be an integer")
    if sender is not None and body["sender"] != sender:
        raise WireError(f"sender {body['sender']} on the key of {sender}")
    missing = set(schema.fields) - set(body)
    extra = set(body) - set(schema.fields) - set(HEADER)
    if missing or extra:
        raise WireError(f"{kind}: missing fields {sorted(missing)}, unexpected fields {sorted(extra)}")
    out: dict[str, Any] = {"kind": kind, "run": body["run"], "sender": body["sender"]}
    for name, spec in schema.fields.items():
        out[name] = _check_field(spec, body[name], f"{kind}.{name}")
    return out


# ------------------------------------------------------------------------------------- receiving


class Drops:
    """Payloads dropped, per kind; each kind is logged once (the first time), then only counted."""

    def __init__(self, owner: str = ""):
        self.owner = owner
        self.counts: dict[str, int] = {}
        self._lock = threading.Lock()

    def drop(self, kind: str, reason: str, key: str = "") -> None:
        with self._lock:
            first = kind not in self.counts
            self.counts[kind] = self.counts.get(kind, 0) + 1
        if first:
            where = f" on {key}" if key else ""
            log.warning("%sdropped a %s payload%s: %s (further %s drops are counted, not logged)",
                        f"{self.owner}: " if self.owner else "", kind, where, reason, kind)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def summary(self) -> str:
        with self._lock:
            if not self.counts:
                return "no payload dropped"
            return "dropped " + ", ".join(f"{k}: {v}" for k, v in sorted(self.counts.items()))


def _payload_bytes(sample: Any) -> bytes:
    payload = sample.payload
    return payload.to_bytes() if hasattr(payload, "to_bytes") else bytes(payload)


def listener(
    kind: str | tuple[str, ...],
    run: str,
    drops: Drops,
    handler: Callable[[dict[str, Any]], None],
    sender: int | Callable[[str], int | None] | None = 0,
) -> Callable[[Any], None]:
    """A Zenoh subscriber callback: decode `kind`, check run and sender, hand it on; never raises.

    sender: the id the payload must carry (0 for the world and the learner), or a function of the
    key (bus.keys.sender_of for per-agent keys). Exceptions from `handler` are drops too: a payload
    that passed decoding but does not fit the receiver's state must not kill the callback thread.
    Drops are counted under the first kind named.
    """
    counted = kind if isinstance(kind, str) else kind[0]

    def callback(sample: Any) -> None:
        key = str(getattr(sample, "key_expr", ""))
        try:
            expected = sender(key) if callable(sender) else sender
            if callable(sender) and expected is None:
                raise WireError(f"no sender id in key {key}")
            msg = decode(kind, _payload_bytes(sample), run=run, sender=expected)
            handler(msg)
        except WireError as exc:
            drops.drop(counted, str(exc), key)
        except Exception as exc:  # a handler bug or an unexpected payload: dropped, never fatal
            drops.drop(counted, f"{type(exc).__name__}: {exc}", key)

    return callback
