"""What `--compile`'s two work-arounds for inductor's CPU code buy, measured in one process.

1. Kernels (public torch.compile only): a bool mask `x <= 0` of 16,384 floats (what inductor keeps
   for a ReLU's backward; agents/net.ReLU avoids it) and tanh of 65,536 floats, Sleef's against the
   exp form (learner/rollout.compile_options), each beside eager. Microseconds per call, the
   compiled call's overhead (~30 µs) included.
2. Updates (--updates N): the stage-1 update of train_throughput.py compiled four ways — neither
   work-around, each alone, both (what --compile does) — alternated in blocks of 5 updates, so the
   VM's drifting speed hits all alike; the median per way and its speed-up over "neither", the
   median over block rounds.

    PYTHONPATH=benchmarks python benchmarks/compile_kernels.py --updates 16   # f=4, T=7, N=2, N_r=4, batch 32, 1 thread

Four compilations (~40 s each) before the updates. Prints one JSON line.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from torch import nn

import agents.net
import learner.rollout as rollout_module
from deploy.flags import add_config_flags, config_from_args
from train_throughput import OPTIONS, maic_update

# each way: (agents/net.ReLU under compile, the exp-form tanh)
WAYS = {"neither": (False, False), "relu": (True, False), "tanh": (False, True), "both": (True, True)}


def per_call_us(fn, x: torch.Tensor, calls: int = 2000) -> float:
    for _ in range(50):
        fn(x)
    start = time.perf_counter()
    for _ in range(calls):
        fn(x)
    return round((time.perf_counter() - start) / calls * 1e6, 1)


def kernels() -> dict[str, float]:
    x, y = torch.randn(16384), torch.randn(65536)
    tanh_sleef = torch.compile(lambda v: torch.tanh(v))
    tanh_exp = torch.compile(lambda v: torch.tanh(v), options=rollout_module.compile_options())
    return {
        "bool_mask_compiled_us": per_call_us(torch.compile(lambda v: v <= 0), x),
        "float_mask_compiled_us": per_call_us(torch.compile(lambda v: (v <= 0).float()), x),
        "bool_mask_eager_us": per_call_us(lambda v: v <= 0, x),
        "tanh_sleef_compiled_us": per_call_us(tanh_sleef, y),
        "tanh_exp_compiled_us": per_call_us(tanh_exp, y),
        "tanh_eager_us": per_call_us(torch.tanh, y),
        "tanh_exp_max_abs_error": float((tanh_exp(y) - torch.tanh(y)).abs().max()),
    }


PLAIN_RELU = {"on": False}  # read while tracing: True traces nn.ReLU's own forward (the bool mask)
_our_relu = agents.net.ReLU.forward


def _relu_forward(self, x):
    return nn.ReLU.forward(self, x) if PLAIN_RELU["on"] else _our_relu(self, x)


def compiled_walk_for(way: str):
    """_known_walk compiled for one way, under its own code object (dynamo caches per code object)."""
    namespace = {"rollout_module": rollout_module}
    exec(f"def walk_{way}(*a):\n    return rollout_module._known_walk(*a)\n", namespace)
    options = rollout_module.compile_options() if WAYS[way][1] else {}
    return torch.compile(namespace[f"walk_{way}"], fullgraph=True, options=options)


def updates(cfg, rounds: int) -> dict:
    agents.net.ReLU.forward = _relu_forward
    walks = {way: compiled_walk_for(way) for way in WAYS}
    steps = {way: maic_update(cfg, 1) for way in WAYS}

    def block(way: str, n: int) -> float:
        rollout_module.compiled_walk = lambda: walks[way]
        PLAIN_RELU["on"] = not WAYS[way][0]
        times = []
        for _ in range(n):
            start = time.perf_counter()
            steps[way]()
            times.append(time.perf_counter() - start)
        return statistics.median(times)

    for way in WAYS:  # compile and warm up
        block(way, 4)
    ms: dict[str, list[float]] = {way: [] for way in WAYS}
    for r in range(rounds):
        for way in list(WAYS) if r % 2 == 0 else list(WAYS)[::-1]:
            ms[way].append(block(way, 5) * 1e3)
    return {
        "ms_median": {way: round(statistics.median(v), 2) for way, v in ms.items()},
        "speedup_over_neither": {way: round(statistics.median(a / b for a, b in zip(ms["neither"], ms[way])), 3)
                                 for way in WAYS},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_flags(parser, only=OPTIONS)
    parser.add_argument("--updates", type=int, default=16, help="rounds of blocks (5 updates each way); 0: kernels only")
    parser.set_defaults(batch_size=32, rollouts=4, threads=1)
    args = parser.parse_args()
    cfg = config_from_args(args)
    cfg.compile = True  # every way is a compiled walk; --compile is implied
    torch.set_num_threads(max(1, cfg.threads or 1))
    out = {"when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "threads": torch.get_num_threads(), **kernels()}
    if args.updates:
        out.update(batch_size=cfg.batch_size, window=cfg.window, horizon=cfg.horizon, agents=cfg.agents,
                   rollouts=cfg.rollouts, rounds=args.updates, **updates(cfg, args.updates))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
