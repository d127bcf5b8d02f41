"""The distributed swarm (agents/node.py, learner/world_node.py, learner/server.py, deploy/swarm.py).

Equivalence with the vectorized evaluator, replay == the vectorized trainer's gradient, training
raises accuracy, consensus over the bus, and faults: SIGKILL of an agent (with and without a
restart), garbage on every key, a learner restart. Each swarm is real: one OS process per agent,
the world and the learner, talking over Zenoh on loopback.
"""
from __future__ import annotations

import importlib.util
import json
import os
import random
import re
import signal
import threading
import time
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agents.graph import GraphError, Graph, load_graph
from support.swarm import LR_SCHEDULE_FLAGS, Swarm, alive, check_lr_schedule, read_predictions, vectorized

TEST_IMAGES = 1000


# -------------------------------------------------------------------------------- equivalence


@pytest.mark.slow
@pytest.mark.parametrize("graph", ["complete"])  # directed-ring: test_garbage_on_every_key_... checks the same on its swarm
def test_swarm_eval_predicts_like_the_vectorized_evaluator(graph, checkpoint, test_set, swarm, tmp_path):
    pred_csv, summary = tmp_path / "pred.csv", tmp_path / "summary.json"
    s = swarm("--eval", str(checkpoint), "--agents", "3", "--graph", graph, "--test-subset", str(TEST_IMAGES),
              "--predictions", str(pred_csv), "--summary", str(summary))
    assert s.finish() == 0, s.text()
    labels, predicted = read_predictions(pred_csv)
    ev, *_ = vectorized(checkpoint, test_set, graph, 3, TEST_IMAGES)
    assert labels == test_set.labels[:TEST_IMAGES].tolist()
    disagree = [i for i, (p, q) in enumerate(zip(predicted, ev.predicted.tolist())) if p != q]
    assert not disagree, f"{len(disagree)} of {TEST_IMAGES} images differ: {disagree[:20]}"
    fig = json.loads(summary.read_text())
    assert fig["failed_batches"] == 0 and fig["disagreements"] == 0 and fig["episodes"] == TEST_IMAGES
    assert abs(fig["accuracy"] - ev.accuracy) < 1e-9


# -------------------------------------------------------------------------------- the replay


@pytest.mark.parametrize("policy", ["sample", "uniform"])
def test_replayed_update_equals_the_vectorized_trainers(policy):
    """Trajectories as the agents send them (split per agent, through the wire codec) replay to the
    vectorized trainer's gradient for the same episodes."""
    from agents.config import ModelConfig, WorldConfig
    from agents.net import AgentNet
    from bus import wire
    from learner import replay
    from learner.config import TrainConfig
    from learner.loss import generalized_pg_loss, reward
    from learner.rollout import rollout
    from learner.train import make_optimizer

    torch.manual_seed(0)
    B, R, N = 6, 3, 3
    cfg = TrainConfig(agents=N, rollouts=R)
    wcfg = WorldConfig(window=4, horizon=5, layout="inner-random")
    net = AgentNet(ModelConfig(window=4, hidden=32, message=8))
    make_optimizer(net, 2 if policy == "sample" else 1, cfg)  # the stage's requires_grad flags, as the trainer sets them
    graph = load_graph("directed-ring", N)
    mix = graph.mix_matrix()
    gen = torch.Generator().manual_seed(3)
    images, labels = torch.rand(B, 1, 28, 28, generator=gen), torch.randint(0, 10, (B,), generator=gen)
    from agents import world

    p0 = world.initial_poses(wcfg.layout, B * R, N, 28, 28, 4, gen).view(B, R, N, 2)

    out = rollout(net, images, p0, mix, wcfg, policy, generator=gen)
    loss = generalized_pg_loss(out.log_prob, reward(out.q_bar, labels, "l2"))
    params = [p for p in net.parameters() if p.requires_grad]
    want = torch.autograd.grad(loss, params)

    G = B * R
    parts = []
    for i in range(N):  # what agent i publishes: its rows of poses, actions, log p and q
        lp = torch.zeros(G) if policy == "uniform" else _per_agent(net, images, p0, mix, wcfg, out.actions)[:, :, i].reshape(G)
        raw = wire.encode("trajectory", "t", i, batch=0, version=5, policy=policy,
                          poses=out.poses[:, :, :, i].reshape(-1, G, 2), actions=out.actions[:, :, :, i].reshape(-1, G),
                          log_prob=lp.detach(), q=out.q[:, :, i].reshape(G, -1).detach())
        parts.append(wire.decode("trajectory", raw, run="t", sender=i))
    traj = replay.join(0, torch.arange(B), images, labels, p0, parts, [p["version"] for p in parts], policy)
    rep = replay.replay(net, traj, mix, wcfg, "l2")
    got = torch.autograd.grad(rep.loss, params)
    assert abs(rep.loss.item() - loss.item()) < 1e-6
    worst = max((a - b).abs().max().item() for a, b in zip(want, got))
    assert worst < 1e-5, worst
    gaps = replay.gaps(traj, rep)
    assert gaps["pose_mismatches"] == 0 and gaps["logprob_gap"] < 1e-5 and gaps["q_gap"] < 1e-5


def _per_agent(net, images, p0, mix, wcfg, actions):
    """Each agent's own Σ_t log π(a_t) (B, R, N): the rollout loop, keeping the agents apart."""
    from agents import step as agent_step
    from agents import world

    B, R, N, _ = p0.shape
    T, f = wcfg.horizon, wcfg.window
    _, _, H, W = images.shape
    G, rows = B * R, B * R * N
    idx = torch.arange(B).repeat_interleave(R * N)
    pose = p0.reshape(rows, 2)
    state = agent_step.initial_state(rows, net.cfg.hidden)
    inbox = agent_step.zero_inbox(G, N, net.cfg.message)
    lp = torch.zeros(rows)
    with torch.no_grad():
        for t in range(T):
            obs = world.observe(images, idx, pose, f)
            out = agent_step.step(net, state, agent_step.perceive(net, obs, world.normalise_pose(pose, H, W, f)), inbox, mix)
            state, inbox = out.state, out.message.view(G, N, -1)
            if t == T - 1:
                break
            a = actions[t].reshape(rows)
            lp = lp + torch.log_softmax(out.logits, 1).gather(1, a[:, None]).squeeze(1)
            pose = world.move(pose, a, wcfg.move, H, W, f)
    return lp.view(B, R, N)


# -------------------------------------------------------------------------------- training


@pytest.mark.slow
def test_training_through_the_swarm_is_the_vectorized_trainers_bit_for_bit(swarm, tmp_path, test_set):
    """Two short stages at f=8 through `maic swarm --train` and `maic train`: the same weights, Adam state and
    metrics (the agents draw the trainer's moves, agents/draws.py, and the learner replays them on the trainer's
    path), and test accuracy rises (from about 10% to 30.6% at seed 0; 34-43% over seeds 0-7 without the shifts). The
    images are shifted (--augment-shift 1): the world serves its agents the trainer's shifted pixels, which the
    learner replays.

    Stage 1's bits are the trainer's on any machine (its moves are integers drawn from the seeds). A sampled
    move of stage 2 compares a uniform with π's CDF, which an agent's own forward pass rounds in the last bit
    unlike the batched one: a uniform falling in between parts the runs from there on (the README's quick recipe
    ran 2.9 million sampled moves alike, then parted: docs/SWARM.md). This recipe's 98,304 moves do not part on
    the machine measured; where they do, the test still asks for the stage-1 bits and the final accuracy within
    2 points."""
    from deploy.cli import main as maic

    out, mine = tmp_path / "run", tmp_path / "train"
    recipe = ["--agents", "2", "--graph", "complete", "--window", "8", "--train-subset", "4096", "--test-subset", "500",
              "--epochs-walk", "1", "--epochs-policy", "1", "--rollouts", "2", "--lr", "0.003", "--lr-policy", "0.003",
              "--reward", "ce", "--augment-shift", "1", "--threads", "1"]
    s = swarm("--train", *recipe, "--out", str(out))
    threads = torch.get_num_threads()
    try:  # the trainer in this process while the swarm runs
        assert maic(["train", *recipe, "--out", str(mine), "--no-progress"]) == 0
    finally:
        torch.set_num_threads(threads)
    assert s.finish(timeout=150) == 0, s.text()

    def same(name: str) -> bool:
        a, b = (torch.load(d / name, weights_only=False) for d in (out, mine))
        assert a["model"].keys() == b["model"].keys() and a["optimizer"]["state"].keys() == b["optimizer"]["state"].keys()
        return (all(torch.equal(a["model"][k], b["model"][k]) for k in b["model"])
                and all(torch.equal(a["optimizer"]["state"][p][k], b["optimizer"]["state"][p][k])
                        for p in b["optimizer"]["state"] for k in b["optimizer"]["state"][p]))

    rows = [json.loads(line) for line in (out / "swarm_metrics.jsonl").read_text().splitlines()]
    trained = [json.loads(line) for line in (mine / "metrics.jsonl").read_text().splitlines()]
    assert same("epoch001.pt"), "stage 1 (random walks) differs from the trainer's"
    assert (rows[1]["train_accuracy"], rows[1]["test_greedy"]) == (trained[0]["train_accuracy"], trained[0]["test_greedy"])
    before, after = rows[0]["test_greedy"], rows[-1]["test_greedy"]
    assert after > before + 0.1, (before, after)
    if same("last.pt"):
        assert [r["train_accuracy"] for r in rows[1:]] == [r["train_accuracy"] for r in trained]
        assert [r["test_greedy"] for r in rows[1:]] == [r["test_greedy"] for r in trained]
    else:  # a sampled move's near-tie (docstring)
        assert abs(after - trained[-1]["test_greedy"]) < 0.02, (after, trained[-1]["test_greedy"])
    # the learner replayed what the agents did (float noise where they ran its version): every sampled batch
    # on-policy, random walks a version behind or not (learner/world_train.py overlaps them)
    m = s.wait_line(r"replay check: max \|recorded - replayed log p\| = (\S+), max \|recorded - replayed q\| = (\S+) "
                    r"over (\d+) on-policy updates \(of (\d+);.* (\d+) sampled batch\(es\) ran here while their agents ran "
                    r"them, (\d+) of them with every move")[1]
    assert float(m.group(1)) < 1e-4 and float(m.group(2)) < 1e-4
    assert 4096 // 64 < int(m.group(3)) < int(m.group(4)) == 2 * 4096 // 64  # (<: stage 1 overlapped)
    # the learner ran stage 2's batches while their agents did (learner/ahead.py; each epoch's first waits for the
    # stage's switch), and took those runs, the agents' moves agreeing
    assert 4096 // 64 - 2 <= int(m.group(5)) <= 4096 // 64 and int(m.group(6)) >= int(m.group(5)) - 2
    # the swarm-trained checkpoint is a core checkpoint: the vectorized evaluator agrees with the swarm's test accuracy
    from learner.checkpoint import load_model

    net, data = load_model(out / "last.pt")
    assert data["weights_version"] == 2 * 4096 // 64 and data["stage"] == 2
    ev, *_ = vectorized(out / "last.pt", test_set, "complete", 2, 500)
    assert abs(ev.accuracy - after) < 1e-9


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("cryptography") is not None,
                    reason="checked on tests/test_secure.py::test_secure_swarm_trains's swarm (one swarm fewer)")
def test_the_swarms_learner_follows_the_trainers_learning_rate_schedule(swarm, tmp_path):
    """--lr-schedule cosine: the learner sets each epoch's rate as the vectorized trainer does, and --policy-trains
    all reaches it (support.swarm.check_lr_schedule). Where cryptography is installed the secure training swarm
    of tests/test_secure.py checks this too, and this swarm is not started."""
    out = tmp_path / "run"
    s = swarm("--train", "--agents", "2", "--graph", "complete", "--train-subset", "256", "--test-subset", "100",
              "--rollouts", "2", *LR_SCHEDULE_FLAGS, "--reward", "ce", "--out", str(out))
    assert s.finish(timeout=150) == 0, s.text()
    check_lr_schedule(out)


# -------------------------------------------------------------------------------- consensus


@st.composite
def strong_digraphs(draw) -> Graph:
    n = draw(st.integers(2, 6))
    order = draw(st.permutations(list(range(n))))
    edges = {(order[k], order[(k + 1) % n]) for k in range(n)}  # a Hamiltonian cycle: strongly connected
    extra = draw(st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), max_size=2 * n))
    edges |= {(a, b) for a, b in extra if a != b}
    return Graph(n, tuple(sorted(edges)), "hypothesis")


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(st.data())
def test_consensus_over_the_bus_reaches_the_exact_average(data):
    """Agent nodes on random strongly connected digraphs, each in its own thread, over one Zenoh hub."""
    from agents.consensus_all import agree_over_bus, ratio_consensus
    from agents.swarm_config import SwarmConfig
    from bus.session import free_port

    graph = data.draw(strong_digraphs())
    seed = data.draw(st.integers(0, 1000))
    q = torch.randn(graph.n, 5, 10, generator=torch.Generator().manual_seed(seed))
    swarm = SwarmConfig(run=f"c{seed}", hub=f"tcp/127.0.0.1:{free_port()}", tol=1e-6, step_timeout=10)
    results, nodes = agree_over_bus(graph, q, swarm, 30)
    assert all(not isinstance(r, Exception) for r in results.values()), results
    mean = q.double().mean(0)
    want = ratio_consensus(q.double(), graph, tol=1e-6, window=nodes[0].window)
    for i, r in results.items():
        assert r.converged and r.rounds == want.rounds
        assert (r.value - mean).abs().max() < 1e-6
        assert torch.equal(r.classes, results[0].classes)  # every agent ends with the same class
    assert torch.equal(results[0].classes, mean.argmax(-1))


def test_graphs_that_are_not_strongly_connected_are_refused(tmp_path, capsys):
    path = tmp_path / "chain.json"
    path.write_text(json.dumps({"nodes": 4, "edges": [[0, 1], [1, 0], [1, 2], [2, 3], [3, 2]]}))  # {2, 3} never reach {0, 1}
    with pytest.raises(GraphError, match="not strongly connected"):
        load_graph(str(path), 4)
    from deploy.cli import main

    assert main(["swarm", "--train", "--agents", "4", "--graph", str(path)]) == 2  # refused before anything starts
    err = capsys.readouterr().err
    assert "not strongly connected" in err and "started" not in err


def test_range_training_is_refused_by_the_swarm(capsys):
    from deploy.cli import main

    assert main(["swarm", "--train", "--agents", "3", "--agents-min", "1"]) == 2  # refused before anything starts
    err = capsys.readouterr().err
    assert "maic: error: --horizon-min/--agents-min" in err and "maic train" in err and "started" not in err


def test_the_swarm_plan_round_trips_and_other_files_are_refused(tmp_path):
    """deploy/plan.py: what the supervisor writes, every child reads back field for field; anything else is a ValueError."""
    from agents.swarm_config import SwarmConfig
    from deploy.plan import SwarmPlan
    from learner.config import TrainConfig

    plan = SwarmPlan("eval", TrainConfig(agents=3, window=8), SwarmConfig(run="p", tol=1e-5), checkpoint="c.pt",
                     predictions="p.csv", summary="s.json")
    assert SwarmPlan.read(plan.write(tmp_path / "run" / "swarm_plan.json")) == plan
    for name, text, why in (("text", "not json", "not a readable swarm plan"),
                            ("other", '{"format": "x", "version": 1}', "not a maic-swarm-plan v1 file"),
                            ("mode", plan.to_json().replace('"eval"', '"sing"', 1), "mode 'sing'")):
        (tmp_path / name).write_text(text)
        with pytest.raises(ValueError, match=why):
            SwarmPlan.read(tmp_path / name)


# ------------------------------------------------------------------------------------ faults


def _sigkill_mid_episode(s: Swarm, name: str) -> float:
    """Freeze the process (so the batch in progress stalls on it), then SIGKILL it; the kill's time."""
    pid = s.pid(name)
    os.kill(pid, signal.SIGSTOP)
    time.sleep(0.3)
    os.kill(pid, signal.SIGKILL)
    return time.monotonic()


@pytest.mark.slow
def test_sigkill_of_an_agent_is_reported_and_recovered_after_restart(checkpoint, test_set, swarm, tmp_path):
    pred_csv = tmp_path / "pred.csv"
    count = 2000
    s = swarm("--eval", str(checkpoint), "--agents", "2", "--graph", "complete", "--test-subset", str(count),
              "--restarts", "1", "--predictions", str(pred_csv))
    s.wait_line(r"\[agent 1\] agent 1: weights version")  # the evaluation is under way
    killed = _sigkill_mid_episode(s, "agent 1")
    noticed, _ = s.wait_line(r"\[world\] agent 1 died", after=killed - 0.05)
    assert noticed - killed < 1.0
    s.wait_line(r"\[world\] batch \d+ failed: agent 1 died during batch \d+", after=killed - 0.05)
    s.wait_line(r"\[learner\] learner: agent 1 died", after=killed - 0.05)
    s.wait_line(r"agent 1 died \(killed by SIGKILL\); restarting it")
    s.wait_line(r"\[world\] agent 1 is back")
    assert s.finish() == 0, s.text()
    _, predicted = read_predictions(pred_csv)
    ev, *_ = vectorized(checkpoint, test_set, "complete", 2, count)
    assert predicted == ev.predicted.tolist()  # the failed batch ran again: nothing lost, nothing changed


@pytest.mark.slow
def test_sigkill_without_restarts_shuts_everything_down(checkpoint, own_fork_server, swarm):
    # 10,000 images in batches of 8 episodes: still running when the signal comes, however fast the machine
    s = swarm("--eval", str(checkpoint), "--agents", "2", "--graph", "complete", "--test-subset", "10000", "--episodes", "8")
    s.wait_line(r"\[agent 1\] agent 1: weights version")
    _sigkill_mid_episode(s, "agent 1")
    assert s.finish(timeout=60) == 1
    s.wait_line(r"maic swarm: agent 1 died \(killed by SIGKILL\); shutting everything down")
    assert not [p for p in s.pids() if alive(p)]


@pytest.mark.slow
def test_ctrl_c_shuts_the_swarm_down_without_orphans(checkpoint, own_fork_server, swarm):
    # 10,000 images in batches of 8 episodes: still running when the signal comes, however fast the machine
    s = swarm("--eval", str(checkpoint), "--agents", "2", "--graph", "complete", "--test-subset", "10000", "--episodes", "8")
    s.wait_line(r"\[agent 1\] agent 1: weights version")
    # the supervisor plans, starts and watches, and computes nothing: it never loads torch (~280 MB, 2-3 s of CPU)
    maps = Path(f"/proc/{s.proc.pid}/maps").read_text()
    assert "libtorch" not in maps and "libc10" not in maps
    assert "libtorch" in Path(f"/proc/{s.pid('agent 1')}/maps").read_text()  # (its agents do)
    s.proc.send_signal(signal.SIGINT)
    assert s.finish(timeout=30) == 130
    s.wait_line(r"interrupted: shutting the swarm down")
    assert not [p for p in s.pids() if alive(p)]


@pytest.mark.slow
def test_garbage_on_every_key_is_dropped_and_counted(checkpoint, test_set, swarm, tmp_path):
    import msgpack
    import zenoh

    from bus import keys, wire
    from bus.session import BusConfig, close_session, open_session

    """Garbage on every key of a directed-ring swarm: dropped and counted by every process, and the swarm still
    predicts exactly like the vectorized evaluator (test_swarm_eval_predicts_like_the_vectorized_evaluator's checks
    on this graph, made on this swarm: one swarm fewer)."""
    pred_csv, summary = tmp_path / "pred.csv", tmp_path / "summary.json"
    count, n = 640, 3
    s = swarm("--eval", str(checkpoint), "--agents", str(n), "--graph", "directed-ring", "--test-subset", str(count),
              "--predictions", str(pred_csv), "--summary", str(summary), "--run", "flood")
    hub = s.wait_line(r"hub (tcp/\S+)")[1].group(1)
    session = open_session(BusConfig(hub=hub))
    stop = threading.Event()
    sent = {"n": 0}
    rng = random.Random(0)
    valid_msg = wire.encode("msg", "flood", 0, batch=0, step=0, message=torch.zeros(3, 12))

    def payloads(key: str):
        sender = keys.sender_of(key)
        yield bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 64)))  # garbage
        yield valid_msg[: rng.randint(1, len(valid_msg) - 1)]  # truncated
        yield msgpack.packb({"kind": "msg", "v": 99, "run": "flood", "sender": sender or 0})  # wrong version
        yield msgpack.packb({"kind": "control", "v": 1, "run": "flood", "sender": 0, "batch": 0, "command": "stop"})  # missing field
        if sender is not None:  # a well-formed message on another agent's key; one of the wrong shape on its own
            yield wire.encode("msg", "flood", (sender + 1) % n, batch=0, step=0, message=torch.zeros(64, 12))
            for b in range(12):
                yield wire.encode("msg", "flood", sender, batch=b, step=0, message=torch.zeros(5, 3))
        yield wire.encode("control", "other-run", 0, batch=0, command="stop", reason="")  # another run's stop

    def flood():
        pubs = [session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                for k in keys.all_data_keys("flood", n)]
        while not stop.is_set():
            for pub in pubs:
                for p in payloads(str(pub.key_expr)):
                    pub.put(p)
                    sent["n"] += 1
            time.sleep(0.02)

    s.wait_line(r"\[agent 0\] agent 0 of 3 up")
    th = threading.Thread(target=flood, daemon=True)
    th.start()
    try:
        rc = s.finish(timeout=120)
    finally:
        stop.set()
        th.join(5)
        close_session(session)
    assert rc == 0, s.text()
    assert sent["n"] > 1000
    labels, predicted = read_predictions(pred_csv)
    ev, *_ = vectorized(checkpoint, test_set, "directed-ring", n, count)
    assert labels == test_set.labels[:count].tolist() and predicted == ev.predicted.tolist()
    fig = json.loads(summary.read_text())
    assert fig["failed_batches"] == 0 and fig["disagreements"] == 0 and fig["episodes"] == count
    assert abs(fig["accuracy"] - ev.accuracy) < 1e-9
    text = s.text()
    for who in ("world", "learner", "agent 0", "agent 1", "agent 2"):
        assert re.search(rf"\[{who}\] {who}: dropped ", text), f"{who} logged no drop counts"
    assert "Traceback" not in text


@pytest.mark.slow
def test_learner_restart_resumes_at_its_checkpoint_and_the_world_runs_the_lost_batches_again(swarm, tmp_path):
    """Versions count the updates applied: a SIGKILLed learner comes back at its checkpoint's version, the
    world runs again the batches after it, and the run ends with every update applied once (32 of 32)."""
    out = tmp_path / "run"
    s = swarm("--train", "--agents", "2", "--graph", "complete", "--train-subset", "2048", "--test-subset", "64",
              "--epochs-walk", "1", "--epochs-policy", "0", "--rollouts", "2", "--out", str(out), "--restarts", "1",
              "--checkpoint-every", "3")
    s.wait_line(r"train epoch 1 \(stage 1\): \d+/2048 images, weights version (\d+)", timeout=90)
    killed = _sigkill_mid_episode(s, "learner")
    s.wait_line(r"\[world\] learner died", after=killed - 0.05)
    _, m = s.wait_line(r"resumed from \S+last\.pt at version (\d+) \((\d+) updates applied\)")
    saved = int(m.group(1))
    assert saved % 3 == 0 or saved == 32  # a checkpoint every 3 updates, and at the epoch's end
    _, m = s.wait_line(rf"\[world\] the learner restarted at weights version {saved} \(its checkpoint\): the schedule "
                       rf"goes on from slot {saved}, running again the (\d+) batch")
    assert int(m.group(1)) <= 3
    assert s.finish(timeout=150) == 0, s.text()
    from learner.checkpoint import load

    assert load(out / "last.pt")["weights_version"] == 2048 // 64  # every update once: none lost, none twice
    rows = [json.loads(line) for line in (out / "learner_updates.jsonl").read_text().splitlines()]
    assert [r["version"] for r in rows] == list(range(1, 33)) and [r["slot"] for r in rows] == list(range(32))
