"""The gradient sum through shared memory (learner/host_sum.py) against gloo's all-reduce.

Two real processes (learner/launch.launch, gloo) sum vectors and gradients both ways and write
what they got, first sharing one /dev/shm, then each with its own (as on two hosts): both cases in
one launch (a launch costs two process start-ups); the checks run here.
"""
from __future__ import annotations

import pytest
import torch

import learner.host_sum as host_sum
from learner.distributed import Group, from_environment
from learner.launch import launch


def _params(rank: int) -> list[torch.nn.Parameter]:
    """Three parameters: gradients on both ranks, on rank 1 only, on neither."""
    params = [torch.nn.Parameter(torch.zeros(3, 4)), torch.nn.Parameter(torch.zeros(5)), torch.nn.Parameter(torch.zeros(2))]
    gen = torch.Generator().manual_seed(10 + rank)
    params[0].grad = torch.randn(3, 4, generator=gen)
    if rank == 1:
        params[1].grad = torch.randn(5, generator=gen)
    return params


def _sums(out: str, private_shm: bool) -> None:
    if private_shm:  # as on two hosts: each process its own /dev/shm
        import os
        import tempfile

        host_sum.SHM = type(host_sum.SHM)(tempfile.mkdtemp(prefix=f"shm{os.environ['RANK']}-"))
    group = from_environment("cpu", "auto")
    gloo = Group(group.rank, group.size)
    got: dict = {"host": group.host is not None}
    if group.host is not None:
        import time

        vectors = []
        for k in range(5):  # more calls than buffers: the two buffers alternate
            if k % 2 == group.rank:
                time.sleep(0.05)  # this process writes its row late: the other must wait for it, not read the old one
            v = torch.arange(7, dtype=torch.float32) * (k + 1) + 100 * group.rank
            group.host.row(7).copy_(v)
            vectors.append(group.host.sum())
        got["vectors"] = vectors
        got["posted"] = None if group.host.posted is None else group.host.posted.tolist()
        group.host.row(3).copy_(torch.full((3,), 1.0 + group.rank))  # another size: a new buffer
        got["resized"] = group.host.sum()
    for name, g in (("grads_host", group), ("grads_gloo", gloo)):
        params = _params(group.rank)
        g.sum_gradients(params)
        got[name] = [None if p.grad is None else p.grad.clone() for p in params]
    try:
        from_environment("cpu", "shared-memory")
        got["insist"] = "joined"
    except RuntimeError as e:
        got["insist"] = str(e)
    torch.save(got, f"{out}/{group.rank}.pt")


def _both(out: str) -> None:
    """One host's /dev/shm, then (the group already formed) each process its own."""
    _sums(f"{out}/shared", private_shm=False)
    _sums(f"{out}/private", private_shm=True)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> tuple[set, dict[str, list[dict]]]:
    """(the shared-memory files before the launch, {"shared" | "private": what rank 0 and rank 1 got})."""
    out = tmp_path_factory.mktemp("sums")
    for case in ("shared", "private"):
        (out / case).mkdir()
    before = set(host_sum.SHM.glob("maic-sum-*"))
    launch(2, _both, str(out))
    return before, {case: [torch.load(out / case / f"{r}.pt") for r in range(2)] for case in ("shared", "private")}


@pytest.mark.slow
def test_processes_of_one_host_sum_through_shared_memory(runs):
    before, got = runs[0], runs[1]["shared"]
    assert got[0]["host"] and got[1]["host"]
    for k in range(5):
        want = torch.arange(7, dtype=torch.float32) * (k + 1) * 2 + 100
        assert torch.equal(got[0]["vectors"][k], want) and torch.equal(got[1]["vectors"][k], want)
    assert torch.equal(got[0]["resized"], torch.full((3,), 3.0)) and torch.equal(got[1]["resized"], torch.full((3,), 3.0))
    if host_sum.IN_ORDER_STORES:  # the barrier went through the shared counters: each saw both post five sums
        for rank in range(2):  # (the other may already have posted the sixth)
            assert got[rank]["posted"][rank] == 5 and got[rank]["posted"][1 - rank] in (5, 6)
    a, b = _params(0), _params(1)
    for rank in range(2):
        host, gloo = got[rank]["grads_host"], got[rank]["grads_gloo"]
        assert torch.allclose(host[0], a[0].grad + b[0].grad) and torch.allclose(gloo[0], host[0])
        assert torch.equal(host[1], b[1].grad) and torch.equal(gloo[1], b[1].grad)  # zeros counted for rank 0
        assert host[2] is None and gloo[2] is None  # no gradient anywhere: none after the sum
    assert all(torch.equal(x, y) for x, y in zip(got[0]["grads_host"][:2], got[1]["grads_host"][:2]))  # bit for bit
    assert got[0]["insist"] == "joined"
    assert set(host_sum.SHM.glob("maic-sum-*")) == before  # the buffers and probes are unlinked


@pytest.mark.slow
def test_processes_that_do_not_share_memory_fall_back_to_the_all_reduce(runs):
    got = runs[1]["private"]
    assert not got[0]["host"] and not got[1]["host"]
    a, b = _params(0), _params(1)
    assert torch.allclose(got[0]["grads_host"][0], a[0].grad + b[0].grad)  # "auto" still sums, over gloo
    assert "do not share /dev/shm" in got[0]["insist"] and "do not share /dev/shm" in got[1]["insist"]


def test_one_process_sums_to_its_own_rows_and_leaves_no_file(tmp_path):
    """The unit level in this process (the quick tier): a group of one, over a file store; the sums are the rows."""
    import torch.distributed as dist

    before = set(host_sum.SHM.glob("maic-sum-*"))
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'store'}", rank=0, world_size=1)
    try:
        host = host_sum.HostSum.join(0, 1)
        assert host is not None
        for k in range(3):  # more calls than buffers: the two buffers alternate
            v = torch.arange(7, dtype=torch.float32) * (k + 1)
            host.row(7).copy_(v)
            assert torch.equal(host.sum(), v)
        host.row(3).copy_(torch.full((3,), 2.0))  # another size: a new buffer
        assert torch.equal(host.sum(), torch.full((3,), 2.0)) and host.maps == 2
    finally:
        dist.destroy_process_group()
    assert set(host_sum.SHM.glob("maic-sum-*")) == before  # the buffers and the probe are unlinked


def test_a_wait_for_the_rows_ends_when_every_process_posted_and_names_the_one_that_never_does():
    """learner/host_sum.wait_for_all, the barrier of the shared-memory sum, with a thread standing in for the
    other process: it returns once the late slot is posted (not before), and times out naming a missing one."""
    import threading
    import time

    posted = torch.tensor([3, 2])
    late = threading.Timer(0.05, lambda: posted.__setitem__(1, 3))
    start = time.perf_counter()
    late.start()
    host_sum.wait_for_all(posted, 3)
    assert time.perf_counter() - start >= 0.045 and posted.tolist() == [3, 3]
    host_sum.wait_for_all(posted, 2)  # already there: no wait
    with pytest.raises(RuntimeError, match=r"gradient sum 4: process\(es\) \[0, 1\] of 2 did not arrive within 0 s"):
        host_sum.wait_for_all(posted, 4, timeout=0.02)
