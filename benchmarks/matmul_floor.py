"""The matmul floor of one update: every matrix product it makes, timed hot in a loop on this machine.

An update's matrix products (mm, addmm: the linear layers, the dense convolutions, the cells' projections, and
their backward) are recorded by a dispatch mode, with their shapes and layouts, for one update of maic's or the
plain implementation's; each product is then timed alone on random operands of that shape and layout, hot in
the cache, best of five loops, and the times are summed over the update's calls. No schedule of the same products
runs faster on this core, so the sum bounds the update's time from below: set against the plain update's time,
it says which speed-up an implementation that does these products could reach at all. The plain update's
convolutions (mkldnn) are not matrix products and are left out of its floor. With --precision bfloat16, maic's
products are recorded and timed in the dtype its update gives them (the plain update's stay float32). Prints one
JSON line.

    PYTHONPATH=benchmarks python benchmarks/matmul_floor.py --stage 1 --rollouts 4 --batch-size 32 --images mnist
"""
from __future__ import annotations

import argparse
import collections
import json
import time

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from deploy.flags import add_config_flags, config_from_args
from train_throughput import IMAGES, OPTIONS, maic_update, plain_update

# shapes of A and B, whether each is transposed in memory, and their dtype (bfloat16 under --precision bfloat16)
Product = tuple[tuple[int, ...], tuple[int, ...], bool, bool, torch.dtype]


class Products(TorchDispatchMode):
    """Counts the matrix products that run under it, by shape and layout."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: collections.Counter[Product] = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.__name__
        if name.startswith(("mm", "addmm")):
            a, b = (args[1], args[2]) if name.startswith("addmm") else (args[0], args[1])
            self.calls[(tuple(a.shape), tuple(b.shape), a.stride(-1) != 1, b.stride(-1) != 1, a.dtype)] += 1
        return func(*args, **(kwargs or {}))


def operand(shape: tuple[int, ...], transposed: bool, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    return torch.rand(shape[::-1], dtype=dtype).t() if transposed else torch.rand(shape, dtype=dtype)


def seconds_of(product: Product, loops: int = 50) -> float:
    """Best of five loops of `loops` products, per product."""
    a, b = operand(product[0], product[2], product[4]), operand(product[1], product[3], product[4])
    for _ in range(10):
        a @ b
    best = float("inf")
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(loops):
            a @ b
        best = min(best, (time.perf_counter() - t) / loops)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_flags(parser, only=OPTIONS)
    parser.add_argument("--stage", type=int, choices=(1, 2), default=1)
    parser.add_argument("--images", choices=IMAGES, default="random", help="as in train_throughput.py")
    parser.add_argument("--init", default="", metavar="CHECKPOINT", help="as in paired_updates.py")
    args = parser.parse_args()
    cfg = config_from_args(args)
    torch.set_num_threads(max(1, cfg.threads or 1))
    row = {"stage": args.stage, "policy_trains": cfg.policy_trains, "images": args.images, "init": args.init or None,
           "batch_size": cfg.batch_size, "rollouts": cfg.rollouts, "threads": torch.get_num_threads(), "precision": cfg.precision,
           "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    for name, update in (("maic", maic_update(cfg, args.stage, images=args.images, init=args.init)),
                         ("plain", plain_update(cfg, args.stage, args.images, args.init))):
        for _ in range(3):  # past the first update's one-time work
            update()
        products = Products()
        with products:
            update()
        seconds = sum(seconds_of(p) * n for p, n in products.calls.items())
        flops = sum(2 * torch.Size(p[0]).numel() * p[1][-1] * n for p, n in products.calls.items())
        row.update({f"{name}_matmul_mflop": round(flops / 1e6, 1), f"{name}_products": sum(products.calls.values()),
                    f"{name}_floor_ms": round(seconds * 1e3, 2), f"{name}_gflop_s": round(flops / seconds / 1e9, 1)})
    print(json.dumps(row))


if __name__ == "__main__":
    main()
