"""Lossy links (issue 9, part 4): bus/faults.py's injector, its options, and swarms under loss."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from bus import faults
from bus.wire import Drops
from support.swarm import read_predictions, vectorized

SHIPPED = Path(__file__).resolve().parents[1] / "models" / "mnist-f4t7.pt"


def test_fault_specs_parse_and_bad_ones_are_refused():
    spec = faults.parse("drop=0.1,dup=0.05,delay=2ms,seed=3")
    assert spec == faults.FaultSpec(drop=0.1, dup=0.05, delay=0.002, seed=3) and spec.active
    assert not faults.parse("").active and faults.parse("seed=4,drop=0") == faults.FaultSpec(seed=4)
    for bad in ("drop=1", "drop=-0.1", "drop=x", "loss=0.1", "drop=0.1,drop=0.2", "delay=2h", "delay=11s", "seed=1.5"):
        with pytest.raises(faults.FaultSpecError):
            faults.parse(bad)


def test_config_refuses_loss_without_a_wait_or_with_plain_ratio_consensus():
    from agents.swarm_config import ConfigError, SwarmConfig

    SwarmConfig(faults="drop=0.1", robust=True, msg_wait=0.02).validate()
    SwarmConfig(faults="drop=0.1", msg_wait=0.02).validate()  # exact consensus (the default) carries every record held
    SwarmConfig(faults="dup=0.1,delay=1ms").validate()  # nothing lost: plain consensus is fine
    for cfg, flag in ((SwarmConfig(faults="drop=0.1", msg_wait=0.02, consensus="ratio"), "--faults"),
                      (SwarmConfig(faults="drop=0.1", robust=True), "--faults"),
                      (SwarmConfig(faults="drop=2"), "--faults"), (SwarmConfig(msg_wait=20.0), "--msg-wait"),
                      (SwarmConfig(msg_substitute="mean"), "--msg-substitute")):
        with pytest.raises(ConfigError, match=flag):
            cfg.validate()


def _deliveries(spec: faults.FaultSpec, order: list[tuple[int, int]]) -> list[tuple[int, int]]:
    inj = faults.Injector(spec, receiver=1)
    got: list[tuple[int, int]] = []
    for sender, step in order:
        inj.deliver("msg", sender, {"batch": 0, "step": step}, lambda m, s=sender: got.append((s, m["step"])), None)
    return got


def test_injected_faults_are_reproducible_whatever_the_arrival_order():
    spec = faults.FaultSpec(drop=0.3, dup=0.2, seed=7)
    order = [(s, t) for t in range(400) for s in (0, 2)]
    a = _deliveries(spec, order)
    b = _deliveries(spec, list(reversed(order)))
    assert sorted(a) == sorted(b)  # the same payloads lost and duplicated
    lost = len(set(order) - set(a)) / len(order)
    dups = (len(a) - len(set(a))) / len(set(a))
    assert 0.25 < lost < 0.35 and 0.15 < dups < 0.25, (lost, dups)
    assert sorted(_deliveries(faults.FaultSpec(drop=0.3, dup=0.2, seed=8), order)) != sorted(a)  # the seed matters
    # a payload sent again gets a fresh draw: of 5 copies of each, (almost) every step gets through once
    again = _deliveries(faults.FaultSpec(drop=0.3, seed=7), [(0, t) for t in range(400) for _ in range(5)])
    assert len({t for _, t in again}) >= 396


def test_a_delayed_payload_that_does_not_fit_is_a_counted_drop():
    drops = Drops("t")
    inj = faults.Injector(faults.FaultSpec(delay=0.005, seed=1), receiver=0)
    got = []

    def handler(msg):
        if msg["step"] % 2:
            raise ValueError("odd")
        got.append(msg["step"])

    wrapped = inj.wrap("msg", 3, handler, drops)
    for t in range(20):
        wrapped({"batch": 0, "step": t})
    import time

    time.sleep(0.2)
    inj.close()
    assert sorted(got) == list(range(0, 20, 2)) and drops.counts == {"msg": 10}


def test_a_lagging_neighbour_is_alive_though_its_old_rounds_and_late_messages_are_dropped():
    """Dead means "sent nothing at all for --step-timeout": a payload refused as an old round or a late
    step message still shows the sender is running (under CPU starvation one agent can lag hundreds of
    rounds; counting only on-time payloads called it dead while it was publishing)."""
    from agents.graph import load_graph
    from agents.node import AgentNode
    from agents.swarm_config import SwarmConfig
    from bus.wire import WireError

    swarm = SwarmConfig(run="lag", hub="tcp/127.0.0.1:7447", robust=True, msg_wait=0.01, faults="drop=0.1").validate()
    node = AgentNode(0, load_graph("complete", 3), swarm)
    node.heard = {1: 0.0, 2: 0.0}  # last heard long ago: both silent by now
    assert node.silent([1, 2]) == [1, 2]
    node.agreement.round_at = (0, 50)
    z = torch.zeros(4, 10, dtype=torch.float64)
    old = {"kind": "consensus", "sender": 1, "batch": 0, "round": 7, "sigma_y": z, "sigma_z": torch.ones(4, 1, dtype=torch.float64),
           "max": z, "min": z, "complete": False, "done": False, "converged": False, "spread": 1.0}
    with pytest.raises(WireError, match="older than round 50"):
        node.agreement.on_payload(old)
    assert node.silent([1, 2]) == [2]
    node._expect, node.consumed = (0, 4), 3
    with pytest.raises(WireError, match="already taken"):
        node._on_msg({"sender": 2, "batch": 0, "step": 2, "message": torch.zeros(4, 12)})
    assert node.silent([1, 2]) == []


def _summary(path: Path) -> dict:
    return json.loads(path.read_text())


@pytest.mark.slow
def test_at_zero_drop_duplicates_and_delays_change_no_prediction(swarm, tmp_path, test_set):
    pred_csv, summary = tmp_path / "pred.csv", tmp_path / "summary.json"
    count = 320
    s = swarm("--eval", str(SHIPPED), "--agents", "4", "--graph", "directed-ring", "--test-subset", str(count),
              "--faults", "drop=0,dup=0.2,delay=2ms,seed=3", "--predictions", str(pred_csv), "--summary", str(summary))
    assert s.finish() == 0, s.text()
    _, predicted = read_predictions(pred_csv)
    ev, *_ = vectorized(SHIPPED, test_set, "directed-ring", 4, count)
    assert predicted == ev.predicted.tolist()
    assert "duplicated 0," not in s.text()  # the injector did duplicate


@pytest.mark.slow
def test_at_ten_percent_drop_every_episode_agrees_and_accuracy_holds(swarm, tmp_path, test_set):
    pred_csv, summary = tmp_path / "pred.csv", tmp_path / "summary.json"
    count = 512
    s = swarm("--eval", str(SHIPPED), "--agents", "4", "--graph", "directed-ring", "--test-subset", str(count),
              "--robust", "--msg-wait", "0.1", "--round-wait", "0.02", "--faults", "drop=0.1,seed=3",
              "--predictions", str(pred_csv), "--summary", str(summary))
    assert s.finish(timeout=180) == 0, s.text()
    fig = _summary(summary)
    assert fig["failed_batches"] == 0 and fig["disagreements"] == 0, fig
    ev, *_ = vectorized(SHIPPED, test_set, "directed-ring", 4, count)
    assert abs(fig["accuracy"] - ev.accuracy) <= 0.02, (fig["accuracy"], ev.accuracy)
    text = s.text()
    assert all(f"[agent {i}] agent {i}: faults drop=0.1" in text and f"agent {i}: lost after --msg-wait" in text for i in range(4))
    assert "dropped 0," not in text  # every agent's links did lose payloads


def consensus_under_loss(graph, q: torch.Tensor, spec: str, msg_wait: float = 0.05, tol: float = 1e-6):
    """Every agent's AgentNode consensus in its own thread over one Zenoh hub, with injected faults.

    msg_wait 0.05 s (was 0.01): with four agents' threads in one process, rounds that advance every 10 ms
    whatever arrived flood the one session, agents drift hundreds of rounds apart and deliveries stall
    (complete graph: 1–5 failures in 8 runs); at 0.05 none in 6 (2026-12-16)."""
    from agents.consensus_all import agree_over_bus
    from agents.swarm_config import SwarmConfig
    from bus.session import free_port

    swarm = SwarmConfig(run="lossy", hub=f"tcp/127.0.0.1:{free_port()}", tol=tol, step_timeout=10, robust=True,
                        msg_wait=msg_wait, faults=spec).validate()
    results, nodes = agree_over_bus(graph, q, swarm, 60)
    return results, [node.injector.counts["dropped"] for node in nodes]


@pytest.mark.parametrize("drop", [0.1, 0.3])
@pytest.mark.parametrize("graph_name", ["directed-ring", "complete"])
def test_robust_consensus_under_loss_ends_with_one_class_within_tol_of_the_mean(drop, graph_name):
    from agents.graph import load_graph

    graph = load_graph(graph_name, 4)
    q = torch.randn(4, 6, 10, generator=torch.Generator().manual_seed(5))
    results, dropped = consensus_under_loss(graph, q, f"drop={drop},seed=11")
    assert all(not isinstance(r, Exception) for r in results.values()), results
    mean = q.double().mean(0)
    for i, r in results.items():
        assert r.converged and (r.value - mean).abs().max() < 1e-6, (i, r.rounds, (r.value - mean).abs().max())
        assert torch.equal(r.classes, results[0].classes)
    assert torch.equal(results[0].classes, mean.argmax(-1)) and sum(dropped) > 0
