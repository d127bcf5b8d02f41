"""The small swarm training that the chaos tests disturb (tests/test_chaos.py, tests/test_netns.py).

Both compare a disturbed run with this one undisturbed, run once per session (the `undisturbed`
fixture of tests/conftest.py).
"""
from __future__ import annotations

# 2 agents at f=8, 2 epochs of 24 batches (48 updates), a checkpoint every 5: ~4 s of training here (2026-12-25)
ARGS = ["--agents", "2", "--graph", "complete", "--window", "8", "--train-subset", "1536", "--test-subset", "64",
        "--epochs-walk", "1", "--epochs-policy", "1", "--rollouts", "2", "--lr", "0.003", "--lr-policy", "0.003",
        "--reward", "ce", "--threads", "1", "--checkpoint-every", "5"]
UPDATES = 2 * 1536 // 64
