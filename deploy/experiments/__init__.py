"""`maic experiment NAME`: the paper's experiments (and a few it does not show), resumable.

Each experiment is one module with TITLE, BUDGETS (smoke, quick, paper), cells(budget) -> the
training runs, and report(ctx, results) -> figures and a results table; runner.py runs them.
docs/EXPERIMENTS.md describes each one.
"""
from __future__ import annotations

from importlib import import_module
from types import ModuleType

# experiment name -> module in this package
MODULES = {
    "sweep": "sweep",
    "baselines": "baselines",
    "communication": "communication",
    "agents": "agent_count",
    "messages": "messages",
    "generalization": "generalization",
}
EXPERIMENTS = tuple(MODULES)


def get(name: str) -> ModuleType:
    if name not in MODULES:
        raise ValueError(f"unknown experiment {name!r}; choose one of {', '.join(EXPERIMENTS)}")
    return import_module(f"deploy.experiments.{MODULES[name]}")
