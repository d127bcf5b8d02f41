"""`maic train --nproc P`: start the P processes of a data-parallel group and wait for them.

Without torch: the parent only starts processes and waits, so it should not hold ~280 MB and spend
2-3 s of CPU importing a library it never calls (the processes it spawns import torch themselves).
The group itself (torch.distributed, the gradient sum) is learner/distributed.py's.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import sys
from multiprocessing.connection import wait
from typing import Any, Callable


class ProcessFailed(RuntimeError):
    """A process of the group exited with an error; the others were stopped."""


def under_launcher() -> bool:
    """True in a process that torchrun (or `launch`) started as one of several."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def _worker(rank: int, size: int, port: int, fn: Callable[..., Any], args: tuple) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(size), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    try:
        fn(*args)
    finally:
        dist = sys.modules.get("torch.distributed")  # imported by fn where it joined the group
        if dist is not None and dist.is_initialized():
            dist.destroy_process_group()


def launch(nproc: int, fn: Callable[..., Any], *args: Any) -> None:
    """Run fn(*args) in `nproc` spawned processes that form one group (a loopback rendezvous).

    fn must be importable (a module-level function). When one process fails (its traceback is on its
    stderr), the others are stopped and ProcessFailed names it; ctrl-c stops them all."""
    from bus.session import free_port

    port = free_port()
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_worker, args=(rank, nproc, port, fn, args), name=f"maic-train-{rank}")
             for rank in range(nproc)]
    for p in procs:
        p.start()
    try:
        running = list(procs)
        while running:
            for sentinel in wait([p.sentinel for p in running]):
                done = next(p for p in running if p.sentinel == sentinel)
                done.join()
                running.remove(done)
                if done.exitcode != 0:
                    rank = procs.index(done)
                    raise ProcessFailed(f"process {rank} of {nproc} exited with {done.exitcode} "
                                        "(its error is above); the others were stopped")
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(10)
            if p.is_alive():
                p.kill()
                p.join()
