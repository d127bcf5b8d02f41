"""maic watch without a browser: the state the page is fed (deploy/watch/state.py) and the
receive-only session (deploy/watch/observer.py)."""
from __future__ import annotations

import threading
import time

import torch

from bus import keys, wire
from bus.session import BusConfig, close_session, free_port, open_session
from deploy.watch.observer import Observer
from deploy.watch.state import WatchState, digest

RUN = "ws"


def trace(agent: int, batch: int, step: int, T: int = 3, ins=(1,)) -> dict:
    k = 2
    return {"sender": agent, "batch": batch, "step": step, "horizon": T, "window": 4, "rows": torch.arange(k),
            "image": torch.arange(k), "image_ids": torch.tensor([40, 41]),
            "pose": torch.tensor([[step, agent], [step + 1, agent]]), "action": torch.tensor([1, 2] if step < T - 1 else [-1, -1]),
            "scores": torch.zeros(k, 3), "ins": torch.tensor(ins),
            "pixels": torch.zeros(k if step == 0 else 0, 1, 12, 12, dtype=torch.uint8)}


def rounds(agent: int, batch: int, values: list[float]) -> dict:
    """Agent `agent`'s `rounds` payload: its ratio estimate of the 2 traced rows, `values[k]` in round k."""
    return {"sender": agent, "batch": batch, "rows": torch.arange(2),
            "ratio": torch.tensor(values, dtype=torch.float32)[:, None, None].expand(len(values), 2, 3).contiguous()}


def run_batch(state: WatchState, b: int, labels=(2, 0), predicted=(2, 1)) -> None:
    for t in range(3):
        for i in (0, 1):
            state.apply("trace", digest("trace", trace(i, b, t, ins=(1 - i,))))
    state.apply("rounds", digest("rounds", rounds(0, b, [1.0, 2.0])))
    state.apply("rounds", digest("rounds", rounds(1, b, [3.0, 2.0])))
    for i in (0, 1):
        state.apply("result", {"agent": i, "batch": b, "classes": list(predicted), "error": "", "rounds": 2})
    state.apply("outcome", {"batch": b, "ok": True, "labels": list(labels), "predicted": list(predicted)})


def test_a_batch_becomes_one_episode_event_with_the_traced_values():
    now = [100.0]
    state = WatchState(RUN, every=2.0, clock=lambda: now[0])
    run_batch(state, 0)
    events = state.flush()
    kinds = [e["type"] for e in events]
    assert kinds.count("graph") == 2 and kinds.count("episode") == 1 and kinds.count("msgs") == 1
    assert next(e for e in events if e["type"] == "msgs")["counts"] == {"0": 2, "1": 2}  # steps that sent, per agent
    ep = next(e for e in events if e["type"] == "episode")
    assert ep["agents"]["1"]["poses"] == [[[t, 1] for t in range(3)], [[t + 1, 1] for t in range(3)]]
    assert ep["agents"]["0"]["actions"][0] == [1, 1, -1] and ep["agents"]["0"]["classes"] == [2, 1]
    assert ep["labels"] == [2, 0] and ep["image_ids"] == [40, 41]
    assert ep["consensus"] == [[0, 2.0], [1, 0.0]]  # max − min over agents, per round
    assert state.graph()["edges"] == [[0, 1], [1, 0]]
    out = next(e for e in events if e["type"] == "outcome")
    assert out["accuracy"] == 0.5 and out["episodes"] == 2
    run_batch(state, 1)  # within `every`: counted, not shown
    assert "episode" not in [e["type"] for e in state.flush()]
    now[0] += 2.5
    run_batch(state, 2)
    assert [e["batch"] for e in state.flush() if e["type"] == "episode"] == [2]


def test_an_outcome_that_overtakes_the_last_traces_is_shown_once_they_come():
    """Traces travel DROP and batched: the outcome (and the results) can arrive first, e.g. when exact
    consensus ends in one round; the batch waits for them instead of being passed over."""
    state = WatchState(RUN, every=0.0)
    for t in range(3):
        state.apply("trace", digest("trace", trace(0, 5, t)))
    state.apply("trace", digest("trace", trace(1, 5, 0)))
    state.apply("outcome", {"batch": 5, "ok": True, "labels": [2, 0], "predicted": [2, 1]})
    assert "episode" not in [e["type"] for e in state.flush()]  # agent 1's steps 1 and 2 are still on their way
    for t in (1, 2):
        state.apply("trace", digest("trace", trace(1, 5, t)))
    assert [e["batch"] for e in state.flush() if e["type"] == "episode"] == [5]
    assert "episode" not in [e["type"] for e in state.flush()]  # shown once


def test_a_restarted_world_starts_the_figures_again_and_deaths_are_counted():
    state = WatchState(RUN, every=0.0)
    state.on_alive("world", 0, True)
    state.on_alive("agent", 1, True)
    run_batch(state, 0)
    run_batch(state, 1, predicted=(2, 0))
    assert state.correct == 3 and state.episodes == 4
    state.on_alive("world", 0, False)
    state.on_alive("agent", 1, False)
    state.on_alive("world", 0, True)
    assert state.restarts == 1 and state.episodes == 0
    run_batch(state, 0)
    assert state.restarts == 1 and state.episodes == 2
    run_batch(state, 0)  # batch ids going back without a token change (a world on another host)
    assert state.restarts == 2
    assert state.alive["agent 1"]["deaths"] == 1 and state.alive["world 0"]["alive"] is True


def test_the_observer_only_receives():
    hub = f"tcp/127.0.0.1:{free_port()}"
    probe = open_session(BusConfig(hub=hub, serve_hub=True))
    heard, got = [], threading.Event()
    everything = probe.declare_subscriber(f"maic/{RUN}/**", lambda s: heard.append(str(s.key_expr)))
    tokens = probe.liveliness().declare_subscriber(keys.alive_all(RUN), lambda s: heard.append(str(s.key_expr)), history=True)
    delivered = []
    obs = Observer(RUN, BusConfig(hub=hub), lambda what, args: (delivered.append((what, args)), got.set()))
    try:
        obs.open()
        pub = probe.declare_publisher(keys.agent_trace(RUN, 1))
        payload = {k: v for k, v in trace(1, 5, 0).items() if k != "sender"}
        deadline = time.monotonic() + 20
        while not got.is_set() and time.monotonic() < deadline:
            pub.put(wire.encode("trace", RUN, 1, **payload))
            got.wait(0.2)
        pub.put(b"not msgpack")
        time.sleep(0.5)
        assert delivered and delivered[0][0] == "payload" and delivered[0][1][0] == "trace"
        assert delivered[0][1][1]["pose"] == [[0, 1], [1, 1]]
        assert obs.drops.counts.get("trace") == 1  # the garbage: dropped and counted
        replies = list(probe.liveliness().get(keys.alive_all(RUN), timeout=1.0))
        assert [r for r in replies if r.ok is not None] == []  # no liveliness token
        assert [k for k in heard if k != keys.agent_trace(RUN, 1)] == []  # nothing published, no token
    finally:
        obs.close()
        everything.undeclare()
        tokens.undeclare()
        close_session(probe)
