"""Hostile input never costs a batch (issue 9, part 1).

A plain Zenoh client records the genuine payloads of a running 5-agent evaluation on an irregular
digraph (subscribing to maic/<run>/**) and keeps sending them back, verbatim and broken
(truncated, wrong types, wrong sender, NaNs, tensors whose shapes disagree with each other, with
a *newer* batch id so that only a whole-payload check can stop them), on every key it has seen.
The evaluation must lose no batch, predict exactly what `maic eval` predicts, and every agent must
count every hostile `episodes` payload it received as dropped.
"""
from __future__ import annotations

import json
import re
import struct
import threading
import time
from collections import defaultdict
from pathlib import Path

import msgpack
import pytest

from support.swarm import read_predictions, vectorized

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "models" / "mnist-f4t7.pt"
EDGES = [[0, 1], [1, 2], [2, 0], [2, 3], [3, 4], [4, 0], [1, 4], [3, 1]]  # strongly connected, in-degrees 1..2


def _cut(t: dict, rows: int) -> dict:
    """A tensor map with its first dimension cut to `rows` (bytes cut to match: it still decodes)."""
    shape = list(t["shape"])
    per = len(t["data"]) // max(1, shape[0]) if shape and shape[0] else 0
    shape[0] = rows
    return {**t, "shape": shape, "data": t["data"][: rows * per]}


def _nan(t: dict) -> dict:
    size = {"float32": 4, "float64": 8}[t["dtype"]]
    code = "<f" if size == 4 else "<d"
    return {**t, "data": struct.pack(code, float("nan")) * (len(t["data"]) // size)}


def variants(raw: bytes, newest_batch: int):
    """Broken variants of one genuine payload; the whole-payload ones carry a batch id above the running one."""
    yield raw  # a replay: an old batch, step, round or version
    yield raw[: max(1, len(raw) // 2)]  # truncated
    body = msgpack.unpackb(raw, raw=False)
    yield msgpack.packb({**body, "sender": body["sender"] + 1}, use_bin_type=True)  # wrong sender
    if "batch" in body:
        yield msgpack.packb({**body, "batch": "7"}, use_bin_type=True)  # wrong type
    future = {"batch": newest_batch + 1} if "batch" in body else {}
    floats = [k for k, v in body.items() if isinstance(v, dict) and v.get("dtype") in ("float32", "float64") and v["shape"]]
    for k in floats[:2]:
        yield msgpack.packb({**body, **future, k: _nan(body[k])}, use_bin_type=True)  # NaNs
    if body["kind"] == "episodes":  # the issue's case: poses0 (48, ...) / image_ids (50,) with 50 images
        B = body["images"]["shape"][0]
        yield msgpack.packb({**body, **future, "poses0": _cut(body["poses0"], B - 2)}, use_bin_type=True)
        yield msgpack.packb({**body, **future, "image_ids": _cut(body["image_ids"], B - 1)}, use_bin_type=True)
        yield msgpack.packb({**body, **future, "window": 29}, use_bin_type=True)
    if body["kind"] in ("msg", "consensus"):
        k = "message" if body["kind"] == "msg" else "max"
        yield msgpack.packb({**body, k: _cut(body[k], max(0, body[k]["shape"][0] - 3))}, use_bin_type=True)
    if body["kind"] == "result":
        yield msgpack.packb({**body, "classes": _cut(body["classes"], 1)}, use_bin_type=True)


def drop_counts(text: str, who: str) -> dict[str, int]:
    m = re.findall(rf"\[{who}\] {who}: dropped (.*)", text)
    return {k: int(v) for k, v in re.findall(r"([\w-]+): (\d+)", m[-1])} if m else {}


@pytest.mark.slow
def test_hostile_replays_and_broken_payloads_cost_no_batch(swarm, tmp_path, test_set):
    import zenoh

    from agents.graph import load_graph
    from bus.session import BusConfig, close_session, open_session

    graph = tmp_path / "irregular5.json"
    graph.write_text(json.dumps({"nodes": 5, "edges": EDGES}))
    count, n, run = 960, 5, "hostile"
    pred_csv, summary = tmp_path / "pred.csv", tmp_path / "summary.json"
    s = swarm("--eval", str(SHIPPED), "--agents", str(n), "--graph", str(graph), "--test-subset", str(count),
              "--predictions", str(pred_csv), "--summary", str(summary), "--run", run)
    hub = s.wait_line(r"hub (tcp/\S+)")[1].group(1)
    session = open_session(BusConfig(hub=hub))
    seen: dict[str, list[bytes]] = defaultdict(list)
    newest = {"batch": -1, "outcomes": 0}
    lock = threading.Lock()

    def record(sample) -> None:
        if sample.attachment is not None:  # our own
            return
        key, raw = str(sample.key_expr), sample.payload.to_bytes()
        keep = 1 if key.endswith(("/episodes", "/weights")) else 4  # (episodes carry 200 KB of pixels)
        with lock:
            if len(seen[key]) < keep:  # the first payloads of every key: old by the time they come back
                seen[key].append(raw)
            if key.endswith("/world/episodes"):
                newest["batch"] = max(newest["batch"], msgpack.unpackb(raw, raw=False)["batch"])
            if key.endswith("/world/outcome"):
                newest["outcomes"] += 1

    sub = session.declare_subscriber(f"maic/{run}/**", record)
    sent: dict[str, int] = defaultdict(int)
    stop = threading.Event()

    def attack() -> None:
        pubs: dict[str, object] = {}
        while not stop.is_set():
            with lock:
                todo = [(k, list(v)) for k, v in seen.items()]
                b = newest["batch"]
            for key, raws in todo:
                if key.endswith("/world/control"):
                    continue  # a replayed `stop` ends any run: secure mode's ACL is the answer (docs/SWARM.md)
                pub = pubs.setdefault(key, session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK))
                for raw in raws:
                    for p in variants(raw, b):
                        pub.put(p, attachment=b"hostile")
                        name = key.rsplit("/", 2)[-2] + "/" + key.rsplit("/", 1)[-1] if "/agent/" in key else key
                        sent[name + ("/verbatim" if p is raw else "")] += 1
            time.sleep(0.1)

    s.wait_line(r"\[agent 0\] agent 0 of 5 up")
    th = threading.Thread(target=attack, daemon=True)
    th.start()
    try:
        deadline = time.monotonic() + 120
        while newest["outcomes"] < 11 and time.monotonic() < deadline and s.proc.poll() is None:
            time.sleep(0.05)
        stop.set()  # stop early, so that every hostile payload has arrived before the agents count their drops
        th.join(5)
        rc = s.finish(timeout=120)
    finally:
        stop.set()
        sub.undeclare()
        close_session(session)
    assert rc == 0, s.text()
    assert newest["outcomes"] >= 11 and sum(sent.values()) > 1000, (newest, sum(sent.values()))
    fig = json.loads(summary.read_text())
    assert fig["failed_batches"] == 0 and fig["disagreements"] == 0, fig
    _, predicted = read_predictions(pred_csv)
    ev, *_ = vectorized(SHIPPED, test_set, str(graph), n, count)
    assert predicted == ev.predicted.tolist()
    text = s.text()
    assert "Traceback" not in text
    episodes = sent[f"maic/{run}/world/episodes"] + sent[f"maic/{run}/world/episodes/verbatim"]
    g = load_graph(str(graph), n)
    for i in range(n):
        drops = drop_counts(text, f"agent {i}")
        assert drops.get("episodes") == episodes, (i, drops, episodes)  # every one, none twice, none silently
        msgs = sum(sent[f"{j}/msg"] + sent[f"{j}/msg/verbatim"] for j in g.in_neighbours(i))
        assert drops.get("msg", 0) >= msgs, (i, drops, dict(sent))
        # every broken consensus payload is dropped; a verbatim replay of exact consensus's records is dropped
        # once its batch has ended here, but changes nothing (records are idempotent, docs/WIRE.md) if it lands
        # in the batch being run or the one just averaged, so verbatim replays are not all counted
        broken = sum(sent[f"{j}/consensus"] for j in g.in_neighbours(i))
        assert drops.get("consensus", 0) >= broken > 0, (i, drops, broken)
    assert drop_counts(text, "world").get("result", 0) > 0


def test_the_issues_episodes_payload_is_refused_on_arrival():
    """poses0 (48, 1, 5, 2) / image_ids (50,) with 50 images: a WireError (a counted drop) before it is stored."""
    import torch

    from agents.config import ModelConfig
    from agents.payloads import check_episodes
    from bus.wire import WireError

    def ep(**over):
        base = {"images": torch.zeros(50, 1, 28, 28), "poses0": torch.zeros(50, 1, 5, 2, dtype=torch.long),
                "image_ids": torch.arange(50), "window": 4, "stride": 4, "horizon": 7, "tol": 1e-6, "max_rounds": 100,
                "version": 3, "slot": 0}
        return {**base, **over}

    check_episodes(ep(), 5, ModelConfig(window=4))
    for bad, n in ((ep(poses0=torch.zeros(48, 1, 5, 2, dtype=torch.long)), 5), (ep(image_ids=torch.arange(49)), 5),
                   (ep(), 4), (ep(window=5), 5), (ep(horizon=0), 5), (ep(poses0=torch.full((50, 1, 5, 2), 25)), 5),
                   (ep(images=torch.full((50, 1, 28, 28), float("nan"))), 5), (ep(max_rounds=0), 5)):
        with pytest.raises(WireError):
            check_episodes(bad, n, ModelConfig(window=4))


def _traj(sender: int, batch: int, G: int, T: int, poses0, policy: str = "sample") -> dict:
    import torch

    poses = poses0[:, :, sender].reshape(G, 2)[None].repeat(T, 1, 1)
    return {"sender": sender, "batch": batch, "version": 0, "policy": policy, "poses": poses,
            "actions": torch.zeros(T - 1, G, dtype=torch.long), "log_prob": torch.zeros(G), "q": torch.zeros(G, 10)}


def test_the_learner_drops_replays_of_applied_batches_and_takes_the_trajectory_that_fits():
    import torch

    from agents.graph import load_graph
    from agents.net import AgentNet
    from agents.swarm_config import SwarmConfig
    from bus.wire import WireError
    from learner.config import TrainConfig
    from learner.server import LearnerNode

    cfg = TrainConfig(agents=2)
    net = AgentNet(cfg.model_config(1, 28, 28, 10))
    node = LearnerNode(cfg, SwarmConfig(), load_graph("complete", 2), net, out="")
    B, R, T = 3, 2, cfg.horizon
    poses0 = torch.zeros(B, R, 2, 2, dtype=torch.long)
    ep = {"batch": 4, "slot": 0, "epoch_end": False, "mode": "train", "images": torch.zeros(B, 1, 28, 28), "poses0": poses0, "image_ids": torch.arange(B),
          "window": cfg.window, "stride": 0, "horizon": T, "tol": 1e-6, "max_rounds": 10, "version": 0, "policy": "sample"}
    node._on_episodes(ep)
    with pytest.raises(WireError, match="again"):
        node._on_episodes(ep)  # only the first payload of a batch
    bad = _traj(0, 4, B * R, T, poses0)
    bad["q"] = torch.zeros(B * R, 9)
    for part in (bad, _traj(0, 4, B * R, T, poses0), _traj(1, 4, B * R, T, poses0, policy="greedy")):
        node._on_trajectory(part)
    items = {k: node.box.get(k) for k in node.box.keys()}
    assert node._pick(items, 4, 0) and tuple(items[("took", 4, 0)]["q"].shape) == (B * R, 10)  # the one that fits
    assert ("traj", 4, 0) not in items  # the candidates are gone, the one taken is kept apart
    assert not node._pick(items, 4, 1) and node.drops.counts["trajectory"] == 2  # a wrong q, a wrong policy
    node.box.put(("took", 4, 0), items[("took", 4, 0)])
    with pytest.raises(WireError, match="after one was taken"):  # a late copy of a trajectory already taken
        node._on_trajectory(_traj(0, 4, B * R, T, poses0))
    node._floor = 4  # batch 4 applied: its replays are dropped, whatever they carry
    for handler, msg in ((node._on_episodes, {**ep, "batch": 3}), (node._on_trajectory, _traj(1, 4, B * R, T, poses0)),
                         (node._on_outcome, {"batch": 2, "ok": True})):
        with pytest.raises(WireError, match="already applied"):
            handler(msg)


def test_the_world_keeps_the_newest_status_and_only_results_of_the_running_batch():
    import torch

    from agents.config import WorldConfig
    from agents.swarm_config import SwarmConfig
    from bus.wire import WireError
    from learner.world_node import WorldNode

    world = WorldNode(2, 10, WorldConfig(), SwarmConfig())
    world._on_status({"version": 5, "batch": 9})
    with pytest.raises(WireError, match="older"):
        world._on_status({"version": 4, "batch": 12})  # a replay from before the last update
    world._on_status({"version": 9, "batch": 3})  # a restarted learner: versions rise, its batch may go back
    assert world.box.get(("status",))["version"] == 9
    world._running = (7, 4)
    ok = {"sender": 1, "batch": 7, "error": "", "classes": torch.tensor([1, 2, 3, 4])}
    for msg, why in (({**ok, "batch": 6}, "running"), ({**ok, "classes": torch.tensor([1, 2])}, "shape"),
                     ({**ok, "classes": torch.tensor([1, 2, 3, 10])}, "shape"), ({**ok, "sender": 2}, "2-agent")):
        with pytest.raises(WireError, match=why):
            world._on_result(msg)
    world._on_result(ok)
    with pytest.raises(WireError, match="second"):
        world._on_result({**ok, "classes": torch.tensor([0, 0, 0, 0])})
    assert torch.equal(world.box.get(("result", 7, 1))["classes"], ok["classes"])
