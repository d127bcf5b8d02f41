"""What the tests share (imported as `support`: tests/ is on sys.path under pytest).

- support.swarm: `Swarm`, `maic swarm ...` in the background with its stderr lines and their arrival
  times; `alive(pid)`; `read_predictions(csv)`; `vectorized(...)`, the in-process evaluator a swarm is
  checked against. The fixtures built on them (`swarm`, the process-cleaning starter; `checkpoint`,
  one small trained checkpoint per session; `test_set`) are in tests/conftest.py.
- support.watch_probe: `poll_state`, GET /state.json of a running `maic watch` as a script would.
- support.cdp: headless Chromium over the DevTools protocol (needs aiohttp: import it after the skip).

No test module imports another test module; benchmarks import none of this (what they share with the
tests is in the product: agents/consensus_all.py).
"""
