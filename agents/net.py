"""The paper's per-agent network θ1..θ8 as one nn.Module; every agent shares its weights.

    b  = features(o)           two conv layers + FC to n         (θ1)
    λ  = pose(p)               FC + ReLU to n                    (θ2)
    d  = decoder(m_j)          FC + ReLU to n, averaged over in-neighbours  (θ3)
    u  = [b, d̄, λ]
    h, c   = belief(u, ...)    LSTM, hidden n                    (θ4)
    ĥ, ĉ   = decision(u, ...)  LSTM, hidden n                    (θ5)
    m  = message(h)            FC-ReLU-FC to n_m                 (θ6)
    π  = policy(ĥ)             FC-ReLU-FC to the actions         (θ7)
    q  = predict(c(T))         FC-ReLU-FC to the classes         (θ8)
"""
from __future__ import annotations

import torch
from torch import nn

from agents.config import ModelConfig

# Which modules each training stage updates (stage 2 freezes everything but the decision modules).
DECISION_MODULES = ("decision", "policy")
PERCEPTION_MODULES = ("features", "pose", "decoder", "belief", "message", "predict")


class GatedCell(nn.Module):
    """An LSTM cell on u = [b, d̄, λ] whose input weights are stored split by what they act on.

    Exactly nn.LSTMCell (gate order i, f, g, o; W_ih·u + W_hh·h + bias) with W_ih's columns for
    [b, λ] kept in `percept_weight` and those for d̄ beside W_hh in `recurrent_weight` (acting on
    [d̄, h]). The split lets a driver that knows the poses in advance project [b, λ] for all T
    steps in one matmul, leaving one small matmul per step; tests check it against nn.LSTMCell.
    """

    def __init__(self, hidden: int):
        super().__init__()
        ref = nn.LSTMCell(3 * hidden, hidden)  # borrow PyTorch's initialisation
        n = hidden
        w = ref.weight_ih.detach()
        self.percept_weight = nn.Parameter(torch.cat([w[:, :n], w[:, 2 * n :]], dim=1).clone())
        self.recurrent_weight = nn.Parameter(torch.cat([w[:, n : 2 * n], ref.weight_hh.detach()], dim=1).clone())
        self.bias = nn.Parameter((ref.bias_ih + ref.bias_hh).detach().clone())

    def forward(self, pre: torch.Tensor, dbar: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        """One update given pre = percept_weight·[b, λ] + bias (rows, 4n)."""
        gates = torch.addmm(pre, torch.cat([dbar, h], dim=1), self.recurrent_weight.t())
        i, f, g, o = gates.chunk(4, dim=1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        return torch.sigmoid(o) * torch.tanh(c), c


def _mlp(inp: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inp, hidden), nn.ReLU(), nn.Linear(hidden, out))


class AgentNet(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        n, f = cfg.hidden, cfg.window
        self.features = nn.Sequential(
            nn.Conv2d(cfg.channels, cfg.conv1, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(cfg.conv1, cfg.conv2, 3, padding=1),
            nn.ReLU(),
            nn.Flatten(),
            nn.Linear(cfg.conv2 * f * f, n),
            nn.ReLU(),
        )
        self.pose = nn.Sequential(nn.Linear(2, n), nn.ReLU())
        self.decoder = nn.Sequential(nn.Linear(cfg.message, n), nn.ReLU())
        self.belief = GatedCell(n)
        self.decision = GatedCell(n)
        self.message = _mlp(n, n, cfg.message)
        self.policy = _mlp(n, n, cfg.actions)
        self.predict = _mlp(n, n, cfg.classes)

    def module_groups(self) -> dict[str, list[str]]:
        return {"perception": list(PERCEPTION_MODULES), "decision": list(DECISION_MODULES)}

    def parameters_of(self, names: tuple[str, ...] | list[str]) -> list[nn.Parameter]:
        return [p for name in names for p in getattr(self, name).parameters()]
