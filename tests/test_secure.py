"""Secure mode: mutual TLS to a router hub whose access control is the graph (bus/acl.py, deploy/hub.py).

The probes use bare Zenoh sessions holding the certificates of `maic keys` against the hub the
swarm would open, so each rule is checked on its own in milliseconds; then one secure evaluation
swarm (predictions identical to the vectorized evaluator) and one short secure training run (which
also checks the learner's learning-rate schedule).
Denials are silent (put() succeeds, nothing arrives), so every "nothing arrives" is measured after
an allowed message sent later on the same path has arrived.
"""
from __future__ import annotations

import json
import os
import stat
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("cryptography", reason="secure mode needs the cryptography package (pip install 'maic[secure]')")

import zenoh  # noqa: E402

from bus.acl import access_control  # noqa: E402
from bus.session import BusConfig, BusError, close_session, free_port, open_hub, open_session  # noqa: E402
from deploy.keys import make_keys  # noqa: E402
from support.swarm import LR_SCHEDULE_FLAGS, check_lr_schedule, read_predictions, vectorized  # noqa: E402
from support.watch_probe import poll_state  # noqa: E402

RUN = "sec"
RING4 = [[3], [0], [1], [2]]  # directed ring 0 -> 1 -> 2 -> 3 -> 0: agent i hears i-1 only


@pytest.fixture(scope="module")
def keys_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("keys")
    make_keys(folder, 4)
    return folder


class Hub:
    """A secure hub for RING4 (or the one at `endpoint`) and the client sessions opened against it (all closed at the end)."""

    def __init__(self, keys: Path, endpoint: str = ""):
        self.keys = keys
        self.endpoint = endpoint or f"tls/127.0.0.1:{free_port()}"
        self.router = None if endpoint else open_hub(BusConfig(hub=self.endpoint, tls=str(keys)), access_control(RUN, RING4))
        self.sessions: list = []
        self.got: dict[str, list[tuple[str, bytes]]] = {}
        self.cond = threading.Condition()

    def client(self, identity: str):
        s = open_session(BusConfig(hub=self.endpoint, tls=str(self.keys), identity=identity))
        self.sessions.append(s)
        return s

    def listen(self, session, name: str, key: str) -> None:
        def on(sample):
            with self.cond:
                self.got.setdefault(name, []).append((str(sample.key_expr), sample.payload.to_bytes()))
                self.cond.notify_all()

        self.sessions.append(session.declare_subscriber(key, on))

    def heard(self, name: str) -> list[tuple[str, bytes]]:
        with self.cond:
            return list(self.got.get(name, []))

    def wait_for(self, name: str, item: tuple[str, bytes], timeout: float = 5.0) -> None:
        deadline = time.monotonic() + timeout
        with self.cond:
            while item not in self.got.get(name, []):
                left = deadline - time.monotonic()
                assert left > 0, f"{name} never received {item}; it heard {self.got.get(name)}"
                self.cond.wait(left)
        time.sleep(0.2)  # anything sent before `item` has had its chance to arrive too

    def close(self) -> None:
        for s in reversed(self.sessions):
            if isinstance(s, zenoh.Session):
                close_session(s)
        close_session(self.router)


@pytest.fixture
def hub(keys_dir):
    h = Hub(keys_dir)
    yield h
    h.close()


def key(what: str) -> str:
    return f"maic/{RUN}/{what}"


SETTLE = 0.5  # seconds for subscriptions to reach the publishers through the hub


# ------------------------------------------------------------------------------- authentication


def _bare(endpoint: str, **tls: str):
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    for k, v in tls.items():
        conf.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
    return zenoh.open(conf)


def test_a_client_without_a_certificate_or_of_another_ca_cannot_connect(hub, keys_dir, tmp_path):
    with pytest.raises(zenoh.ZError):  # the hub requires a client certificate
        _bare(hub.endpoint, root_ca_certificate=str(keys_dir / "ca.crt"))
    other = tmp_path / "other"
    make_keys(other, 1)  # a CA of its own, certificates with the same names
    with pytest.raises(BusError, match="cannot open a Zenoh session"):
        open_session(BusConfig(hub=hub.endpoint, tls=str(other), identity="agent-0"))
    with pytest.raises(zenoh.ZError):  # the right CA file, another CA's client certificate
        _bare(hub.endpoint, root_ca_certificate=str(keys_dir / "ca.crt"), enable_mtls="true",
              connect_certificate=str(other / "agent-0.crt"), connect_private_key=str(other / "agent-0.key"))
    assert hub.client("agent-0") is not None  # while the swarm's own keys connect


# ------------------------------------------------------------------------------- the graph


def test_an_agent_cannot_speak_as_another_agent(hub):
    agent0, liar = hub.client("agent-0"), hub.client("agent-1")
    hub.listen(hub.client("agent-1"), "agent 1", key("agent/0/msg"))  # agent 1 hears agent 0 on the ring
    hub.listen(hub.client("observer"), "observer", key("**"))
    time.sleep(SETTLE)
    liar.put(key("agent/0/msg"), b"forged")
    liar.put(key("agent/0/consensus"), b"forged")
    liar.put(key("learner/trajectories/0"), b"forged")
    agent0.put(key("agent/0/msg"), b"real")
    hub.wait_for("agent 1", (key("agent/0/msg"), b"real"))
    hub.wait_for("observer", (key("agent/0/msg"), b"real"))
    assert hub.heard("agent 1") == [(key("agent/0/msg"), b"real")]
    assert hub.heard("observer") == [(key("agent/0/msg"), b"real")]


def test_an_agent_on_a_directed_ring_hears_only_its_in_neighbour(hub):
    agents = {i: hub.client(f"agent-{i}") for i in (0, 1, 3)}
    agent2 = hub.client("agent-2")
    for what in ("agent/1/msg", "agent/1/consensus", "world/episodes"):  # what agent 2's node subscribes to
        hub.listen(agent2, "agent 2", key(what))
    for j in (0, 3):
        for what in ("msg", "consensus"):
            hub.listen(agent2, "agent 2 (non-neighbours)", key(f"agent/{j}/{what}"))
    hub.listen(agent2, "agent 2 (everything)", key("**"))  # wider than the graph allows
    hub.listen(agent2, "agent 2 (all results)", key("agent/*/result"))
    world = hub.client("world")
    time.sleep(SETTLE)
    for i in (0, 3, 1):  # the in-neighbour last: once its messages are in, the others had their chance
        agents[i].put(key(f"agent/{i}/msg"), f"m{i}".encode())
        agents[i].put(key(f"learner/trajectories/{i}"), f"t{i}".encode())
        agents[i].put(key(f"agent/{i}/result"), f"r{i}".encode())
        agents[i].put(key(f"agent/{i}/consensus"), f"c{i}".encode())
    world.put(key("world/episodes"), b"batch")
    hub.wait_for("agent 2", (key("agent/1/consensus"), b"c1"))
    hub.wait_for("agent 2", (key("world/episodes"), b"batch"))
    allowed = sorted([(key("agent/1/msg"), b"m1"), (key("agent/1/consensus"), b"c1"), (key("world/episodes"), b"batch")])
    assert sorted(hub.heard("agent 2")) == allowed
    assert hub.heard("agent 2 (non-neighbours)") == [] and hub.heard("agent 2 (all results)") == []
    # a wide subscriber of the same session sees what reached the session, which is only what the graph allows
    assert sorted(hub.heard("agent 2 (everything)")) == allowed


def test_the_observer_hears_everything_and_says_nothing(hub):
    observer, world = hub.client("observer"), hub.client("world")
    hub.listen(observer, "observer", key("**"))
    hub.listen(hub.client("agent-0"), "agent 0", key("world/**"))
    hub.listen(world, "world", key("agent/*/result"))
    time.sleep(SETTLE)
    observer.put(key("world/control"), b"stop from the observer")
    observer.put(key("agent/0/result"), b"forged")
    hub.client("agent-0").put(key("agent/0/result"), b"r0")
    world.put(key("world/control"), b"stop")
    hub.wait_for("agent 0", (key("world/control"), b"stop"))
    hub.wait_for("world", (key("agent/0/result"), b"r0"))
    assert hub.heard("agent 0") == [(key("world/control"), b"stop")]
    assert hub.heard("world") == [(key("agent/0/result"), b"r0")]
    assert (key("world/control"), b"stop") in hub.heard("observer") and (key("agent/0/result"), b"r0") in hub.heard("observer")


def test_roles_tokens_and_queries(hub):
    """Own liveliness token only; the observer holds none; agents and the world query the learner,
    the observer may ask the status but not the weights; only the learner serves them."""
    seen: dict[str, set[str]] = {}

    def watch(session, name):
        def on(sample):
            if sample.kind == zenoh.SampleKind.PUT:
                seen.setdefault(name, set()).add(str(sample.key_expr))

        hub.sessions.append(session.liveliness().declare_subscriber(key("alive/**"), on, history=True))

    world, agent0, agent1, observer, learner = (hub.client(n) for n in ("world", "agent-0", "agent-1", "observer", "learner"))
    tokens = [agent1.liveliness().declare_token(key("alive/agent/0")),  # another agent's token: refused
              observer.liveliness().declare_token(key("alive/observer/0")),
              agent1.liveliness().declare_token(key("alive/agent/1")), learner.liveliness().declare_token(key("alive/learner/0"))]
    watch(world, "world")
    watch(observer, "observer")
    for q in ("weights", "status"):
        hub.sessions.append(learner.declare_queryable(key(f"learner/{q}"), lambda query, q=q: query.reply(key(f"learner/{q}"), q.encode())))
    fake = agent1.declare_queryable(key("learner/weights"), lambda query: query.reply(key("learner/weights"), b"fake"))
    time.sleep(SETTLE)
    assert seen.get("world") == {key("alive/agent/1"), key("alive/learner/0")}
    # the observer sees the others' tokens (and, locally, its own token, which the hub never passed on)
    assert seen.get("observer") == {key("alive/agent/1"), key("alive/learner/0"), key("alive/observer/0")}

    def ask(session, what):
        return sorted(r.ok.payload.to_bytes() for r in session.get(key(f"learner/{what}"), timeout=2.0) if r.ok is not None)

    assert ask(agent0, "weights") == [b"weights"]
    assert ask(world, "status") == [b"status"]
    assert ask(observer, "status") == [b"status"]
    assert ask(observer, "weights") == []
    assert ask(world, "weights") == []
    del tokens, fake


# ------------------------------------------------------------------------------- maic keys


def test_maic_keys_writes_a_ca_and_one_private_key_per_process(tmp_path, capsys):
    from deploy.cli import main

    assert main(["keys", str(tmp_path / "k"), "--agents", "3", "--hosts", "127.0.0.1,192.0.2.1"]) == 0
    names = {p.stem for p in (tmp_path / "k").glob("*.crt")}
    assert names == {"ca", "hub", "world", "learner", "supervisor", "observer", "agent-0", "agent-1", "agent-2"}
    for p in (tmp_path / "k").glob("*.key"):
        assert stat.S_IMODE(os.stat(p).st_mode) == 0o600, p
    assert main(["keys", str(tmp_path / "k"), "--agents", "0"]) == 2
    assert "--agents 0: must be at least 1" in capsys.readouterr().err


def test_maic_keys_without_cryptography_says_what_to_install(tmp_path, capsys, monkeypatch):
    from deploy.cli import main

    for name in [m for m in sys.modules if m == "cryptography" or m.startswith("cryptography.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "cryptography", None)  # import cryptography now raises ImportError
    assert main(["keys", str(tmp_path / "k")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'maic[secure]'" in err[0] and not (tmp_path / "k" / "ca.crt").exists()


# ------------------------------------------------------------------------------- whole swarms


@pytest.mark.slow
def test_secure_swarm_eval_predicts_like_the_vectorized_evaluator(swarm, tmp_path, test_set):
    from learner.models import resolve_model

    count, pred, port = 300, tmp_path / "pred.csv", free_port()
    s = swarm("--secure", "--eval", "mnist-f4t7", "--agents", "3", "--graph", "directed-ring", "--test-subset", str(count),
              "--predictions", str(pred), "--watch", "--watch-port", str(port), "--trace-every", "1", "--episodes", "16")
    # 19 traced batches: a traced episode needs every agent's every step, and traces are dropped under congestion
    # (docs/WIRE.md), so a watcher starved of CPU (the suite on 2 cores) may complete none of a few batches
    seen: dict[str, int] = {}
    stop = threading.Event()
    poller = threading.Thread(target=poll_state, args=(port, stop, seen), daemon=True)
    poller.start()
    try:
        assert s.finish() == 0, s.text()
    finally:
        stop.set()
        poller.join()
    s.wait_line(r"secure hub on tls/127\.0\.0\.1:\d+: mutual TLS")
    # the watcher ran as the observer, whom the hub lets receive: it saw the outcomes and the traced episodes
    assert seen.get("outcome", 0) >= 1 and seen.get("episode", 0) >= 1, seen
    ev, *_ = vectorized(resolve_model("mnist-f4t7"), test_set, "directed-ring", 3, count)
    labels, predicted = read_predictions(pred)
    assert labels == test_set.labels[:count].tolist() and predicted == ev.predicted.tolist()


@pytest.mark.slow
def test_secure_swarm_trains(swarm, tmp_path):
    """A secure training swarm, watched; the same swarm checks the learner's learning-rate schedule (independent of
    the transport: support.swarm.check_lr_schedule, which tests/test_swarm.py checks on a plain swarm where
    cryptography is missing)."""
    out, port = tmp_path / "run", free_port()
    s = swarm("--secure", "--train", "--agents", "2", "--graph", "complete", "--train-subset", "256", "--test-subset", "64",
              "--rollouts", "2", *LR_SCHEDULE_FLAGS, "--reward", "ce", "--out", str(out),
              "--watch", "--watch-port", str(port), "--trace-every", "1")
    seen: dict[str, int] = {}
    stop = threading.Event()
    poller = threading.Thread(target=poll_state, args=(port, stop, seen), daemon=True)
    poller.start()
    try:
        assert s.finish(timeout=150) == 0, s.text()
    finally:
        stop.set()
        poller.join()
    # a training run watched by the observer: the learner's status (loss, reward, version) reached the page
    assert seen.get("status", 0) >= 2 and seen.get("outcome", 0) >= 1, seen
    m = s.wait_line(r"replay check: max \|recorded - replayed log p\| = (\S+), max \|recorded - replayed q\| = (\S+) "
                    r"over (\d+) on-policy updates \(of (\d+);")[1]
    # 3 epochs of 4 batches; the random walks' batches after each epoch's first may run a version behind
    assert float(m.group(1)) < 1e-4 and float(m.group(2)) < 1e-4 and 6 <= int(m.group(3)) <= int(m.group(4)) == 12
    rows = [json.loads(line) for line in (out / "swarm_metrics.jsonl").read_text().splitlines()]
    assert [r["stage"] for r in rows][-1] == 2
    keys = s.wait_line(r"mutual TLS with the keys of (\S+),")[1].group(1)
    assert not Path(keys).exists()  # the temporary keys of --secure are gone with the swarm
    check_lr_schedule(out)


@pytest.mark.parametrize("flags, message", [
    (["--tls", "/nonexistent/keys"], "--tls /nonexistent/keys: no such folder; make one with `maic keys DIR --agents N`"),
    (["--tls", "KEYS", "--hub", "tcp/127.0.0.1:7448"], "--hub tcp/127.0.0.1:7448: secure mode (--tls) dials the hub over TLS"),
    (["--secure", "--zenoh-config", "CONF"], "--secure with --zenoh-config"),
])
def test_bad_secure_options_are_one_line_errors(flags, message, keys_dir, tmp_path, capsys, monkeypatch):
    import deploy.swarm
    from deploy.cli import main

    conf = tmp_path / "z.json5"
    conf.write_text("{}")
    flags = [str(keys_dir) if f == "KEYS" else str(conf) if f == "CONF" else f for f in flags]
    monkeypatch.setattr(deploy.swarm, "launch", lambda plan: pytest.fail("the swarm was launched"))
    assert main(["swarm", "--eval", "mnist-f4t7", *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_maic_hub_prints_its_acl(capsys):
    from deploy.cli import main

    assert main(["hub", "--print-acl", "--agents", "3", "--graph", "directed-ring", "--run", "x"]) == 0
    acl = json.loads(capsys.readouterr().out)
    rules = {r["id"]: r for r in acl["rules"]}
    heard = rules["agent-1-data"]["key_exprs"]
    assert "maic/x/agent/0/msg" in heard and not any(k.startswith("maic/x/agent/2/") for k in heard)
    assert acl["default_permission"] == "deny" and {"cert_common_names": ["agent-1"], "id": "agent-1-cert"} in acl["subjects"]


@pytest.mark.slow
def test_maic_hub_serves_the_graph_alone(keys_dir, tmp_path):
    import subprocess

    endpoint = f"tls/127.0.0.1:{free_port()}"
    hub = subprocess.Popen([sys.executable, "-m", "deploy.cli", "hub", "--agents", "4", "--graph", "directed-ring", "--run", RUN,
                            "--tls", str(keys_dir), "--hub", endpoint], stderr=subprocess.PIPE, text=True)
    try:
        assert "secure hub on" in hub.stderr.readline()
        h = Hub(keys_dir, endpoint)  # the probes' helper, against that process's hub
        try:
            h.listen(h.client("agent-1"), "agent 1", key("agent/0/msg"))
            agent0, agent2 = h.client("agent-0"), h.client("agent-2")
            time.sleep(SETTLE)
            agent2.put(key("agent/0/msg"), b"forged")
            agent0.put(key("agent/0/msg"), b"real")
            h.wait_for("agent 1", (key("agent/0/msg"), b"real"))
            assert h.heard("agent 1") == [(key("agent/0/msg"), b"real")]
        finally:
            h.close()
    finally:
        hub.terminate()
        assert hub.wait(10) == 0
