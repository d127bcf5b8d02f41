"""The common runner: an experiment is a list of cells (one training run each) and a report.

Every cell trains into its own folder, out/cells/NAME, through learner.train.train. A finished
cell leaves result.json there (written last and atomically: it is the done marker), so a rerun
skips it; an interrupted cell resumes from its last.pt. The report turns the cells' results
into PNG figures and a results table (results.md, results.csv) in the run folder.

Cells are independent, so `jobs` > 1 trains the pending ones in that many worker processes
(each with `threads` torch threads and its own copy of the data); the parent then reads every
result.json back and writes the report, exactly as a rerun would.
"""
from __future__ import annotations

import json
import multiprocessing
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import torch

from agents.data import ImageSet, load_dataset
from deploy.experiments import cost, table as tables
from deploy.experiments.common import Budget
from learner import checkpoint, metrics
from learner.config import TrainConfig
from learner.train import Run, prepare, train

RESULT = "result.json"
# TrainConfig fields that say where or how fast a cell runs, not what it computes
NOT_IDENTITY = ("out", "threads", "progress", "data_dir", "download", "eval_batch")


@dataclass
class Context:
    """What a running experiment's cells and report need."""

    name: str
    budget: Budget
    out: Path
    train_set: ImageSet
    test_set: ImageSet
    device: str = "cpu"
    threads: int = 1
    data_dir: str = ""
    computed: list[str] = field(default_factory=list)  # cells trained or finished in this invocation
    skipped: list[str] = field(default_factory=list)  # cells already done before it

    def cell_dir(self, cell: str) -> Path:
        return self.out / "cells" / cell

    def curve(self, cell: str) -> list[dict[str, Any]]:
        """The cell's metrics.jsonl rows: its accuracy per epoch."""
        return metrics.read(self.cell_dir(cell) / "metrics.jsonl")

    def test_images(self) -> ImageSet:
        return self.test_set.subset(self.budget.test_subset)

    def log(self, message: str) -> None:
        print(f"[{self.name}] {message}", file=sys.stderr, flush=True)


Measure = Callable[[Run, Context], dict[str, Any]]
Fit = Callable[[Context, TrainConfig], dict[str, Any]]


@dataclass
class Cell:
    """One training run. `measure` adds results after training (extra evaluations); `fit`
    replaces the agents' trainer (the centralized CNN), and must resume from cfg.out itself."""

    name: str
    cfg: TrainConfig
    measure: Measure | None = None
    fit: Fit | None = None
    estimate: float | None = None  # seconds; default cost.cell_seconds(cfg)

    def seconds(self) -> float:
        return self.estimate if self.estimate is not None else cost.cell_seconds(self.cfg)


@dataclass
class Report:
    table: tables.Table
    figures: list[Path]


@dataclass
class Outcome:
    out: Path
    table: tuple[Path, Path]
    figures: list[Path]
    computed: list[str]
    skipped: list[str]
    seconds: float
    estimate: float


def identity(cfg: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in cfg.items() if k not in NOT_IDENTITY}


def check_identity(saved: dict[str, Any], cfg: TrainConfig, where: Path) -> None:
    """Refuse to reuse a cell made with other settings (another budget, device or version)."""
    want, have = identity(cfg.to_dict()), identity(TrainConfig.from_dict(saved).to_dict())
    diff = sorted(k for k in want if want[k] != have.get(k))
    if diff:
        shown = ", ".join(f"{k}={have.get(k)!r} (now {want[k]!r})" for k in diff[:4])
        raise ValueError(f"{where} was made with other settings: {shown}; use another --out or delete that folder")


def final_accuracies(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The last epoch's test accuracies (stage 2 freezes perception, so its random-walk accuracy
    is the end of stage 1's) and the total training time."""
    last = rows[-1] if rows else {}
    return {
        "walk": last.get("test_uniform"),
        "greedy": last.get("test_greedy"),
        "sample": last.get("test_sample"),
        "epochs": len(rows),
        "train_seconds": sum(r.get("train_seconds", 0.0) for r in rows),
    }


def write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)


def summary(result: dict[str, Any]) -> str:
    parts = [f"{label} {100 * result[key]:.2f}%" for key, label in (("walk", "walk"), ("greedy", "policy"), ("accuracy", "accuracy"))
             if isinstance(result.get(key), float)]
    return ", ".join(parts)


def train_agents(ctx: Context, cell: Cell, cfg: TrainConfig) -> dict[str, Any]:
    folder = Path(cfg.out)
    resume = (folder / "last.pt").exists()

    def report(row: dict[str, Any]) -> None:
        accs = ", ".join(f"{k[5:]} {100 * v:.2f}%" for k, v in row.items() if k.startswith("test_"))
        ctx.log(f"  {cell.name} epoch {row['epoch']}/{cfg.epochs} (stage {row['stage']}) {row['images_per_s']:.0f} img/s, {accs}")

    run = prepare(cfg, ctx.train_set, ctx.test_set)
    train(cfg, resume=resume, run=run, on_epoch=report, plot=ctx.budget.cell_figures)
    result = final_accuracies(metrics.read(folder / "metrics.jsonl"))
    if cell.measure:
        result.update(cell.measure(run, ctx))
    return result


def run_cell(ctx: Context, cell: Cell, index: int, total: int) -> dict[str, Any]:
    """The cell's result: read back when done, else trained (resuming) and recorded."""
    folder = ctx.cell_dir(cell.name)
    done = folder / RESULT
    cfg = replace(cell.cfg, out=str(folder), device=ctx.device, threads=ctx.threads, data_dir=ctx.data_dir, progress=False)
    where = f"{index + 1}/{total} {cell.name}"
    if done.exists():
        result = json.loads(done.read_text())
        check_identity(result["config"], cfg, done)
        ctx.skipped.append(cell.name)
        ctx.log(f"{where}: done before ({summary(result)})")
        return result
    folder.mkdir(parents=True, exist_ok=True)
    last = folder / "last.pt"
    if last.exists():  # an interrupted cell: it resumes, so it must be the same run
        check_identity(checkpoint.load(last)["config"], cfg, last)
        ctx.log(f"{where}: resuming from {last}")
    ctx.log(f"{where}: training (estimate {cost.minutes(cell.seconds())})")
    start = time.perf_counter()
    result = cell.fit(ctx, cfg) if cell.fit else train_agents(ctx, cell, cfg)
    result["config"] = cfg.to_dict()
    result["seconds"] = time.perf_counter() - start
    write_json(done, result)
    ctx.computed.append(cell.name)
    ctx.log(f"{where}: done in {result['seconds']:.0f} s ({summary(result)})")
    return result


_worker: Context | None = None


def _start_worker(name: str, plan: Budget, out: Path, device: str, threads: int, data_dir: str) -> None:
    """Worker initializer: its own data and Context, so only a cell index crosses the pipe."""
    global _worker
    from deploy.experiments import get

    if threads > 0:
        torch.set_num_threads(threads)
    dataset = get(name).cells(plan)[0].cfg.dataset
    _worker = Context(name, plan, out, load_dataset(dataset, True, data_dir or None),
                      load_dataset(dataset, False, data_dir or None), device, threads, data_dir)


def _run_in_worker(index: int) -> str:
    from deploy.experiments import get

    assert _worker is not None, "worker not initialised"
    cells = get(_worker.name).cells(_worker.budget)
    run_cell(_worker, cells[index], index, len(cells))
    return cells[index].name


def run_parallel(name: str, plan: Budget, out: Path, device: str, threads: int, data_dir: str,
                 pending: list[int], jobs: int) -> list[str]:
    """Train the `pending` cells in `jobs` spawned processes; the names of the cells they finished.
    A failing cell stops the experiment with its error, as in the sequential loop; cells that
    finished stay done, and the interrupted ones resume on the next run."""
    workers = min(jobs, len(pending))
    print(f"[{name}] {len(pending)} cells to train in {workers} processes", file=sys.stderr, flush=True)
    spawn = multiprocessing.get_context("spawn")  # fork would copy torch's thread pools
    with ProcessPoolExecutor(max_workers=workers, mp_context=spawn, initializer=_start_worker,
                             initargs=(name, plan, out, device, threads, data_dir)) as pool:
        return list(pool.map(_run_in_worker, pending))


def machine(device: str) -> dict[str, Any]:
    info = {"platform": platform.platform(), "cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
            "torch": torch.__version__, "device": device, "threads": torch.get_num_threads()}
    if device.startswith("cuda") and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(device)
    return info


def default_out(name: str, budget: str) -> Path:
    return Path("runs") / "experiments" / f"{name}-{budget}"


def resolve_budget(module: Any, budget: str | Budget) -> Budget:
    if isinstance(budget, Budget):
        return budget
    if budget not in module.BUDGETS:
        raise ValueError(f"unknown budget {budget!r}; choose one of {', '.join(module.BUDGETS)}")
    return module.BUDGETS[budget]


def estimate(name: str, budget: str | Budget = "quick") -> float:
    """Estimated seconds of the whole experiment on one CPU core (cost.py's model)."""
    from deploy.experiments import get

    module = get(name)
    return sum(c.seconds() for c in module.cells(resolve_budget(module, budget)))


def run_experiment(
    name: str,
    budget: str | Budget = "quick",
    out: str | Path | None = None,
    device: str = "cpu",
    threads: int = 1,
    data_dir: str = "",
    train_set: ImageSet | None = None,
    test_set: ImageSet | None = None,
    jobs: int = 1,
) -> Outcome:
    """Run (or finish) experiment `name` into `out`; the data sets may be passed in preloaded.
    `jobs` > 1 trains pending cells in that many processes (they load the data themselves)."""
    from deploy.experiments import get

    module = get(name)
    plan = resolve_budget(module, budget)
    out = Path(out) if out else default_out(name, plan.name)
    out.mkdir(parents=True, exist_ok=True)
    if threads > 0:
        torch.set_num_threads(threads)
    cells = module.cells(plan)
    dataset = cells[0].cfg.dataset
    if train_set is None:
        train_set = load_dataset(dataset, True, data_dir or None)
    if test_set is None:
        test_set = load_dataset(dataset, False, data_dir or None)
    ctx = Context(name, plan, out, train_set, test_set, device, threads, data_dir)
    total = sum(c.seconds() for c in cells)
    ctx.log(f"{module.TITLE}: {len(cells)} cells, budget {plan.name}, estimate {cost.minutes(total)} on one CPU core -> {out}")
    start = time.perf_counter()
    pending = [i for i, c in enumerate(cells) if not (ctx.cell_dir(c.name) / RESULT).exists()]
    if jobs > 1 and len(pending) > 1:
        ctx.computed.extend(run_parallel(name, plan, out, device, threads, data_dir, pending, jobs))
    results = {}
    for i, cell in enumerate(cells):
        if cell.name in ctx.computed:  # trained by a worker just now: read its result back
            results[cell.name] = json.loads((ctx.cell_dir(cell.name) / RESULT).read_text())
        else:
            results[cell.name] = run_cell(ctx, cell, i, len(cells))
    report = module.report(ctx, results)
    paths = tables.write(report.table, out)
    seconds = time.perf_counter() - start
    write_json(out / "experiment.json", {
        "experiment": name, "title": module.TITLE, "budget": plan.to_dict(), "estimate_seconds": total,
        "seconds_this_invocation": seconds, "computed": ctx.computed, "skipped": ctx.skipped,
        "cells": [c.name for c in cells], "table": [p.name for p in paths], "figures": [p.name for p in report.figures],
        "machine": machine(device),
    })
    ctx.log(f"results: {paths[0]} ({seconds:.0f} s; {len(ctx.computed)} cells computed, {len(ctx.skipped)} done before)")
    return Outcome(out, paths, report.figures, ctx.computed, ctx.skipped, seconds, total)
