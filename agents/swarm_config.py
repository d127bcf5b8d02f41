"""The swarm's own options (the bus, consensus, timeouts, fault handling); the model and the
training options stay in learner/config.py's TrainConfig. `maic swarm|agent|world|learner` build
their flags from these fields, defaults included.

Each field's metadata gives its `help`, its `group` (the `--help` section it is listed in) and
what values it allows (`min`, `above`, `choices`); `validate()` checks them all at once, up front,
so that a bad value is a one-line ConfigError naming the flag, before anything is loaded or started.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path

from agents.config import DictConfig
from bus import faults, keys
from bus.faults import FaultSpec
from bus.session import DEFAULT_HUB, MODES, BusConfig
from bus.wire import CONSENSUS, POLICIES

STAR_FROM = 32  # agents from which `--zenoh-mode auto` is a star of clients (measured: docs/SWARM.md, "At scale")
GROUPS = {  # --help section titles, in order
    "model": "model (the task and the network; saved in the checkpoint)",
    "training": "training",
    "data": "data",
    "swarm": "swarm (bus, consensus, evaluation)",
    "faults": "faults/timeouts",
}


class ConfigError(ValueError):
    """An option outside what it allows: "--flag VALUE: what is allowed"."""


def flag_of(name: str) -> str:
    return "--" + name.replace("_", "-")


def check_fields(cfg) -> None:
    """The metadata checks of every field of the dataclass `cfg`: min, above (strictly), choices."""
    for f in fields(cfg):
        value, meta = getattr(cfg, f.name), f.metadata
        if isinstance(value, bool):
            continue
        if "min" in meta and value < meta["min"]:
            raise ConfigError(f"{flag_of(f.name)} {value}: must be at least {meta['min']}{meta.get('why', '')}")
        if "above" in meta and not value > meta["above"]:
            raise ConfigError(f"{flag_of(f.name)} {value}: must be above {meta['above']}{meta.get('why', '')}")
        if "choices" in meta and value not in meta["choices"]:
            raise ConfigError(f"{flag_of(f.name)} {value}: choose one of {', '.join(meta['choices'])}")


def _f(default, help_: str, group: str, **allowed):
    return field(default=default, metadata={"help": help_, "group": group, **allowed})


@dataclass
class SwarmConfig(DictConfig):
    run: str = _f("maic", "run name: the <run> in every key expression", "swarm")
    hub: str = _f(DEFAULT_HUB, "Zenoh endpoint of the hub every process connects to", "swarm")
    zenoh_mode: str = _f("auto", "how the processes reach each other on the default loopback bus: peer (a mesh, N(N-1)/2 "
                                 "links), client (a star of N client links through the router hub), or auto: peer below "
                                 f"{STAR_FROM} agents, client from there (docs/SWARM.md measures both)", "swarm",
                         choices=("auto",) + MODES)
    zenoh_config: str = _f("", "Zenoh JSON5 config file used as it is (default $ZENOH_CONFIG, else loopback)", "swarm")
    episodes: int = _f(64, "test images per episode batch in evaluation (one message per step carries them all)", "swarm", min=1)
    policy: str = _f("greedy", "evaluation policy", "swarm", choices=POLICIES)
    consensus: str = _f("exact", "how the agents agree on the class scores: exact (every node relays the (agent, q) records "
                                 "it newly heard until it holds all N, then averages them: at most diameter + 1 rounds, the "
                                 "evaluator's bits) or ratio (the paper's ratio consensus to --tol); docs/CONSENSUS.md", "swarm",
                        choices=CONSENSUS)
    tol: float = _f(1e-6, "ratio consensus: tolerance on the max-min spread of the agents' ratios", "swarm", above=0)
    max_rounds: int = _f(10_000, "consensus round cap", "swarm", min=1)
    step_timeout: float = _f(10.0, "seconds an agent waits for an in-neighbour's message or consensus round", "faults", above=0)
    batch_timeout: float = _f(60.0, "seconds the world waits for every agent's result of a batch", "faults", above=0)
    join_timeout: float = _f(60.0, "seconds the world waits for every process to be alive", "faults", above=0)
    update_timeout: float = _f(120.0, "seconds the world waits for the learner to apply a batch", "faults", above=0)
    weights_timeout: float = _f(30.0, "seconds an agent waits for the weights version a batch names", "faults", above=0)
    staleness: int = _f(0, "training batches the world may run ahead of the learner (0 = on-policy)", "swarm", min=0)
    retries: int = _f(5, "times the world re-runs a failed episode batch before giving up", "faults", min=0)
    checkpoint_every: int = _f(10, "learner updates between checkpoints", "swarm", min=1)
    robust: bool = _f(False, "loss-robust ratio consensus (running sums); off: every round waits for every payload", "faults")
    start: str = _f("fork", "how maic swarm starts its processes: forked from one server that imported torch and maic once "
                            "(deploy/forkserver.py: fast, pages shared) or exec'd, each a fresh interpreter", "swarm",
                    choices=("fork", "exec"))
    restarts: int = _f(0, "maic swarm: times each process (an agent, the learner, the world) is restarted after dying; "
                        "a training loses no update to it (0 = fail fast)", "faults", min=0)
    tls: str = _f("", "secure mode: a folder made by `maic keys`; every process is a client of the router hub over mutual "
                      "TLS and the hub enforces the graph (default: off; --hub then defaults to tls/127.0.0.1:7447)", "swarm")
    faults: str = _f("", "lossy links: drop=P,dup=P,delay=Dms,seed=S applied per link to msg and consensus payloads "
                         "(bus/faults.py; '' = none)", "faults")
    msg_wait: float = _f(0.0, "seconds an agent waits for an in-neighbour's step message or consensus payload before "
                              "treating it as lost (0 = never: wait up to --step-timeout)", "faults", min=0)
    round_wait: float = _f(0.0, "seconds a consensus round waits for what is missing under --msg-wait (0 = --msg-wait)",
                           "faults", min=0)
    msg_substitute: str = _f("last", "what replaces a lost step message: the neighbour's last message (measured better "
                                     "than zeros, docs/SWARM.md) or zeros", "faults", choices=("last", "zeros"))
    trace: int = _f(4, "episodes per batch whose pose, action and class scores each agent publishes every step "
                       "on agent/<i>/trace, for maic watch (0 = off)", "swarm", min=0)
    trace_every: int = _f(8, "trace one episode batch in N (batch id divisible by N, so that every agent traces the "
                             "same ones; 1 = every batch)", "swarm", min=1)

    def bus(self, agents: int, serve_hub: bool = False) -> BusConfig:
        """The BusConfig of a process of an `agents`-agent swarm (the mode `auto` resolves by the size)."""
        return BusConfig(hub=self.hub, serve_hub=serve_hub, zenoh_config=self.zenoh_config, tls=self.tls,
                         mode=self.mode_for(agents))

    def mode_for(self, agents: int) -> str:
        if self.zenoh_mode != "auto":
            return self.zenoh_mode
        return "client" if agents >= STAR_FROM else "peer"

    def validate(self) -> "SwarmConfig":
        """Every option within what it allows, else a one-line ConfigError naming the flag."""
        check_fields(self)
        self.check_bus()
        spec = self.fault_spec()
        if self.msg_wait >= self.step_timeout:
            raise ConfigError(f"--msg-wait {self.msg_wait:g}: must be below --step-timeout {self.step_timeout:g}")
        if self.round_wait >= self.step_timeout:
            raise ConfigError(f"--round-wait {self.round_wait:g}: must be below --step-timeout {self.step_timeout:g}")
        if spec.drop > 0 and not ((self.robust or self.consensus == "exact") and self.msg_wait > 0):
            raise ConfigError(f"--faults {self.faults}: dropping payloads needs a --msg-wait (and, with --consensus ratio, "
                              "--robust): plain consensus waits for every payload")
        return self

    def check_bus(self) -> "SwarmConfig":
        """--run, --hub, --zenoh-config and --tls: what every process of a run needs to reach it, `maic watch`
        included (a one-line ConfigError naming the flag; in secure mode the default hub becomes tls/)."""
        try:
            keys.check_run(self.run)
        except ValueError:
            raise ConfigError(f"--run {self.run!r}: a name of letters, digits, '_', '-' or '.'") from None
        if not self.hub:
            raise ConfigError("--hub '': give a Zenoh endpoint such as tcp/127.0.0.1:7447")
        if self.zenoh_config and not Path(self.zenoh_config).expanduser().is_file():
            raise ConfigError(f"--zenoh-config {self.zenoh_config}: no such file; give a Zenoh JSON5 config file")
        if self.tls:
            self._check_tls()
        return self

    def fault_spec(self) -> FaultSpec:
        """--faults parsed (ConfigError naming the flag when it does not)."""
        try:
            return faults.parse(self.faults)
        except faults.FaultSpecError as exc:
            raise ConfigError(f"--faults {self.faults}: {exc}") from None

    def _check_tls(self) -> None:
        """Secure mode: a keys folder, a tls/ hub (the loopback default becomes tls/127.0.0.1:7447), no JSON5 file."""
        if not Path(self.tls).expanduser().is_dir():
            raise ConfigError(f"--tls {self.tls}: no such folder; make one with `maic keys DIR --agents N`")
        if self.zenoh_config:
            raise ConfigError(f"--tls with --zenoh-config {self.zenoh_config}: choose one (--tls builds the sessions itself)")
        if self.hub == DEFAULT_HUB:
            self.hub = "tls/" + DEFAULT_HUB.split("/", 1)[1]
        if self.hub != "auto" and not self.hub.startswith("tls/"):
            raise ConfigError(f"--hub {self.hub}: secure mode (--tls) dials the hub over TLS; give tls/HOST:PORT")
