"""`maic watch` in a real browser (headless Chromium over the DevTools protocol, tests/support/cdp.py).

A watcher started before the swarm, two swarms one after the other on the same hub (a restart):
the page draws, for an episode batch of each, exactly the poses the agents published on the bus,
shows the graph of the graph file, marks the processes that died and came back, and its
screenshot is not blank. Skipped, with the reason, where Chromium or aiohttp is missing.
"""
from __future__ import annotations

import asyncio
import io
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from bus import keys, wire
from bus.session import BusConfig, close_session, free_port, open_session

pytest.importorskip("aiohttp", reason="maic watch needs aiohttp (pip install 'maic[watch]')")
from support import cdp  # noqa: E402 - after the skip: it drives Chromium with aiohttp
from support.swarm import Swarm, read_predictions, vectorized  # noqa: E402
from support.watch_probe import poll_state  # noqa: E402
if cdp.find() is None:
    pytest.skip("no chromium on PATH (Debian: apt-get install chromium; .ci/run installs it)", allow_module_level=True)

pytestmark = pytest.mark.slow  # a watcher, Chromium and two swarms

RUN = "watched"
EDGES = [(0, 1), (1, 2), (2, 0), (0, 2)]  # src -> dst: dst hears src


class Traces:
    """What the agents published on agent/*/trace, as a plain subscriber sees it."""

    def __init__(self, hub: str):
        self.lock = threading.Lock()
        self.poses: dict[tuple[int, int, int], list] = {}  # (batch, agent, step) -> poses of the traced rows
        self.drops = wire.Drops("test")
        # it opens before the swarm's hub is up, and must hear the first swarm from its start: bus/session.py's
        # CONNECT_RETRY (with Zenoh's default retry, 1, 2, 4 s, it first reached the hub after that swarm's end)
        self.session = open_session(BusConfig(hub=hub))
        self.sub = self.session.declare_subscriber(keys.agent_all(RUN, "trace"),
                                                   wire.listener("trace", RUN, self.drops, self._on, keys.sender_of))

    def _on(self, msg: dict) -> None:
        with self.lock:
            self.poses[(msg["batch"], msg["sender"], msg["step"])] = msg["pose"].tolist()

    def clear(self) -> None:
        with self.lock:
            self.poses.clear()

    def of(self, batch: int, agent: int, horizon: int) -> dict[int, list]:
        """{step: [row] = [y, x]} of the steps this subscriber received (a trace is published with congestion
        control DROP: a slow subscriber, this busy test process, may lose some)."""
        with self.lock:
            return {t: self.poses[(batch, agent, t)] for t in range(horizon) if (batch, agent, t) in self.poses}


def eval_args(hub: str, graph: Path, *extra: str) -> tuple[str, ...]:
    """The flags of a watched 3-agent evaluation on `hub` (started by the `swarm` fixture)."""
    return ("--eval", "mnist-f4t7", "--agents", "3", "--graph", str(graph), "--test-subset", "960", "--episodes", "32",
            "--hub", hub, "--run", RUN, *extra)


def finished(s: Swarm) -> str:
    """Wait for `s` to end (it must exit 0); its stderr."""
    assert s.finish(timeout=180) == 0, s.text()
    return s.text()


async def drawn_episode(page, after: float) -> dict:
    """The episode the page finished animating, shown after `after` (the watcher's clock)."""
    try:
        return await page.wait_for(f"""(() => {{ const e = maicState.episode, d = maicState.drawn;
        return e && e.t > {after} && d.step === e.horizon - 1 && d.batch === e.batch
          ? {{batch: e.batch, horizon: e.horizon, poses: d.poses, edges: maicState.graph.edges,
              alive: maicState.alive, restarts: maicState.restarts}} : null; }})()""", timeout=60)
    except AssertionError:
        seen = await page.eval("JSON.stringify({outcomes: maicState.outcomes.length, episode: maicState.episode && "
                               "maicState.episode.batch, drawn: maicState.drawn, events: maicState.events})")
        raise AssertionError(f"no episode drawn after {after}; the page holds {seen}") from None


def check_against_bus(shown: dict, traces: Traces) -> None:
    """Every agent's drawn path is the one on the bus at every step this test received (at least one: traces
    are dropped under congestion, so a busy test process may miss some, and the last ones may reach this
    process's subscriber after the page has drawn them: it waits up to 10 s for all of them)."""
    assert set(shown["poses"]) == {"0", "1", "2"}
    horizon, deadline = shown["horizon"], time.monotonic() + 10.0
    while True:
        on_bus = {a: traces.of(shown["batch"], int(a), horizon) for a in shown["poses"]}
        if all(len(v) == horizon for v in on_bus.values()) or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    compared = 0
    for agent, steps in on_bus.items():
        for t, poses in steps.items():
            assert [row[t] for row in shown["poses"][agent]] == poses, f"agent {agent}, batch {shown['batch']}, step {t}"
            compared += 1
    assert compared, f"this test received no trace of batch {shown['batch']} within 10 s"
    assert sorted(map(tuple, shown["edges"])) == sorted(EDGES)


def test_the_page_draws_what_the_agents_publish_and_survives_a_restart(swarm, tmp_path, mnist_dir, test_set):
    hub, port = f"tcp/127.0.0.1:{free_port()}", free_port()
    graph = tmp_path / "g3.edgelist"
    graph.write_text("".join(f"{a} {b}\n" for a, b in EDGES))
    env = {**os.environ, "MAIC_DATA_DIR": str(mnist_dir)}
    watch = subprocess.Popen([sys.executable, "-m", "deploy.cli", "watch", "--hub", hub, "--run", RUN, "--port", str(port),
                              "--every", "0.3"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    traces = Traces(hub)
    try:
        assert watch.stdout.readline().strip() == f"http://127.0.0.1:{port}/"

        async def run() -> dict:
            async with cdp.Browser(f"http://127.0.0.1:{port}/") as page:
                await page.wait_for("maicState.connected")
                t0 = time.time()
                first_run = swarm(*eval_args(hub, graph, "--predictions", str(tmp_path / "pred.csv")))
                await asyncio.get_running_loop().run_in_executor(None, finished, first_run)
                first = await drawn_episode(page, t0)
                check_against_bus(first, traces)
                await page.wait_for("maicState.alive['world 0'] && !maicState.alive['world 0'].alive", 20)  # swarm 1 is over
                traces.clear()
                t1 = time.time()
                inner, stop, seen = free_port(), threading.Event(), {}  # swarm 2 also runs its own watcher (--watch)
                poller = threading.Thread(target=poll_state, args=(inner, stop, seen), daemon=True)
                poller.start()
                running = asyncio.get_running_loop().run_in_executor(
                    None, finished, swarm(*eval_args(hub, graph, "--watch", "--watch-port", str(inner))))
                second = await drawn_episode(page, t1)  # while swarm 2 runs
                png = await page.screenshot()
                err = await running
                stop.set()
                poller.join(5)
                assert f"watch at http://127.0.0.1:{inner}/" in err and seen.get("outcome", 0) > 0
                check_against_bus(second, traces)
                await page.wait_for("maicState.restarts >= 1", 20)
                await page.wait_for("[0, 1, 2].every(i => maicState.alive['agent ' + i].deaths === 2)", 20)  # after each run
                text = await page.eval("document.getElementById('alive').textContent")
                assert "died 2×" in text
                return {"png": png, "second": second}

        out = asyncio.run(run())
        maps = Path(f"/proc/{watch.pid}/maps").read_text()  # a watcher decodes to NumPy: torch is never loaded
        assert "libtorch" not in maps and "libc10" not in maps
    finally:
        close_session(traces.session)
        watch.terminate()
        _, err = watch.communicate(timeout=20)
    assert traces.drops.total == 0 and "dropped" not in err, err
    # watched and traced, the swarm still predicts exactly what the vectorized evaluator does
    from learner.models import resolve_model

    ev, *_ = vectorized(resolve_model("mnist-f4t7"), test_set, str(graph), 3, 960)
    assert read_predictions(tmp_path / "pred.csv")[1] == ev.predicted.tolist()
    shot = Path(os.environ.get("MAIC_WATCH_SCREENSHOT") or tmp_path / "watch.png")
    shot.write_bytes(out["png"])
    from PIL import Image, ImageStat

    img = Image.open(io.BytesIO(out["png"])).convert("RGB")
    assert img.size[0] >= 800 and len(img.getcolors(1 << 20) or []) > 50, "a blank screenshot"
    assert max(ImageStat.Stat(img).stddev) > 20, "a blank screenshot"
