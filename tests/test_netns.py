"""A swarm across hosts, simulated with Linux network namespaces (deploy/netns.py): the world and
the learner on one host, each agent on its own, joined by a bridge on 192.0.2.0/24; plain (router
hub + peers, each with its own Zenoh config file) and secure (mutual TLS clients of the world's
hub). Both predict exactly like the vectorized evaluator. Skipped, with the reason, where network
namespaces cannot be made (not root, no iproute2, a sandbox)."""
from __future__ import annotations

import os
import subprocess

import pytest

from deploy import netns

COUNT = 200


@pytest.fixture(scope="module")
def available():
    why = netns.reason_unavailable()
    if why:
        pytest.skip(f"network namespaces unavailable here: {why}")


@pytest.fixture
def prefix(available):
    """A prefix unique to this test; whatever namespace still carries it afterwards is deleted (and is a failure)."""
    name = f"mt{os.getpid() % 100000}"
    yield name
    left = netns.leftovers(name)
    for ns in left:
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)
    assert not left, f"namespaces left behind: {left}"


@pytest.fixture(scope="module")
def expected(mnist_dir, available):
    from agents.data import load_dataset
    from learner.models import resolve_model
    from support.swarm import vectorized

    test = load_dataset("mnist", False, mnist_dir, download=False)
    ev, *_ = vectorized(resolve_model("mnist-f4t7"), test, "complete", 2, COUNT)
    return test.labels[:COUNT].tolist(), ev.predicted.tolist()


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["plain", "secure"])
def test_a_swarm_across_namespaced_hosts_predicts_like_the_evaluator(mode, prefix, expected, tmp_path, capfd):
    from support.swarm import read_predictions

    pred = tmp_path / "pred.csv"
    argv = ["--eval", "mnist-f4t7", "--agents", "2", "--graph", "complete", "--test-subset", str(COUNT),
            "--predictions", str(pred), "--prefix", prefix] + (["--secure"] if mode == "secure" else [])
    assert netns.main(argv) == 0, capfd.readouterr().err
    assert read_predictions(pred) == expected
    err = capfd.readouterr().err
    assert f"{prefix}-h0=192.0.2.1, {prefix}-h1=192.0.2.2, {prefix}-h2=192.0.2.3, {mode}" in err
    assert not netns.leftovers(prefix)


def _root_network() -> tuple[str, str]:
    addrs = subprocess.run(["ip", "-o", "addr", "show"], capture_output=True, text=True).stdout
    links = subprocess.run(["ip", "-o", "link", "show"], capture_output=True, text=True).stdout
    return addrs, links


def test_the_namespaces_are_deleted_when_the_run_fails(prefix, tmp_path):
    before = _root_network()
    with pytest.raises(RuntimeError, match="boom"):
        with netns.Hosts(2, prefix) as hosts:
            assert set(hosts.names) <= set(netns.leftovers(prefix))
            out = subprocess.run(hosts.argv(1, ["ip", "-4", "-o", "addr", "show", "dev", "eth0"]), capture_output=True, text=True)
            assert "192.0.2.2/24" in out.stdout
            assert _root_network() == before  # no link, no address outside the namespaces (the bridge has one of its own)
            raise RuntimeError("boom")
    assert not netns.leftovers(prefix)


@pytest.mark.slow
def test_a_training_across_namespaced_hosts_survives_a_kill_of_each_role_restarted_by_hand(prefix, undisturbed, tmp_path, capfd):
    """`maic world`, `maic learner` and `maic agent` on their own hosts, each SIGKILLed once mid-training and
    restarted by hand with an operator's command (`--resume` for the world and the learner): the run ends
    with the bits of the same training run undisturbed by `maic swarm` on one host."""
    from deploy import chaos, netns_chaos
    from support.chaos_run import ARGS

    train = [a for i, a in enumerate(ARGS) if a not in ("--agents", "--graph") and ARGS[i - 1] not in ("--agents", "--graph")]
    out = tmp_path / "hosts"
    argv = ["--out", str(out), "--agents", "2", "--graph", "complete", "--kill", "world,learner,agent-1", "--gap", "1",
            "--prefix", prefix, "--", *train]
    assert netns_chaos.main(argv) == 0, capfd.readouterr().err[-6000:]
    err = capfd.readouterr().err
    assert "killed and restarted: world, learner, agent 1" in err
    assert not netns.leftovers(prefix)
    assert chaos.differences(undisturbed[1], chaos.digest(out)) == []  # the same run on one host, undisturbed
