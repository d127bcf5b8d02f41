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
import torch.nn.functional as F
from torch import nn

from agents.config import ModelConfig
from agents.precision import Float32

# Which modules each training stage updates (stage 2 freezes everything but the decision modules).
DECISION_MODULES = ("decision", "policy")
PERCEPTION_MODULES = ("features", "pose", "decoder", "belief", "message", "predict")


class GatedCell(nn.Module):
    """An LSTM cell on u = [b, d̄, λ] whose input weights are stored split by what they act on.

    Exactly nn.LSTMCell (W_ih·u + W_hh·h + bias) with W_ih's columns for [b, λ] kept in
    `percept_weight` and those for d̄ beside W_hh in `recurrent_weight` (acting on [d̄, h]), and
    the gate rows ordered (i, f, o, g) so that one sigmoid covers three gates. The split lets a
    driver that knows the poses in advance project [b, λ] for all T steps in one matmul, leaving
    one small matmul per step; tests check it against nn.LSTMCell.
    """

    def __init__(self, hidden: int):
        super().__init__()
        n = hidden
        self.percept_weight = nn.Parameter(torch.empty(4 * n, 2 * n))
        self.recurrent_weight = nn.Parameter(torch.empty(4 * n, 2 * n))
        self.bias = nn.Parameter(torch.empty(4 * n))
        self.load_lstm_cell(nn.LSTMCell(3 * n, n))  # PyTorch's initialisation

    @torch.no_grad()
    def load_lstm_cell(self, ref: nn.LSTMCell) -> None:
        """Take the weights of an nn.LSTMCell(3n, n) (gate order i, f, g, o; input [b, d̄, λ])."""
        n = ref.hidden_size
        order = torch.cat([torch.arange(0, 2 * n), torch.arange(3 * n, 4 * n), torch.arange(2 * n, 3 * n)])
        w = ref.weight_ih[order]
        self.percept_weight.copy_(torch.cat([w[:, :n], w[:, 2 * n :]], dim=1))
        self.recurrent_weight.copy_(torch.cat([w[:, n : 2 * n], ref.weight_hh[order]], dim=1))
        self.bias.copy_((ref.bias_ih + ref.bias_hh)[order])

    @torch.no_grad()
    def lstm_cell_state(self) -> dict[str, torch.Tensor]:
        """The state dict of the nn.LSTMCell(3n, n) that computes what this cell does (load_lstm_cell's inverse;
        the bias all in bias_ih)."""
        n = self.recurrent_weight.shape[1] // 2
        order = torch.cat([torch.arange(0, 2 * n), torch.arange(3 * n, 4 * n), torch.arange(2 * n, 3 * n)])  # an involution
        p, r = self.percept_weight, self.recurrent_weight
        return {"weight_ih": torch.cat([p[:, :n], r[:, :n], p[:, n:]], dim=1)[order].clone(), "weight_hh": r[:, n:][order].clone(),
                "bias_ih": self.bias[order].clone(), "bias_hh": torch.zeros_like(self.bias)}

    def forward(self, pre: torch.Tensor, dbar: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        """One update given pre = percept_weight·[b, λ] + bias (rows, 4n)."""
        n = h.shape[1]
        gates = torch.addmm(pre, torch.cat([dbar, h], dim=1), self.recurrent_weight.t())
        # split and chunk, not slices: their backward is one cat of the parts' gradients, where each slice's
        # backward zero-fills a gradient of the whole and copies its part in (0.5 ms of an eager stage-1 update)
        ifo, g = gates.split((3 * n, n), dim=1)
        i, f, o = torch.sigmoid(ifo).chunk(3, dim=1)
        c = f * c + i * torch.tanh(g)
        return o * torch.tanh(c), c


class WindowConv2d(nn.Conv2d):
    """nn.Conv2d (same parameters, same result) that runs as one matmul on small windows.

    A convolution of a fixed-size input is a linear map; on an f×f window with f ≤ 4 its dense
    matrix is faster than mkldnn's convolution, whose backward pass costs ~1.5 ms per call here on
    a few thousand 4×4 windows. Each entry of the matrix is one kernel tap or zero, so the matrix is
    a gather of the weights through an index map built once per input shape (autograd
    differentiates the gather). Larger inputs, and paddings other than zeros, use the ordinary
    convolution. Where no gradient can reach the weights (stage 2 freezes them; evaluation and the
    agents run without autograd) the matrix is built once per weights version and reused.
    """

    dense_limit = 256  # C·H·W up to which the dense matrix is used

    def dense(self, channels: int, height: int, width: int, dtype: torch.dtype, device: torch.device):
        """(matrix (C·H·W, O·H'·W'), bias (O·H'·W'), (H', W')) of the convolution on a (C, H, W) input."""
        frozen = not (torch.is_grad_enabled() and (self.weight.requires_grad or self.bias.requires_grad))
        if not frozen:
            return self._build(channels, height, width, dtype, device)
        # reused only for the very same weights, compared element for element (a few thousand values:
        # microseconds); version counters do not do: fused Adam updates the parameters without bumping them
        shape = (channels, height, width, dtype, device)
        cached = getattr(self, "_dense", None)
        if (cached is not None and cached[0] == shape and torch.equal(cached[1], self.weight)
                and torch.equal(cached[2], self.bias)):
            return cached[3]
        with torch.inference_mode(False), torch.no_grad():  # plain tensors: usable in and out of inference mode
            built = self._build(channels, height, width, dtype, device)
            self._dense = (shape, self.weight.detach().clone(), self.bias.detach().clone(), built)
        return built

    def _build(self, channels: int, height: int, width: int, dtype: torch.dtype, device: torch.device):
        # every entry of the matrix is one kernel tap or zero, so it is a gather of the weights through a
        # fixed index map: one gather forward and one index_add backward, where convolving the identity
        # basis took a convolution forward and one backward (2.5 ms of a stage-1 update at batch 32)
        taps, (out_h, out_w) = self._taps(channels, height, width, device)
        weights = torch.cat([self.weight.new_zeros(1), self.weight.reshape(-1)])
        matrix = weights.index_select(0, taps).view(channels * height * width, -1).to(dtype)
        return matrix, self.bias.repeat_interleave(out_h * out_w), (out_h, out_w)

    def _taps(self, channels: int, height: int, width: int, device: torch.device):
        """(flat index map into [0, weight...], (H', W')): built once per input shape by convolving the
        identity basis with the weights' positions 1..K (exact in float64; 0 where no tap reaches)."""
        key = (channels, height, width, device)
        cached = getattr(self, "_tap_map", None)
        if cached is not None and cached[0] == key:
            return cached[1], cached[2]
        size = channels * height * width
        with torch.inference_mode(False), torch.no_grad():
            basis = torch.eye(size, dtype=torch.float64, device=device).view(size, channels, height, width)
            ids = torch.arange(1, self.weight.numel() + 1, dtype=torch.float64, device=device).view(self.weight.shape)
            taps = F.conv2d(basis, ids, None, self.stride, self.padding, self.dilation, self.groups)
        out_hw = tuple(taps.shape[2:])
        self._tap_map = (key, taps.round().long().reshape(-1), out_hw)
        return self._tap_map[1], out_hw

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        rows, channels, height, width = x.shape
        size = channels * height * width
        if size > self.dense_limit or self.padding_mode != "zeros":  # other paddings reach one input twice
            return super().forward(x)
        matrix, bias, (out_h, out_w) = self.dense(channels, height, width, x.dtype, x.device)
        out = torch.addmm(bias, x.reshape(rows, size), matrix)
        return out.view(rows, self.out_channels, out_h, out_w)


class _ReLUFromOutput(torch.autograd.Function):
    """ReLU whose backward reads its output's sign: grad·sign(relu(x)) is threshold_backward's value, but
    there is no bool mask in the graph for inductor to store."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        out = x.clamp_min(0)
        ctx.save_for_backward(out)
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (out,) = ctx.saved_tensors
        return grad * torch.sign(out)


class ReLU(nn.ReLU):
    """nn.ReLU (same module, same state dict); under torch.compile, _ReLUFromOutput.

    Inductor's CPU code keeps the mask `relu(x) <= 0` for the backward as a bool tensor where the
    output itself is not needed (the decoder's, whose consumer is the constant mixing matrix), and
    stores it through at::vec's generic VecMask→bool path: 668 µs per 16,384 values on these AVX-512
    machines, against 83 µs for a float result. Without the bool, --compile's stage-1 update is 1.07×
    faster (benchmarks/compile_kernels.py); eager keeps PyTorch's own ReLU (no autograd.Function cost).
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.compiler.is_compiling():
            return _ReLUFromOutput.apply(x)
        return super().forward(x)


def _mlp(inp: int, hidden: int, out: int) -> nn.Sequential:
    return Float32(nn.Linear(inp, hidden), ReLU(), nn.Linear(hidden, out))  # too small to gain from bfloat16


class AgentNet(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        n, f = cfg.hidden, cfg.window
        self.features = nn.Sequential(
            WindowConv2d(cfg.channels, cfg.conv1, 3, padding=1),
            ReLU(),
            WindowConv2d(cfg.conv1, cfg.conv2, 3, padding=1),
            ReLU(),
            nn.Flatten(),
            nn.Linear(cfg.conv2 * f * f, n),
            ReLU(),
        )
        self.pose = Float32(nn.Linear(2, n), ReLU())
        self.decoder = Float32(nn.Linear(cfg.message, n), ReLU())
        self.belief = GatedCell(n)
        self.decision = GatedCell(n)
        self.message = _mlp(n, n, cfg.message)
        self.policy = _mlp(n, n, cfg.actions)
        self.predict = _mlp(n, n, cfg.classes)

    def parameters_of(self, names: tuple[str, ...] | list[str]) -> list[nn.Parameter]:
        return [p for name in names for p in getattr(self, name).parameters()]
