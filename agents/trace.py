"""The per-step trace an agent publishes for a few episodes of each batch, so that a watcher
(`maic watch`) can draw the windows moving, the class scores changing and the graph.

It reads what agents/episode.py's loop already computed (pose, action, cell state) and publishes
rows 0..count−1 of the batch; the class scores are `predict` on those rows' cell state. The step's
tensors are only indexed, never written, so tracing cannot change what the step computes. Step 0 also carries
the traced images' pixels as uint8, so a watcher needs no `episodes` payload (about 200 KB a batch)
and no dataset. The agent traces a batch only while someone subscribes to its trace key (Zenoh's
matching status, checked when the batch starts), so an unwatched swarm pays nothing.
docs/WIRE.md has the `trace` schema.
"""
from __future__ import annotations

from typing import Callable

import torch

from agents import step as agent_step
from agents.net import AgentNet
from bus import wire

Publish = Callable[..., None]  # BusNode.publish("trace", **fields)


def traced_rows(rows: int, count: int) -> torch.Tensor:
    """The rows a batch of `rows` episodes traces: the first `count` (all if fewer)."""
    return torch.arange(min(max(count, 0), rows))


def tracer(net: AgentNet, ep: dict, ins: list[int], count: int, publish: Publish
           ) -> Callable[[int, torch.Tensor, torch.Tensor | None, agent_step.AgentState], None] | None:
    """The `trace` callback of run_episodes for the batch `ep`, or None when `count` is 0."""
    poses0 = ep["poses0"]
    B, R = poses0.shape[0], poses0.shape[1]
    rows = traced_rows(B * R, count)
    if len(rows) == 0:
        return None
    image = rows // R
    images = ep["images"]
    pixels = (images[image].clamp(0, 1) * 255).round().to(torch.uint8)
    none = pixels[:0]
    ids = ep["image_ids"][image]
    ins_t = torch.tensor(list(ins), dtype=torch.long)
    no_move = torch.full((len(rows),), -1, dtype=torch.long)
    enc = wire.encode_tensor  # the fields every step repeats are encoded once per batch
    fixed = dict(batch=ep["batch"], horizon=ep["horizon"], window=ep["window"], rows=enc(rows), image=enc(image),
                 image_ids=enc(ids), ins=enc(ins_t))
    pixels, none, no_move = enc(pixels), enc(none), enc(no_move)

    def trace(t: int, pose: torch.Tensor, action: torch.Tensor | None, state: agent_step.AgentState) -> None:
        scores = agent_step.predict(net, state._replace(c=state.c[rows])).float()  # predict reads the cell state only
        act = action[rows] if action is not None else no_move
        publish("trace", step=t, pose=pose[rows], action=act, scores=scores, pixels=pixels if t == 0 else none, **fixed)

    return trace
