"""learner/launch.py: `maic train --nproc P`'s parent starts P processes of one group and waits, without torch."""
from __future__ import annotations

import ast
import os
import time

import pytest

from learner.launch import ProcessFailed, launch
from support import launch_targets


def test_each_process_gets_its_rank_and_one_rendezvous(tmp_path):
    launch(3, launch_targets.write_rank, str(tmp_path))
    seen = [(tmp_path / f"rank{r}").read_text() for r in range(3)]
    envs = [ast.literal_eval(s.rsplit(" ", 1)[0]) for s in seen]
    assert [e["RANK"] for e in envs] == ["0", "1", "2"] == [e["LOCAL_RANK"] for e in envs]
    assert {e["WORLD_SIZE"] for e in envs} == {"3"} and len({e["MASTER_PORT"] for e in envs}) == 1
    assert {e["MASTER_ADDR"] for e in envs} == {"127.0.0.1"}
    assert all(s.endswith("False") for s in seen)  # the launcher made no process import torch


def test_one_failing_process_stops_the_others_and_is_named(tmp_path):
    start = time.monotonic()
    with pytest.raises(ProcessFailed, match="process 1 of 3 exited with 1"):
        launch(3, launch_targets.fail_on_rank_one, str(tmp_path))
    assert time.monotonic() - start < 30  # not the survivors' minute
    pids = [int((tmp_path / f"started{r}").read_text()) for r in (0, 2) if (tmp_path / f"started{r}").exists()]
    for pid in pids:  # stopped, and reaped
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert not (tmp_path / "not_stopped").exists()
