"""The key-expression scheme, one function per key (docs/WIRE.md lists them with their payloads).

    maic/<run>/world/episodes            world   -> agents, learner   an episode batch
    maic/<run>/world/control             world   -> everyone          abort a batch, stop the run
    maic/<run>/world/outcome             world   -> learner, anyone   a finished or failed batch (labels, classes)
    maic/<run>/agent/<i>/msg             agent i -> out-neighbours    step-t messages of the batch
    maic/<run>/agent/<i>/consensus       agent i -> out-neighbours    ratio-consensus round k
    maic/<run>/agent/<i>/result          agent i -> world             final classes of the batch
    maic/<run>/learner/trajectories/<i>  agent i -> learner           poses, actions, log-probs, q_i
    maic/<run>/learner/weights           learner -> agents            versioned weights (also a queryable)
    maic/<run>/learner/status            learner -> world, anyone     version, last batch, replay check (also a queryable)
    maic/<run>/alive/<role>/<i>          liveliness tokens: role in world, agent, learner, supervisor
                                         (the observer, `maic watch`, holds none: it only listens)
    maic/<run>/agent/<i>/trace           agent i -> watchers          per step: poses, actions, class scores of a few episodes
    maic/<run>/agent/<i>/rounds          agent i -> watchers          per traced batch: those episodes' ratio estimate per round

The sender of every per-agent key is the <i> in the key; payloads repeat it and a mismatch is dropped.
"""
from __future__ import annotations

import re

ROOT = "maic"
ROLES = ("world", "agent", "learner", "supervisor", "observer")  # every role a process of a run can have
_RUN = re.compile(r"^[A-Za-z0-9_.-]+$")


def check_run(run: str) -> str:
    """A run name is one key chunk: letters, digits, '_', '-', '.' (no '/', '*', '$', '#', '?')."""
    if not isinstance(run, str) or not _RUN.match(run):
        raise ValueError(f"run name {run!r}: use letters, digits, '_', '-' or '.'")
    return run


def _base(run: str) -> str:
    return f"{ROOT}/{check_run(run)}"


def run_all(run: str) -> str:
    """Every key of the run (the observer hears it all; publishers learn of listeners under it)."""
    return f"{_base(run)}/**"


def world_all(run: str) -> str:
    """Every key the world publishes on: episodes, control, outcome."""
    return f"{_base(run)}/world/**"


def agent_own(run: str, i: int) -> str:
    """Every per-agent key of agent i (msg, consensus, result, trace, rounds): what it alone may put on."""
    return f"{_base(run)}/agent/{int(i)}/**"


def episodes(run: str) -> str:
    return f"{_base(run)}/world/episodes"


def control(run: str) -> str:
    return f"{_base(run)}/world/control"


def outcome(run: str) -> str:
    return f"{_base(run)}/world/outcome"


def agent_msg(run: str, i: int) -> str:
    return f"{_base(run)}/agent/{int(i)}/msg"


def agent_consensus(run: str, i: int) -> str:
    return f"{_base(run)}/agent/{int(i)}/consensus"


def agent_result(run: str, i: int) -> str:
    return f"{_base(run)}/agent/{int(i)}/result"


def agent_results(run: str) -> str:
    """Every agent's result key (the world's one subscriber)."""
    return f"{_base(run)}/agent/*/result"


def agent_trace(run: str, i: int) -> str:
    """Agent i's per-step trace of a few episodes (maic watch draws it)."""
    return f"{_base(run)}/agent/{int(i)}/trace"


def agent_rounds(run: str, i: int) -> str:
    """Agent i's ratio estimates of the traced episodes per consensus round, once per traced batch."""
    return f"{_base(run)}/agent/{int(i)}/rounds"


def agent_all(run: str, what: str) -> str:
    """One per-agent key of every agent: maic/<run>/agent/*/<what> (a watcher's subscription)."""
    return f"{_base(run)}/agent/*/{what}"


def trajectory(run: str, i: int) -> str:
    return f"{_base(run)}/learner/trajectories/{int(i)}"


def trajectories(run: str) -> str:
    return f"{_base(run)}/learner/trajectories/*"


def weights(run: str) -> str:
    return f"{_base(run)}/learner/weights"


def status(run: str) -> str:
    return f"{_base(run)}/learner/status"


def alive(run: str, role: str, i: int = 0) -> str:
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}; roles are {', '.join(ROLES)}")
    return f"{_base(run)}/alive/{role}/{int(i)}"


def alive_all(run: str) -> str:
    return f"{_base(run)}/alive/**"


def parse_alive(key: str) -> tuple[str, int] | None:
    """('agent', 3) for maic/<run>/alive/agent/3, None for anything else."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != ROOT or parts[2] != "alive" or parts[3] not in ROLES:
        return None
    try:
        return parts[3], int(parts[4])
    except ValueError:
        return None


def sender_of(key: str) -> int | None:
    """The <i> of an agent or trajectory key (the id the payload must repeat), else None."""
    parts = str(key).split("/")
    try:
        if len(parts) == 5 and parts[2] == "agent":
            return int(parts[3])
        if len(parts) == 5 and parts[2] == "learner" and parts[3] == "trajectories":
            return int(parts[4])
    except ValueError:
        return None
    return None


def all_data_keys(run: str, agents: int) -> list[str]:
    """Every key that carries a payload in a run of `agents` agents (the fault tests flood them)."""
    keys = [episodes(run), control(run), outcome(run), weights(run), status(run)]
    for i in range(agents):
        keys += [agent_msg(run, i), agent_consensus(run, i), agent_result(run, i), trajectory(run, i)]
        keys += [agent_trace(run, i), agent_rounds(run, i)]
    return keys
