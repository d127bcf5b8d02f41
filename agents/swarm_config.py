"""The swarm's own options (the bus, consensus, timeouts, fault handling); the model and the
training options stay in learner/config.py's TrainConfig. `maic swarm|agent|world|learner` build
their flags from these fields, defaults included.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from agents.config import DictConfig
from bus.session import DEFAULT_HUB, BusConfig


@dataclass
class SwarmConfig(DictConfig):
    run: str = field(default="maic", metadata={"help": "run name: the <run> in every key expression"})
    hub: str = field(default=DEFAULT_HUB, metadata={"help": "Zenoh endpoint of the hub every process connects to"})
    zenoh_config: str = field(default="", metadata={"help": "Zenoh JSON5 config file used as it is (default $ZENOH_CONFIG, else loopback)"})
    episodes: int = field(default=64, metadata={"help": "test images per episode batch in evaluation (one message per step carries them all)"})
    policy: str = field(default="greedy", metadata={"help": "evaluation policy: greedy, sample or uniform"})
    tol: float = field(default=1e-6, metadata={"help": "consensus tolerance on the max-min spread of the agents' ratios"})
    max_rounds: int = field(default=10_000, metadata={"help": "consensus round cap"})
    step_timeout: float = field(default=10.0, metadata={"help": "seconds an agent waits for an in-neighbour's message or consensus round"})
    batch_timeout: float = field(default=60.0, metadata={"help": "seconds the world waits for every agent's result of a batch"})
    join_timeout: float = field(default=60.0, metadata={"help": "seconds the world waits for every process to be alive"})
    update_timeout: float = field(default=120.0, metadata={"help": "seconds the world waits for the learner to apply a batch"})
    weights_timeout: float = field(default=30.0, metadata={"help": "seconds an agent waits for the weights version a batch names"})
    staleness: int = field(default=0, metadata={"help": "training batches the world may run ahead of the learner (0 = on-policy)"})
    retries: int = field(default=5, metadata={"help": "times the world re-runs a failed episode batch before giving up"})
    checkpoint_every: int = field(default=10, metadata={"help": "learner updates between checkpoints"})
    robust: bool = field(default=False, metadata={"help": "loss-robust ratio consensus (running sums); off: every round waits for every payload"})
    restarts: int = field(default=0, metadata={"help": "maic swarm: times an agent or the learner is restarted after dying (0 = fail fast)"})

    def bus(self, serve_hub: bool = False) -> BusConfig:
        return BusConfig(hub=self.hub, serve_hub=serve_hub, zenoh_config=self.zenoh_config)

