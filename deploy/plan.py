"""The swarm plan: everything one `maic swarm` run's processes must agree on, written once.

The supervisor resolves the run's configuration once (flags, or a checkpoint's config for --eval)
and writes it as JSON into the run folder; every child reads that file (`--plan FILE`) instead of
re-parsing flags, so the world, the agents and the learner cannot see different settings.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from agents.swarm_config import SwarmConfig
from learner.config import TrainConfig

FORMAT, VERSION = "maic-swarm-plan", 1
FILE = "swarm_plan.json"


@dataclass
class SwarmPlan:
    mode: str  # "train" or "eval"
    train: TrainConfig = field(default_factory=TrainConfig)  # --eval: the checkpoint's, with the run's overrides
    swarm: SwarmConfig = field(default_factory=SwarmConfig)
    checkpoint: str = ""  # --eval: the checkpoint served
    predictions: str = ""  # --eval: where the world writes index,label,predicted
    summary: str = ""  # where the world writes its figures as JSON
    resume: bool = False  # --train: the learner resumes from the run folder's last.pt

    def to_json(self) -> str:
        return json.dumps({"format": FORMAT, "version": VERSION, **asdict(self)}, indent=1) + "\n"

    def write(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(self.to_json())
        return path

    @classmethod
    def read(cls, path: str | Path) -> "SwarmPlan":
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"--plan {path}: not a readable swarm plan ({exc})") from None
        if not isinstance(data, dict) or data.get("format") != FORMAT or data.get("version") != VERSION:
            raise ValueError(f"--plan {path}: not a {FORMAT} v{VERSION} file")
        if data.get("mode") not in ("train", "eval"):
            raise ValueError(f"--plan {path}: mode {data.get('mode')!r}, not train or eval")
        return cls(data["mode"], TrainConfig.from_dict(data.get("train", {})), SwarmConfig.from_dict(data.get("swarm", {})),
                   str(data.get("checkpoint", "")), str(data.get("predictions", "")), str(data.get("summary", "")),
                   bool(data.get("resume", False)))
