"""The small swarm training that the chaos tests disturb (tests/test_chaos.py, tests/test_netns.py).

Both compare a disturbed run with this one undisturbed, run once per session (the `undisturbed`
fixture of tests/conftest.py).
"""
from __future__ import annotations

# 2 agents at f=8, 2 epochs of 48 batches (96 updates), a checkpoint every 5: ~8 s of training here (2026-12-25;
# 1,536 images were ~4 s, too short for the chaos tests to land a kill on every role)
ARGS = ["--agents", "2", "--graph", "complete", "--window", "8", "--train-subset", "3072", "--test-subset", "64",
        "--epochs-walk", "1", "--epochs-policy", "1", "--rollouts", "2", "--lr", "0.003", "--lr-policy", "0.003",
        "--reward", "ce", "--threads", "1", "--checkpoint-every", "5"]
UPDATES = 2 * 3072 // 64
