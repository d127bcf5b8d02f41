"""What faults cost a swarm training that loses nothing: the same run undisturbed, under seeded SIGKILLs
of random processes, and SIGKILLed whole then resumed; the three must end with the same bits.

Per kill: `back_s`, from the kill to the line that says the swarm is whole again (the world's "agent
i is back", "the learner restarted at ...", a restarted world's "the learner is at ..."), and
`cost_per_kill_s` = (Σ back_s + batches run again × the undisturbed run's time per update) / kills,
a lower bound (it leaves out the batch a kill cut short and the rejoining after the token is
back); and what the kills cost as a whole: `train_lost_per_kill_s`, the training time (first to
last metrics row) beyond the undisturbed run's, per kill, and the same for the wall time. The
load of this shared machine changes between runs too, so compare runs made close together.

    MAIC_DATA_DIR=... nice python benchmarks/chaos.py [--preset issue] [--seed 0] [--kills 19] [--gap 3,9]

writes benchmarks/results/chaos.json: per run its wall time, the kills (time, victim), the batches run
again (the world's journal) and whether its digest (deploy/chaos.py: every tensor of last.pt, the
metrics rows' results, the per-update losses) equals the undisturbed run's; the time overhead per
kill; and the measured cost of the alternative, a durable checkpoint after every update (save +
fsync of last.pt, beside the undisturbed run's time per update).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deploy import chaos  # noqa: E402

PRESETS = {
    # the run (3 agents, 768 updates, 1,000 test images)
    "issue": ["--agents", "3", "--graph", "complete", "--window", "6", "--horizon", "5", "--rollouts", "2", "--epochs-walk", "2",
              "--epochs-policy", "1", "--train-subset", "16384", "--test-subset", "1000", "--reward", "ce", "--seed", "0",
              "--lr", "0.003", "--lr-policy", "0.003", "--threads", "1"],
    # a few minutes here: 3 agents, 192 updates
    "small": ["--agents", "3", "--graph", "complete", "--window", "6", "--horizon", "5", "--rollouts", "2", "--epochs-walk", "2",
              "--epochs-policy", "1", "--train-subset", "4096", "--test-subset", "1000", "--reward", "ce", "--seed", "0",
              "--lr", "0.003", "--lr-policy", "0.003", "--threads", "1"],
}


def save_cost(folder: Path, repeats: int = 20) -> dict[str, float]:
    """ms to write last.pt durably (learner/checkpoint.save: temporary file, fsync, rename, folder fsync)."""
    import torch

    from learner import checkpoint

    data = torch.load(folder / "last.pt", map_location="cpu", weights_only=True)
    times = []
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        for _ in range(repeats):
            t0 = time.perf_counter()
            checkpoint.save(Path(tmp) / "last.pt", {k: v for k, v in data.items() if k not in ("format", "version")},
                            keep_previous=True)
            times.append(time.perf_counter() - t0)
    return {"bytes": (folder / "last.pt").stat().st_size, "median_ms": 1e3 * statistics.median(times),
            "max_ms": 1e3 * max(times)}


def summarise(name: str, rep: chaos.Report, out: Path, reference: dict | None) -> dict:
    landed = [k for k in rep.kills if k.get("pid") is not None or k["victim"] == "everything"]
    row = {"run": name, "rc": rep.rc, "seconds": round(rep.seconds, 1), "train_seconds": round(rep.train_seconds, 1), "kills": rep.kills, "kills_landed": len(landed),
           "by_role": {r: sum(k["victim"].startswith(r) for k in landed) for r in ("world", "learner", "agent", "everything")},
           "recovery_s": {r: round(statistics.median(b), 2) for r in ("world", "learner", "agent", "everything")
                          if (b := [k["back_s"] for k in landed if k["victim"].startswith(r) and k.get("back_s") is not None])},
           "batches_rerun": rep.reruns, "rerun_mismatches": rep.mismatches, "world_starts": rep.world_starts,
           "leftover_processes": rep.leftovers}
    if rep.rc == 0:
        d = chaos.digest(out)
        row["updates"] = d["checkpoint"]["weights_version"]
        row["final_test_accuracy"] = d["rows"][-1]["test_greedy"]
        if reference is not None:
            diff = chaos.differences(reference, d)
            row["bit_identical"] = not diff
            row["differences"] = diff[:10]
    return row


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="small", choices=sorted(PRESETS))
    p.add_argument("--seed", type=int, default=0, help="the chaos driver's seed (kill times and victims)")
    p.add_argument("--kills", type=int, default=19)
    p.add_argument("--gap", default="3,9", help="seconds between kills: LOW,HIGH (default: the issue's 3,9)")
    p.add_argument("--roles", default="", help="victims (default: world, learner and every agent, shuffled in turn)")
    p.add_argument("--whole-swarm-at", type=float, default=20.0, help="the third run: SIGKILL everything T s into training")
    p.add_argument("--checkpoint-every", type=int, default=10)
    p.add_argument("--work", default="", help="folder for the runs (default: a temporary one)")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "chaos.json"))
    args = p.parse_args()
    swarm = PRESETS[args.preset] + ["--checkpoint-every", str(args.checkpoint_every)]
    agents = int(swarm[swarm.index("--agents") + 1])
    work = Path(args.work or tempfile.mkdtemp(prefix="maic-chaos-"))
    low, high = (float(x) for x in args.gap.split(","))
    roles = tuple(r.strip() for r in args.roles.split(",") if r.strip())
    rows = []
    t0 = time.time()
    rep = chaos.run(swarm, work / "undisturbed", timeout=3600, log=work / "undisturbed.log")
    rows.append(summarise("undisturbed", rep, work / "undisturbed", None))
    reference = chaos.digest(work / "undisturbed")
    print(json.dumps(rows[-1]), flush=True)
    plan = chaos.KillPlan(args.seed, args.kills, agents, (low, high), roles)
    rep = chaos.run(swarm, work / "chaos", plan, timeout=3600, log=work / "chaos.log")
    rows.append(summarise("chaos", rep, work / "chaos", reference))
    print(json.dumps(rows[-1]), flush=True)
    if args.whole_swarm_at > 0:
        rep = chaos.run(swarm, work / "whole", whole_swarm_at=args.whole_swarm_at, timeout=3600, log=work / "whole.log")
        rows.append(summarise("whole-swarm SIGKILL + --resume", rep, work / "whole", reference))
        print(json.dumps(rows[-1]), flush=True)
    base = rows[0]
    updates = base.get("updates", 0)
    per_update = base["train_seconds"] / max(updates, 1)
    for row in rows[1:]:
        if row["kills_landed"]:  # wall time (the machine's load changes between runs) and what a kill costs itself
            row["wall_overhead_per_kill_s"] = round((row["seconds"] - base["seconds"]) / row["kills_landed"], 2)
            backs = [k["back_s"] for k in row["kills"] if k.get("back_s") is not None]
            row["cost_per_kill_s"] = round((sum(backs) + row["batches_rerun"] * per_update) / row["kills_landed"], 2)
            if row["run"] == "chaos":  # one `maic swarm` command: its training time against the undisturbed one's
                row["train_lost_per_kill_s"] = round((row["train_seconds"] - base["train_seconds"]) / row["kills_landed"], 2)
    cost = save_cost(work / "undisturbed")
    result = {
        "command": "python benchmarks/chaos.py " + " ".join(sys.argv[1:]),
        "swarm": "maic swarm --train " + " ".join(swarm) + " --restarts 1000",
        "chaos": {"seed": args.seed, "kills": args.kills, "gap_s": [low, high], "roles": list(roles) or "all"},
        "started": time.strftime("%Y-%m-%d %H:%M", time.localtime(t0)), "load_average": os.getloadavg(),
        "runs": rows,
        "per_update": {"undisturbed_ms": round(1e3 * base["train_seconds"] / max(updates, 1), 1),
                       "checkpoint_save_fsync_ms": round(cost["median_ms"], 1), "checkpoint_bytes": cost["bytes"]},
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "runs"}, indent=1))
    ok = all(r["rc"] == 0 and r.get("bit_identical", True) for r in rows)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
