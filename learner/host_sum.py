"""The gradient sum of data-parallel processes on one host, through shared memory and one barrier.

gloo all-reduces over loopback TCP: for the 95,494 floats of a stage-1 update that is 1.1 ms with
the cores idle and 2.8-3.7 ms while both processes train, 5-6% of an update. Processes on one
host can instead each write their gradient into their own row of a shared buffer, meet at a
barrier (torch.distributed's, ~0.3 ms) and each add up the rows themselves, in rank order, so that
every process holds the same sum bit for bit.

Two buffers alternate between updates: a process writes buffer k mod 2 at update k only after
the barrier of update k−1, which every other process reaches only after it has read buffer
(k−2) mod 2 = k mod 2. So one barrier per update is all the synchronisation there is.

The barrier itself goes through shared memory too, on x86: each process posts the number of the sum
in its own slot of a shared counter row after writing its row, and polls until every slot has it
(x86 makes a core's stores visible in the order it made them, so a posted number means a written
row). gloo's barrier, which other CPUs keep, costs a loopback round trip and a wake-up: each of two
processes waited a median 1.25–2.0 ms in it per stage-1 update, against 0.05 ms polling, and the
documented best (`--nproc 2 --threads 1 --compile`) trains 11–17% more images/s (docs/PERFORMANCE.md).
A wait yields the core while it spins (SPIN_S), then sleeps between polls, so a process waiting out
rank 0's evaluation costs little.

The buffer is a file in /dev/shm, named by rank 0 and unlinked once every process has mapped it
(nothing is left behind); a vector of another size (stage 2 trains other parameters) maps a new one. Whether the processes really share it (one host, one /dev/shm) is
checked, not assumed: rank 0 writes a random token that every process must read back; where any
cannot, the group falls back to the all-reduce.
"""
from __future__ import annotations

import os
import platform
import secrets
import time
from pathlib import Path

import torch
import torch.distributed as dist

SHM = Path("/dev/shm")
SPIN_S = 0.005  # how long a wait polls without sleeping: longer than an update's usual imbalance
TIMEOUT_S = 1800.0  # torch.distributed's default timeout: a process that never arrives is an error, not a hang
# CPUs whose stores other cores see in program order (total store order): the counters may stand for the rows
IN_ORDER_STORES = platform.machine().lower() in ("x86_64", "amd64", "i386", "i686")


def wait_for_all(posted: torch.Tensor, number: int, timeout: float = TIMEOUT_S) -> None:
    """Poll until every slot of `posted` (one per process, in shared memory) holds `number` or more; a
    RuntimeError naming the processes still missing after `timeout` seconds."""
    start = time.perf_counter()
    while int(posted.min()) < number:
        waited = time.perf_counter() - start
        if waited < SPIN_S:
            os.sched_yield()
        elif waited < timeout:
            time.sleep(min(0.01, waited / 10))
        else:
            missing = (posted < number).nonzero().flatten().tolist()
            raise RuntimeError(f"gradient sum {number}: process(es) {missing} of {len(posted)} did not arrive "
                               f"within {timeout:.0f} s")


def _agree(ok: bool) -> bool:
    """True where every process of the group says ok."""
    flag = torch.tensor([1.0 if ok else 0.0])
    dist.all_reduce(flag, op=dist.ReduceOp.MIN)
    return bool(flag.item())


class HostSum:
    """Sums a flat float32 vector of a fixed size over the processes of one host (see the module)."""

    def __init__(self, rank: int, size: int, name: str):
        self.rank, self.size, self.name = rank, size, name
        self.numel = 0
        self.buffers: torch.Tensor | None = None  # (2, size, numel): mapped at the first sum of each size
        self.calls = 0
        self.maps = 0
        self.posted: torch.Tensor | None = None  # (size,) int64 in shared memory: the last sum each process wrote

    @classmethod
    def join(cls, rank: int, size: int) -> HostSum | None:
        """Collective: a HostSum for every process, or None for every process where they do not all
        see one /dev/shm (other hosts, other mount namespaces, no /dev/shm)."""
        name = [f"maic-sum-{os.getpid()}-{secrets.token_hex(8)}" if rank == 0 else ""]
        dist.broadcast_object_list(name, src=0)
        probe = SHM / f"{name[0]}.probe"
        token = name[0].encode()
        if rank == 0:
            try:
                probe.write_bytes(token)
            except OSError:
                pass
        dist.barrier()
        try:
            ok = probe.read_bytes() == token
        except OSError:
            ok = False
        shared = _agree(ok)
        if rank == 0:
            probe.unlink(missing_ok=True)
        return cls(rank, size, name[0]) if shared else None

    def _map(self, numel: int) -> None:
        """Collective, once per size: every process maps the same file; rank 0 unlinks it when all have."""
        path = SHM / f"{self.name}-{self.maps}"
        self.maps += 1
        self.buffers = torch.from_file(str(path), shared=True, size=2 * self.size * numel).view(2, self.size, numel)
        self.numel = numel
        posted = SHM / f"{self.name}-posted" if self.posted is None and IN_ORDER_STORES else None  # mapped once
        if posted is not None:
            self.posted = torch.from_file(str(posted), shared=True, size=self.size, dtype=torch.int64)  # zeros
        dist.barrier()
        if self.rank == 0:
            path.unlink(missing_ok=True)  # the mappings stay valid; no file outlives the run
            if posted is not None:
                posted.unlink(missing_ok=True)

    def row(self, numel: int) -> torch.Tensor:
        """This process's row of the next sum's buffer: write the vector here, then call sum()."""
        if self.buffers is None or numel != self.numel:  # every process asks for the same size at the same call
            self.buffers = None  # the old mapping goes before the new one is made
            self._map(numel)
        return self.buffers[self.calls % 2, self.rank]

    def sum(self) -> torch.Tensor:
        """Collective: the sum over the processes of what each wrote into row(), a fresh tensor."""
        rows = self.buffers[self.calls % 2]
        self.calls += 1
        if self.posted is None:
            dist.barrier()  # every row is written
        else:
            self.posted[self.rank] = self.calls  # after this process's row
            wait_for_all(self.posted, self.calls)
        total = rows[0].clone()
        for r in range(1, self.size):  # rank order, in every process: the same sum bit for bit
            total += rows[r]
        return total
