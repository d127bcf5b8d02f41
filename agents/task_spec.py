"""What one task is, all but its images: the knobs of the env family, written once.

agents/world_env.py (the world only: it reads the agents, window, stride, horizon and layout),
agents/task.py (the paper's task and its TaskCore) and agents/env.py (the PettingZoo and vector
constructors) each take a TaskSpec whole, or its fields as keywords (`TaskSpec.of`), so a new knob is
one field here and not a parameter threaded through five signatures.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

from agents.graph import Graph


@dataclass(frozen=True)
class TaskSpec:
    n_agents: int = 2  # N (`agents=` in parallel_env and vector_env)
    window: int = 4  # f
    stride: int = 0  # f_m, the pixels of one move; 0 = the window
    horizon: int = 7  # T: observations per episode in the task; moves per episode in the world env
    layout: str = "inner"  # initial poses (agents/world.py's layouts)
    graph: str | Graph = "complete"  # who hears whom (the task's messages)
    message_size: int = 12  # n_m; 0 = no message channel
    reward: str = "correct"  # the task's shared reward (agents/task.py's REWARDS)
    vote: str | None = None  # "discrete" or "scores"; None: the reward's natural one
    classes: int | None = None  # M; None: 1 + the largest label

    @classmethod
    def of(cls, spec: "TaskSpec | None" = None, **changes: Any) -> "TaskSpec":
        """`spec` (default: the defaults) with `changes`; `agents` is parallel_env's name for n_agents.
        TypeError naming the knob when one is not a field."""
        if "agents" in changes:
            changes["n_agents"] = changes.pop("agents")
        unknown = sorted(set(changes) - {f.name for f in fields(cls)})
        if unknown:
            raise TypeError(f"unknown task option(s) {', '.join(unknown)}; the options are "
                            f"{', '.join(f.name for f in fields(cls))}")
        return replace(spec or cls(), **changes)
