"""Headless Chromium driven over the DevTools protocol with aiohttp's WebSocket client (no new
dependency): open a page, evaluate JavaScript, take a screenshot. Used by tests/test_watch.py."""
from __future__ import annotations

import asyncio
import base64
import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
from typing import Any

CHROMIUM = ("chromium", "chromium-browser", "google-chrome")


def find() -> str | None:
    return next((p for p in map(shutil.which, CHROMIUM) if p), None)


class Browser:
    """`async with Browser(url) as b: await b.eval("1+1")`: one headless Chromium showing `url`."""

    def __init__(self, url: str, width: int = 1400, height: int = 1240):
        self.url, self.size = url, (width, height)
        self._ids = itertools.count(1)

    async def __aenter__(self) -> "Browser":
        import aiohttp

        self._profile = tempfile.mkdtemp(prefix="maic-chromium-")
        self._stderr = open(f"{self._profile}/stderr", "w")
        self.proc = subprocess.Popen(
            [find(), "--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-extensions",
             "--remote-debugging-address=127.0.0.1", "--remote-debugging-port=0", f"--user-data-dir={self._profile}",
             f"--window-size={self.size[0]},{self.size[1]}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=self._stderr, start_new_session=True)
        port = await asyncio.get_running_loop().run_in_executor(None, self._port)
        self.http = aiohttp.ClientSession()
        async with self.http.get(f"http://127.0.0.1:{port}/json/list") as r:
            page = next(t for t in await r.json() if t["type"] == "page")
        self.ws = await self.http.ws_connect(page["webSocketDebuggerUrl"], max_msg_size=0)
        await self.call("Page.enable")
        await self.call("Page.navigate", url=self.url)
        return self

    def _port(self) -> int:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and self.proc.poll() is None:  # stderr goes to a file: a pipe could fill
            with open(f"{self._profile}/stderr") as fh:
                m = re.search(r"DevTools listening on ws://[^:]+:(\d+)/", fh.read())
            if m:
                return int(m.group(1))
            time.sleep(0.1)
        raise RuntimeError("chromium did not say where its DevTools listen")

    async def call(self, method: str, **params: Any) -> dict:
        i = next(self._ids)
        await self.ws.send_str(json.dumps({"id": i, "method": method, "params": params}))
        while True:
            msg = json.loads((await self.ws.receive()).data)
            if msg.get("id") == i:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg["result"]

    async def eval(self, expression: str) -> Any:
        out = await self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        if "exceptionDetails" in out:
            raise RuntimeError(f"{expression}: {out['exceptionDetails']}")
        return out["result"].get("value")

    async def wait_for(self, expression: str, timeout: float = 60.0) -> Any:
        deadline = time.monotonic() + timeout
        guarded = f"(() => {{ try {{ return ({expression}); }} catch (e) {{ return null; }} }})()"  # the page may not be loaded yet
        while time.monotonic() < deadline:
            value = await self.eval(guarded)
            if value:
                return value
            await asyncio.sleep(0.2)
        raise AssertionError(f"the page never made {expression!r} true within {timeout} s")

    async def screenshot(self) -> bytes:
        return base64.b64decode((await self.call("Page.captureScreenshot", format="png"))["data"])

    async def __aexit__(self, *exc) -> None:
        try:
            await self.ws.close()
            await self.http.close()
        finally:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
            self._remove_profile()

    def _remove_profile(self) -> None:
        """Chromium's helpers (renderer, crashpad) can outlive the browser process and still write into
        the profile: end its whole process group first, then remove the folder, retrying while they go."""
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self._stderr.close()
        for _ in range(50):
            try:
                shutil.rmtree(self._profile)
                return
            except FileNotFoundError:
                return
            except OSError:
                time.sleep(0.1)
        shutil.rmtree(self._profile, ignore_errors=True)
