"""The gradient sum of data-parallel processes on one host, through shared memory and one barrier.

gloo all-reduces over loopback TCP: for the 95,494 floats of a stage-1 update that is 1.1 ms with
the cores idle and 2.8-3.7 ms while both processes train, 5-6% of an update. Processes on one
host can instead each write their gradient into their own row of a shared buffer, meet at a
barrier (torch.distributed's, ~0.3 ms) and each add up the rows themselves, in rank order, so that
every process holds the same sum bit for bit.

Two buffers alternate between updates: a process writes buffer k mod 2 at update k only after
the barrier of update k−1, which every other process reaches only after it has read buffer
(k−2) mod 2 = k mod 2. So one barrier per update is all the synchronisation there is.

The buffer is a file in /dev/shm, named by rank 0 and unlinked once every process has mapped it
(nothing is left behind); a vector of another size (stage 2 trains other parameters) maps a new one. Whether the processes really share it (one host, one /dev/shm) is
checked, not assumed: rank 0 writes a random token that every process must read back; where any
cannot, the group falls back to the all-reduce.
"""
from __future__ import annotations

import os
import secrets
from pathlib import Path

import torch
import torch.distributed as dist

SHM = Path("/dev/shm")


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
        dist.barrier()
        if self.rank == 0:
            path.unlink(missing_ok=True)  # the mappings stay valid; no file outlives the run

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
        dist.barrier()  # every row is written
        total = rows[0].clone()
        for r in range(1, self.size):  # rank order, in every process: the same sum bit for bit
            total += rows[r]
        return total
