"""bus/wire.py: every message kind round-trips; anything malformed is a counted drop, never an exception."""
from __future__ import annotations

import logging
import threading

import msgpack
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from bus import keys, wire

RUN = "t"


def t(*shape, dtype=torch.float32):
    return torch.arange(int(torch.tensor(shape).prod()) if shape else 1, dtype=torch.float64).reshape(shape).to(dtype)


def fields(kind: str) -> dict:
    """A valid payload of every kind (shapes as a 2-image, 3-rollout, 2-agent batch would have)."""
    G = 6
    return {
        "episodes": dict(batch=3, slot=2, epoch_end=False, epoch=1, stage=2, mode="train", policy="sample", version=7, seed=0,
                         communicate=True, window=4, stride=0, horizon=7, consensus="exact", tol=1e-6, max_rounds=100,
                         image_ids=t(2, dtype=torch.long),
                         images=t(2, 1, 28, 28), poses0=t(2, 3, 2, 2, dtype=torch.long)),
        "msg": dict(batch=3, step=0, message=t(G, 12)),
        "consensus": dict(batch=3, round=4, sigma_y=t(G, 10, dtype=torch.float64), sigma_z=torch.tensor(1.5, dtype=torch.float64),
                          max=t(G, 10, dtype=torch.float64), min=t(G, 10, dtype=torch.float64), complete=True, done=False,
                          converged=False, spread=float("inf")),
        "records": dict(batch=3, round=2, agents=torch.tensor([0, 5]), q=t(2, G, 10), held=torch.tensor([1, 0, 1], dtype=torch.uint8),
                        done_mask=torch.zeros(3, dtype=torch.uint8), done=False, last=False),
        "result": dict(batch=3, version=7, error="", classes=t(G, dtype=torch.long), rounds=12, converged=True, spread=1e-7,
                       steps_seconds=0.01, exchange_seconds=0.001, consensus_seconds=0.002),
        "trajectory": dict(batch=3, version=7, policy="sample", poses=t(7, G, 2, dtype=torch.long),
                           actions=t(6, G, dtype=torch.long), log_prob=t(G), q=t(G, 10)),
        "weights": dict(version=7, batch=2, model_config={"window": 4, "hidden": 64}, tensors={"a.weight": t(3, 2), "b": t(4)}),
        "status": dict(version=7, batch=2, epoch=0, stage=1, updates=3, loss=0.5, reward=-0.9, logprob_gap=0.0, q_gap=0.0,
                       staleness=0, note="", train_epoch=0, train_correct=1.75, train_seen=2),
        "outcome": dict(batch=3, ok=True, reason="", labels=t(2, dtype=torch.long), predicted=t(G, dtype=torch.long),
                        agree=True, seconds=0.05),
        "control": dict(batch=3, command="abort", reason="agent 1 died"),
        "trace": dict(batch=3, step=0, horizon=7, window=4, rows=t(2, dtype=torch.long), image=t(2, dtype=torch.long),
                      image_ids=t(2, dtype=torch.long), pose=t(2, 2, dtype=torch.long), action=t(2, dtype=torch.long),
                      scores=t(2, 10), ins=t(1, dtype=torch.long), pixels=t(2, 1, 28, 28, dtype=torch.uint8)),
        "rounds": dict(batch=3, rows=t(2, dtype=torch.long), ratio=t(5, 2, 10)),
    }[kind]


KINDS = sorted(wire.KINDS)


def body(kind_: str, **changes) -> bytes:
    """A valid payload re-packed with some top-level fields changed (None deletes one)."""
    raw = msgpack.unpackb(wire.encode(kind_, RUN, 1, **fields(kind_)), raw=False)
    for k, v in changes.items():
        if v is None:
            raw.pop(k, None)
        else:
            raw[k] = v
    return msgpack.packb(raw, use_bin_type=True)


def test_every_kind_has_a_sample():
    assert set(KINDS) == {"episodes", "msg", "consensus", "records", "result", "trajectory", "weights", "status", "outcome",
                          "control", "trace", "rounds"}


@pytest.mark.parametrize("kind", KINDS)
def test_round_trip(kind):
    sent = fields(kind)
    got = wire.decode(kind, wire.encode(kind, RUN, 1, **sent), run=RUN, sender=1)
    assert got["kind"] == kind and got["sender"] == 1 and got["run"] == RUN
    for name, value in sent.items():
        if isinstance(value, torch.Tensor):
            assert got[name].dtype == value.dtype and torch.equal(got[name], value)
        elif name == "tensors":
            assert set(got[name]) == set(value) and all(torch.equal(got[name][k], value[k]) for k in value)
        else:
            assert got[name] == value


def test_tensor_bytes_are_little_endian_c_order():
    enc = wire.encode_tensor(torch.tensor([[1, 2], [3, 256]], dtype=torch.int32))
    assert enc["dtype"] == "int32" and enc["shape"] == [2, 2]
    assert enc["data"] == b"\x01\0\0\0\x02\0\0\0\x03\0\0\0\x00\x01\0\0"


def rejects(kind, raw, **expect):
    with pytest.raises(wire.WireError):
        wire.decode(kind, raw, **expect)


@pytest.mark.parametrize("kind", KINDS)
def test_rejects_garbage_and_truncation(kind):
    raw = wire.encode(kind, RUN, 1, **fields(kind))
    rejects(kind, b"")
    rejects(kind, b"\xc1garbage")
    rejects(kind, b"\xff" * 40)
    rejects(kind, msgpack.packb([1, 2, 3]))
    for cut in sorted({1, 2, len(raw) // 3, len(raw) // 2, len(raw) - 1}):
        rejects(kind, raw[:cut])
    rejects(kind, raw + b"\x00")  # trailing bytes


@pytest.mark.parametrize("kind", KINDS)
def test_rejects_wrong_header(kind):
    rejects(kind, body(kind, v=wire.KINDS[kind].version + 1))
    rejects(kind, body(kind, v=None))
    rejects(kind, body(kind, kind="msg" if kind != "msg" else "result"))
    rejects(kind, body(kind), run="other")
    rejects(kind, body(kind), sender=2)  # the key names agent 2, the payload says 1
    rejects(kind, body(kind, sender="1"))
    rejects(kind, body(kind, sender=True))


@pytest.mark.parametrize("kind", KINDS)
def test_rejects_missing_extra_and_mistyped_fields(kind):
    names = list(wire.KINDS[kind].fields)
    rejects(kind, body(kind, **{names[0]: None}))
    rejects(kind, body(kind, surprise=1))
    for name, spec in wire.KINDS[kind].fields.items():
        wrong = "text" if spec is not str and not isinstance(spec, wire.Choice) else 12
        rejects(kind, body(kind, **{name: wrong}))


@pytest.mark.parametrize("kind", [k for k in KINDS if any(isinstance(s, wire.Tensor) for s in wire.KINDS[k].fields.values())])
def test_rejects_wrong_dtype_shape_and_byte_count(kind):
    for name, spec in wire.KINDS[kind].fields.items():
        if not isinstance(spec, wire.Tensor):
            continue
        good = wire.encode_tensor(fields(kind)[name])
        other = "uint8" if "uint8" not in spec.dtypes else "int64"
        rejects(kind, body(kind, **{name: {**good, "dtype": other}}))
        rejects(kind, body(kind, **{name: {**good, "dtype": "complex64"}}))
        rejects(kind, body(kind, **{name: {**good, "shape": good["shape"] + [1]}}))  # one dimension too many
        rejects(kind, body(kind, **{name: {**good, "data": good["data"][:-1]}}))  # truncated tensor bytes
        rejects(kind, body(kind, **{name: {**good, "shape": [-1] + good["shape"][1:]}}))
        rejects(kind, body(kind, **{name: {"dtype": good["dtype"], "shape": good["shape"]}}))


def test_rejects_bad_choices_and_maps():
    rejects("episodes", body("episodes", policy="psychic"))
    rejects("episodes", body("episodes", mode="play"))
    rejects("control", body("control", command="explode"))
    rejects("weights", body("weights", model_config={"hidden": [64]}))
    rejects("weights", body("weights", tensors={"a": {"dtype": "float32", "shape": [2], "data": b"\0" * 7}}))



@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300), st.sampled_from(KINDS))
def test_random_bytes_only_ever_raise_wire_error(raw, kind):
    try:
        wire.decode(kind, raw)
    except wire.WireError:
        pass


@settings(max_examples=100, deadline=None)
@given(st.data())
def test_flipped_bytes_only_ever_raise_wire_error(data):
    kind = data.draw(st.sampled_from(KINDS))
    raw = bytearray(wire.encode(kind, RUN, 1, **fields(kind)))
    for _ in range(data.draw(st.integers(1, 4))):
        raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    try:
        wire.decode(kind, bytes(raw))
    except wire.WireError:
        pass


class FakeSample:
    def __init__(self, key, payload):
        self.key_expr = key
        self.payload = payload


def test_listener_drops_counts_and_logs_once_per_kind(caplog):
    drops = wire.Drops("test")
    got = []
    cb = wire.listener("msg", RUN, drops, got.append, sender=keys.sender_of)
    key = keys.agent_msg(RUN, 1)
    good = wire.encode("msg", RUN, 1, **fields("msg"))
    with caplog.at_level(logging.WARNING, logger="maic.bus"):
        cb(FakeSample(key, good))
        for bad in (b"", b"\x93\x01", good[:-3], wire.encode("msg", RUN, 2, **fields("msg")), wire.encode("msg", "x", 1, **fields("msg"))):
            cb(FakeSample(key, bad))
        cb(FakeSample("maic/t/agent/x/msg", good))  # a key without a sender id
    assert len(got) == 1 and drops.counts == {"msg": 6} and drops.total == 6
    assert len([r for r in caplog.records if "dropped a msg payload" in r.getMessage()]) == 1
    assert "msg: 6" in drops.summary()


def test_listener_survives_a_handler_that_raises():
    drops = wire.Drops()

    def handler(msg):
        raise KeyError("boom")

    cb = wire.listener("control", RUN, drops, handler)
    cb(FakeSample(keys.control(RUN), wire.encode("control", RUN, 0, **fields("control"))))
    assert drops.counts == {"control": 1}


def test_keys_scheme():
    assert keys.agent_msg("r", 3) == "maic/r/agent/3/msg"
    assert keys.sender_of(keys.agent_consensus("r", 5)) == 5
    assert keys.sender_of(keys.trajectory("r", 2)) == 2
    assert keys.sender_of(keys.weights("r")) is None
    assert keys.parse_alive(keys.alive("r", "agent", 4)) == ("agent", 4)
    assert keys.parse_alive("maic/r/alive/ghost/1") is None
    for bad in ("a/b", "a*", "", "$x"):
        with pytest.raises(ValueError):
            keys.check_run(bad)
    assert len(set(keys.all_data_keys("r", 3))) == 5 + 6 * 3


def test_garbage_over_a_real_zenoh_session_is_dropped():
    """The same listener behind a real subscriber: every malformed put is counted, the thread lives on."""
    import zenoh

    from bus.session import BusConfig, close_session, free_port, open_session

    drops = wire.Drops()
    got, done = [], threading.Event()

    def handler(msg):
        got.append(msg)
        done.set()

    s = open_session(BusConfig(hub=f"tcp/127.0.0.1:{free_port()}", serve_hub=True, listen=""))
    try:
        sub = s.declare_subscriber(keys.agent_msg(RUN, 1), wire.listener("msg", RUN, drops, handler, keys.sender_of))
        pub = s.declare_publisher(keys.agent_msg(RUN, 1), congestion_control=zenoh.CongestionControl.BLOCK)
        good = wire.encode("msg", RUN, 1, **fields("msg"))
        for bad in (b"", b"\x00" * 9, good[:10], good[:-1], body("msg", v=99)):
            pub.put(bad)
        pub.put(good)
        assert done.wait(5)
        sub.undeclare()
    finally:
        close_session(s)
    assert len(got) == 1 and drops.counts == {"msg": 5}


def test_a_key_of_two_kinds_takes_either_and_nothing_else():
    """A consensus key carries ratio consensus's `consensus` or exact consensus's `records` payloads."""
    for kind in ("consensus", "records"):
        assert wire.decode(("consensus", "records"), wire.encode(kind, RUN, 1, **fields(kind)), RUN, 1)["kind"] == kind
    with pytest.raises(wire.WireError, match="kind 'msg' on a consensus/records key"):
        wire.decode(("consensus", "records"), wire.encode("msg", RUN, 1, **fields("msg")), RUN, 1)
    drops, got = wire.Drops("t"), []
    listen = wire.listener(("consensus", "records"), RUN, drops, got.append, 1)

    class Sample:
        def __init__(self, raw):
            self.payload, self.key_expr = raw, "maic/t/agent/1/consensus"

    listen(Sample(wire.encode("records", RUN, 1, **fields("records"))))
    listen(Sample(b"garbage"))
    assert [m["kind"] for m in got] == ["records"] and drops.counts == {"consensus": 1}
