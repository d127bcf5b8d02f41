"""What `maic watch` shows, built from the payloads a receive-only session hears; plain JSON for the page.

`digest` turns a decoded payload into the few plain numbers the page needs (on Zenoh's thread:
tensors become lists there); `WatchState.apply` folds them in on the server's asyncio loop and
queues events for the browsers; `flush` hands the queued events out at most every tick, so a fast
swarm is coalesced: message counts (from the traced batches' steps) are summed per agent, and an
episode batch is shown (all its
traced steps, consensus rounds and final classes at once, which the page then animates step by
step) at most once every `every` seconds, when the world's outcome says the batch is over.
"""
from __future__ import annotations

import base64
import time
from collections import deque
from typing import Any, Callable

import numpy as np

SERIES = 2000  # points kept per time series
ROUNDS = 400  # consensus rounds kept per agent and batch (the first ones; later ones are at the tolerance)
BATCHES = 16  # batches whose traces are kept while they run


def softmax(scores) -> np.ndarray:
    """The class probabilities of each row of `scores` (float32, as torch.softmax gives them)."""
    x = np.asarray(scores, dtype=np.float32)
    if not x.size:  # no rows (max of nothing is undefined)
        return x
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def digest(kind: str, msg: dict) -> dict[str, Any]:
    """The plain fields of a decoded payload that the page needs (Zenoh's thread; no shared state)."""
    i = msg["sender"]
    if kind == "trace":
        out = {"agent": i, "batch": msg["batch"], "step": msg["step"], "horizon": msg["horizon"], "window": msg["window"],
               "rows": msg["rows"].tolist(), "image": msg["image"].tolist(), "image_ids": msg["image_ids"].tolist(),
               "pose": msg["pose"].tolist(), "action": msg["action"].tolist(),
               "scores": softmax(msg["scores"]).tolist(), "ins": msg["ins"].tolist()}
        px = np.asarray(msg["pixels"])
        if px.shape[0]:
            out["pixels"] = {"shape": list(px.shape), "data": base64.b64encode(np.ascontiguousarray(px).tobytes()).decode()}
        return out
    if kind == "rounds":
        return {"agent": i, "batch": msg["batch"], "ratios": np.asarray(msg["ratio"][:ROUNDS])}
    if kind == "result":
        return {"agent": i, "batch": msg["batch"], "classes": msg["classes"].tolist(), "error": msg["error"],
                "rounds": msg["rounds"]}
    if kind == "outcome":
        return {"batch": msg["batch"], "ok": msg["ok"], "labels": msg["labels"].tolist(),
                "predicted": msg["predicted"].tolist()}
    if kind == "status":
        return {k: msg[k] for k in ("version", "batch", "epoch", "stage", "updates", "loss", "reward", "staleness", "note")}
    if kind == "control":
        return {"batch": msg["batch"], "command": msg["command"], "reason": msg["reason"]}
    raise ValueError(kind)


class Batch:
    """What arrived of one episode batch: traces per agent and step, consensus spreads, classes."""

    def __init__(self) -> None:
        self.traces: dict[int, dict[int, dict]] = {}
        self.ratios: dict[int, dict[int, Any]] = {}  # agent -> round -> ratio estimates (rows, M)
        self.classes: dict[int, list[int]] = {}
        self.labels: list[int] = []  # the world's outcome: labels of the batch's images
        self.rollouts = 1

    def complete(self) -> bool:
        """Every tracing agent's every step, and the pixels (step 0) of at least one."""
        if not self.traces:
            return False
        steps = [set(s) for s in self.traces.values()]
        T = next(iter(next(iter(self.traces.values())).values()))["horizon"]
        return all(s == set(range(T)) for s in steps) and any("pixels" in s[0] for s in self.traces.values())

    def episode(self, batch: int, labels: list[int], rollouts: int) -> dict[str, Any]:
        """The `episode` event: per agent the traced rows' poses, actions and scores over the steps."""
        first = next(iter(self.traces.values()))
        head = first[0]
        pixels = next(s[0]["pixels"] for s in self.traces.values() if "pixels" in s[0])
        agents = {}
        for i, steps in sorted(self.traces.items()):
            order = [steps[t] for t in sorted(steps)]
            rows = range(len(head["rows"]))
            cls = self.classes.get(i)
            agents[str(i)] = {
                "poses": [[s["pose"][r] for s in order] for r in rows],
                "actions": [[s["action"][r] for s in order] for r in rows],
                "scores": [[s["scores"][r] for s in order] for r in rows],
                "classes": [cls[row] for row in head["rows"]] if cls else None,
                "rounds": len(self.ratios.get(i, {})),
            }
        image_labels = [labels[im] if im < len(labels) else -1 for im in head["image"]]
        return {"type": "episode", "batch": batch, "horizon": head["horizon"], "window": head["window"],
                "rows": head["rows"], "image": head["image"], "image_ids": head["image_ids"], "labels": image_labels,
                "pixels": pixels, "agents": agents, "rollouts": rollouts, "consensus": self.spread(len(head["rows"]))}

    def spread(self, rows: int) -> list[list[float]]:
        """[round, max over the traced rows and classes of (max − min over agents of the ratio estimate)]
        for every round all agents' payloads came for."""
        if not self.ratios:
            return []
        common = set.intersection(*(set(r) for r in self.ratios.values()))
        out = []
        for k in sorted(common):
            est = np.stack([r[k][:rows] for r in self.ratios.values()])
            out.append([k, float((est.max(0) - est.min(0)).max()) if est.size else 0.0])
        return out


class WatchState:
    """The run as the page sees it; every method runs on the server's loop (one thread)."""

    def __init__(self, run: str, every: float = 2.0, clock: Callable[[], float] = time.time):
        self.run, self.every, self.clock = run, every, clock
        self.edges: set[tuple[int, int]] = set()
        self.agents: set[int] = set()
        self.batches: dict[int, Batch] = {}
        self.last_outcome = -1  # batch ids rise within a run: one that goes back is a restarted world
        self.shown: dict | None = None
        self.shown_at = -1e9
        self.correct = self.episodes = 0
        self.rates: deque[tuple[float, int]] = deque(maxlen=256)
        self.accuracy: deque[dict] = deque(maxlen=SERIES)
        self.learner: deque[dict] = deque(maxlen=SERIES)
        self.alive: dict[str, dict] = {}
        self.restarts = 0
        self.counts: dict[int, int] = {}
        self.events: list[dict] = []
        self.ready: list[int] = []  # batches whose outcome came, to show at the next flush

    # ----------------------------------------------------------------------------- payloads

    def apply(self, kind: str, d: dict[str, Any]) -> None:
        getattr(self, f"_on_{kind}")(d)

    def _batch(self, b: int) -> Batch:
        if b not in self.batches:
            if len(self.batches) >= BATCHES and b < min(self.batches):
                return Batch()  # older than every batch kept: a late payload, not shown
            self.batches[b] = Batch()
            for old in sorted(self.batches)[:-BATCHES]:
                del self.batches[old]
        return self.batches[b]

    def _restart(self) -> None:
        self.restarts += 1
        self.batches.clear()
        self.last_outcome = -1
        self.correct = self.episodes = 0
        self.rates.clear()
        self.ready = []
        self.events.append({"type": "restart", "t": self.clock(), "restarts": self.restarts})

    def _on_trace(self, d: dict) -> None:
        self._batch(d["batch"]).traces.setdefault(d["agent"], {})[d["step"]] = d
        self.agents.add(d["agent"])
        if d["step"] < d["horizon"] - 1:  # the agent sent its step message: its out-edges light up
            self.counts[d["agent"]] = self.counts.get(d["agent"], 0) + 1
        edges = {(j, d["agent"]) for j in d["ins"]}
        if not edges <= self.edges:
            self.edges |= edges
            self.events.append(self.graph())

    def _on_rounds(self, d: dict) -> None:
        self._batch(d["batch"]).ratios[d["agent"]] = dict(enumerate(d["ratios"]))

    def _on_result(self, d: dict) -> None:
        if not d["error"]:
            self._batch(d["batch"]).classes[d["agent"]] = d["classes"]

    def _on_outcome(self, d: dict) -> None:
        now = self.clock()
        b = d["batch"]
        if b <= self.last_outcome:
            self._restart()
        self.last_outcome = b
        if not d["ok"]:
            self.events.append({"type": "failed", "batch": b, "t": now})
            return
        labels, pred = d["labels"], d["predicted"]
        rollouts = len(pred) // len(labels) if labels else 1
        hits = sum(int(p == labels[r // rollouts]) for r, p in enumerate(pred)) if labels else 0
        self.correct += hits
        self.episodes += len(pred)
        self.rates.append((now, len(pred)))
        recent = [(t, n) for t, n in self.rates if t >= now - 10]
        span = recent[-1][0] - recent[0][0] if len(recent) > 1 else 0.0
        rate = sum(n for _, n in recent[1:]) / span if span > 0 else 0.0
        point = {"type": "outcome", "batch": b, "t": now, "accuracy": self.correct / max(self.episodes, 1),
                 "batch_accuracy": hits / max(len(pred), 1), "episodes": self.episodes, "eps": rate}
        self.accuracy.append(point)
        self.events.append(point)
        if b in self.batches:
            self.batches[b].labels, self.batches[b].rollouts = labels, rollouts
            self.ready.append(b)

    def _on_status(self, d: dict) -> None:
        point = {"type": "status", "t": self.clock(), **d}
        self.learner.append(point)
        self.events.append(point)

    def _on_control(self, d: dict) -> None:
        self.events.append({"type": "control", "t": self.clock(), **d})

    def on_alive(self, role: str, i: int, alive: bool) -> None:
        name = f"{role} {i}"
        now = self.clock()
        entry = self.alive.setdefault(name, {"type": "alive", "name": name, "role": role, "i": i, "alive": False,
                                             "deaths": 0, "since": now, "died_at": None})
        if alive == entry["alive"]:
            return
        entry["alive"], entry["since"] = alive, now
        if not alive:
            entry["deaths"] += 1
            entry["died_at"] = now
        self.events.append(dict(entry))
        if alive and role == "world" and entry["deaths"]:  # a new world: a new run of batch ids
            self._restart()

    # ----------------------------------------------------------------------------- the page

    def graph(self) -> dict:
        n = max([i + 1 for e in self.edges for i in e] + [i + 1 for i in self.agents] + [0])
        return {"type": "graph", "n": n, "edges": sorted([list(e) for e in self.edges])}

    def flush(self) -> list[dict]:
        """The events queued since the last flush, coalesced; called every tick by the server."""
        out, self.events = self.events, []
        if self.counts:
            out.append({"type": "msgs", "counts": {str(k): v for k, v in self.counts.items()}})
            self.counts = {}
        now = self.clock()
        if self.ready and now - self.shown_at >= self.every:
            for b in reversed(self.ready):
                batch = self.batches.get(b)
                if batch is not None and batch.complete():
                    self.shown = batch.episode(b, batch.labels, batch.rollouts)
                    self.shown["t"] = now
                    self.shown_at = now
                    out.append(self.shown)
                    # older ones are passed over; a newer one may still be waiting for its last traces (they
                    # travel DROP and batched, and an outcome can overtake them: exact consensus ends in a round)
                    self.ready = [x for x in self.ready if x > b]
                    break
        if len(self.ready) > BATCHES:
            self.ready = self.ready[-BATCHES:]
        return out

    def snapshot(self) -> list[dict]:
        """Everything a page that just connected needs, as events."""
        out: list[dict] = [{"type": "hello", "run": self.run, "t": self.clock(), "restarts": self.restarts}, self.graph()]
        out += [dict(a) for a in self.alive.values()]
        out += list(self.accuracy)[-500:] + list(self.learner)[-500:]
        if self.shown is not None:
            out.append(self.shown)
        return out
