"""Adam exactly as torch.optim.Adam(fused=True) computes it, without torch.optim: no torch._dynamo.

torch.optim's Optimizer imports torch._dynamo at the first call of any of its methods (its
decorators switch dynamo off lazily): about 2 s of CPU and 150 MB in every process that trains — each
`maic train`, each swarm learner and each fork server that preloaded it for one (docs/PERFORMANCE.md).
The update itself is two calls, those of torch.optim.adam._fused_adam: every parameter's step count + 1, then one
torch._fused_adam_ over all parameters. This class makes those calls, keeps the same state (step,
exp_avg, exp_avg_sq per parameter) and writes and reads torch.optim's state_dict format, so
checkpoints load into either. tests/test_adam.py checks the bits of many updates and a resume
against torch.optim.Adam(fused=True).
"""
from __future__ import annotations

from typing import Any, Iterable

import torch

DEFAULTS = {"betas": (0.9, 0.999), "eps": 1e-8, "weight_decay": 0, "amsgrad": False, "maximize": False,
            "foreach": None, "capturable": False, "differentiable": False, "fused": True,
            "decoupled_weight_decay": False}  # torch.optim.Adam's group keys, so that its state_dict is ours
FUSED_DEVICES = ("cpu", "cuda", "mps", "xpu")  # where torch's fused Adam kernel runs


class Adam:
    """torch.optim.Adam(params, lr, fused=True), one parameter group; the parts of the Optimizer interface
    maic uses: param_groups, state, zero_grad, step, state_dict, load_state_dict."""

    def __init__(self, params: Iterable[torch.nn.Parameter], lr: float):
        self.param_groups: list[dict[str, Any]] = [{"params": list(params), "lr": lr, **DEFAULTS}]
        self.state: dict[torch.Tensor, dict[str, torch.Tensor]] = {}
        for p in self.param_groups[0]["params"]:
            if not (p.is_floating_point() and p.device.type in FUSED_DEVICES):
                raise ValueError(f"fused Adam takes floating-point parameters on {'/'.join(FUSED_DEVICES)}, "
                                 f"not {p.dtype} on {p.device}")

    def zero_grad(self, set_to_none: bool = True) -> None:
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is None:
                    continue
                if set_to_none:
                    p.grad = None
                else:
                    p.grad.detach_().zero_()

    @torch.no_grad()
    def step(self) -> None:
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            by_kind: dict[tuple[torch.device, torch.dtype], list[list[torch.Tensor]]] = {}
            for p in group["params"]:
                if p.grad is None:
                    continue
                state = self.state.get(p)
                if not state:  # torch.optim.Adam's lazy initialisation, fused: the step count on the parameter's device
                    state = self.state[p] = {"step": torch.zeros((), dtype=torch.float32, device=p.device),
                                             "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                                             "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format)}
                lists = by_kind.setdefault((p.device, p.dtype), [[], [], [], [], []])
                for into, value in zip(lists, (p, p.grad, state["exp_avg"], state["exp_avg_sq"], state["step"])):
                    into.append(value)
            for params, grads, exp_avgs, exp_avg_sqs, steps in by_kind.values():
                torch._foreach_add_(steps, 1)
                torch._fused_adam_(params, grads, exp_avgs, exp_avg_sqs, [], steps, amsgrad=group["amsgrad"],
                                   lr=group["lr"], beta1=beta1, beta2=beta2, weight_decay=group["weight_decay"],
                                   eps=group["eps"], maximize=group["maximize"], grad_scale=None, found_inf=None)

    def state_dict(self) -> dict[str, Any]:
        """torch.optim.Optimizer.state_dict's format: parameters by their index over the groups."""
        index: dict[int, int] = {}
        groups = []
        for group in self.param_groups:
            for p in group["params"]:
                index.setdefault(id(p), len(index))
            groups.append({**{k: v for k, v in group.items() if k != "params"},
                           "params": [index[id(p)] for p in group["params"]]})
        return {"state": {index[id(p)]: value for p, value in self.state.items()}, "param_groups": groups}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """As torch.optim.Optimizer.load_state_dict: the saved groups' settings, the state cast to each
        parameter's device (and dtype; the step count float32, as fused Adam keeps it)."""
        saved = state_dict["param_groups"]
        if len(saved) != len(self.param_groups) or any(len(s["params"]) != len(g["params"])
                                                        for s, g in zip(saved, self.param_groups)):
            raise ValueError("loaded state dict's parameter groups do not match the optimizer's")
        by_index = {i: p for s, g in zip(saved, self.param_groups) for i, p in zip(s["params"], g["params"])}
        self.state = {}
        for i, value in state_dict["state"].items():
            p = by_index[int(i)]
            self.state[p] = {k: v.to(dtype=torch.float32 if k == "step" else p.dtype, device=p.device)
                             for k, v in value.items()}
        self.param_groups = [{**DEFAULTS, **{k: v for k, v in s.items() if k not in ("params", "param_names")},
                              "params": g["params"]} for s, g in zip(saved, self.param_groups)]
