"""Data-parallel training on torch.distributed: P processes share every batch's images.

The model is tiny and a batch is many small ops, so one process with two threads leaves most of a
CPU idle between kernels; P processes with one thread each keep P cores busy. Every process runs
the same schedule (learner/schedule.py: the same image ids, initial poses and random-walk moves,
drawn for the whole batch and then sliced), takes its contiguous share of the batch's images,
computes its part of the loss scaled by its share, and the gradients are summed (through shared
memory between the processes of one host, learner/host_sum.py; else with one all-reduce): the sum
is the whole batch's gradient, so every process applies the same Adam step
and the weights stay identical everywhere (up to float rounding: the sum is taken in another
order). Only rank 0 evaluates, writes metrics, checkpoints and figures.

Launch: `maic train --nproc P` spawns the P processes itself (learner/launch.py; gloo on the CPU, nccl on CUDA, a
free loopback port); under `torchrun --nproc-per-node P -m deploy.cli train ...` (or several
hosts) the process group comes from torchrun's environment (RANK, WORLD_SIZE, MASTER_ADDR, ...).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import torch
import torch.distributed as dist

from learner.config import GRADIENT_SUMS
from learner.host_sum import HostSum
from learner.launch import under_launcher


@dataclass(frozen=True)
class Group:
    """This process's place among the P that share a batch; Group() is a single process."""

    rank: int = 0
    size: int = 1
    host: HostSum | None = field(default=None, compare=False, repr=False)  # the gradient sum through shared memory

    @property
    def main(self) -> bool:
        return self.rank == 0

    def share(self, n: int) -> slice:
        """This process's contiguous rows of n (the first n mod P processes get one more)."""
        return slice(n * self.rank // self.size, n * (self.rank + 1) // self.size)

    def sum_(self, t: torch.Tensor) -> torch.Tensor:
        """Sum `t` over the processes, in place (a no-op for one process)."""
        if self.size > 1:
            dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return t

    def sum_gradients(self, params: list[torch.nn.Parameter]) -> None:
        """Sum every gradient over the processes in one vector (a dozen tensors would cost a dozen
        latencies): through shared memory where the group has it (learner/host_sum.py), else one
        all-reduce. A parameter without a gradient anywhere keeps none (Adam then skips it, as one
        process would); one with a gradient somewhere gets the sum, zeros counted for the others."""
        if self.size == 1:
            return
        parts = [p.grad.reshape(-1) if p.grad is not None else torch.zeros(p.numel(), device=p.device, dtype=p.dtype)
                 for p in params]
        has = torch.tensor([p.grad is not None for p in params], dtype=parts[0].dtype, device=parts[0].device)
        if self.host is not None:
            torch.cat(parts + [has], out=self.host.row(sum(p.numel() for p in params) + len(params)))
            flat = self.host.sum()
        else:
            flat = self.sum_(torch.cat(parts + [has]))
        offset = 0
        for p, seen in zip(params, flat[-len(params):].tolist()):
            g = flat[offset:offset + p.numel()].view_as(p)  # views of a fresh tensor: nothing else writes it
            offset += p.numel()
            p.grad = g if seen else None

    def barrier(self) -> None:
        if self.size > 1:
            dist.barrier()


SINGLE = Group()


def backend(device: str) -> str:
    return "nccl" if device.startswith("cuda") else "gloo"


def from_environment(device: str, gradient_sum: str = "auto") -> Group | None:
    """The group torchrun (or `launch`) described in the environment, joined; None when there is none.

    `gradient_sum` (--gradient-sum): "auto" sums the gradients of CPU processes through shared memory
    where they all see it (one host) and all-reduces otherwise; "shared-memory" insists on it (an
    error where the processes do not share /dev/shm); "all-reduce" always uses gloo/nccl."""
    if gradient_sum not in GRADIENT_SUMS:
        raise ValueError(f"gradient sum {gradient_sum!r}: one of {', '.join(GRADIENT_SUMS)}")
    if not under_launcher():
        return None
    if not dist.is_initialized():
        dist.init_process_group(backend(device))
    rank, size = dist.get_rank(), dist.get_world_size()
    host = None
    if gradient_sum != "all-reduce" and not device.startswith("cuda"):
        host = HostSum.join(rank, size)
        if host is None and gradient_sum == "shared-memory":
            raise RuntimeError("--gradient-sum shared-memory: the processes do not share /dev/shm (several hosts?); "
                               "use --gradient-sum all-reduce or auto")
    return Group(rank, size, host)


def device_of(group: Group, device: str) -> str:
    """Under nccl each process takes its own GPU (LOCAL_RANK); on the CPU the device is unchanged."""
    if device == "cuda" and group.size > 1:
        return f"cuda:{int(os.environ.get('LOCAL_RANK', group.rank)) % max(torch.cuda.device_count(), 1)}"
    return device
