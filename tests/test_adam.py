"""learner/adam.py against torch.optim.Adam(fused=True): the same bits, update after update, through a
learning-rate change, parameters without a gradient and a resume from each other's state_dict."""
from __future__ import annotations

import io
import subprocess
import sys

import pytest
import torch

from learner.adam import Adam


def _nets(seed: int = 0):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.ReLU(), torch.nn.Linear(7, 3))
    twin = torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.ReLU(), torch.nn.Linear(7, 3))
    twin.load_state_dict(net.state_dict())
    return net, twin


def _update(net, opt, x, skip_last: bool = False):
    opt.zero_grad(set_to_none=True)
    net(x).square().mean().backward()
    if skip_last:  # a parameter without a gradient this update: neither optimizer touches it or its state
        net[2].bias.grad = None
    opt.step()


def test_the_updates_are_torch_optims_bit_for_bit():
    net, twin = _nets()
    ours, theirs = Adam(net.parameters(), lr=3e-2), torch.optim.Adam(twin.parameters(), lr=3e-2, fused=True)
    g = torch.Generator().manual_seed(1)
    for k in range(12):
        x = torch.randn(9, 5, generator=g)
        if k == 6:  # a schedule's new rate
            for opt in (ours, theirs):
                opt.param_groups[0]["lr"] = 1e-2
        _update(net, ours, x, skip_last=k in (2, 3))
        _update(twin, theirs, x, skip_last=k in (2, 3))
        for a, b in zip(net.parameters(), twin.parameters()):
            assert torch.equal(a, b), k
    for p, q in zip(net.parameters(), twin.parameters()):
        assert all(torch.equal(ours.state[p][k], theirs.state[q][k]) for k in ("step", "exp_avg", "exp_avg_sq"))
    assert float(ours.state[net[2].bias]["step"]) == 10 and float(ours.state[net[0].weight]["step"]) == 12


@pytest.mark.parametrize("direction", ["ours into theirs", "theirs into ours"])
def test_state_dicts_load_into_each_other_and_resume_the_same_bits(direction):
    net, twin = _nets(2)
    ours_first = direction == "ours into theirs"
    first = Adam(net.parameters(), lr=1e-2) if ours_first else torch.optim.Adam(net.parameters(), lr=1e-2, fused=True)
    g = torch.Generator().manual_seed(3)
    xs = [torch.randn(4, 5, generator=g) for _ in range(8)]
    for x in xs[:4]:
        _update(net, first, x)
    buffer = io.BytesIO()  # through bytes, as a checkpoint holds it
    torch.save(first.state_dict(), buffer)
    buffer.seek(0)
    saved = torch.load(buffer)
    twin.load_state_dict(net.state_dict())
    second = torch.optim.Adam(twin.parameters(), lr=5.0, fused=True) if ours_first else Adam(twin.parameters(), lr=5.0)
    second.load_state_dict(saved)  # the saved rate (1e-2) wins, as in torch.optim
    assert second.param_groups[0]["lr"] == 1e-2
    for x in xs[4:]:
        _update(net, first, x)
        _update(twin, second, x)
    assert all(torch.equal(a, b) for a, b in zip(net.parameters(), twin.parameters()))
    assert set(second.state_dict()["param_groups"][0]) == set(first.state_dict()["param_groups"][0])


def test_a_mismatched_state_dict_is_refused():
    net, twin = _nets()
    opt = Adam(net.parameters(), lr=1e-3)
    _update(net, opt, torch.randn(2, 5))
    fewer = Adam(list(twin.parameters())[:2], lr=1e-3)
    with pytest.raises(ValueError, match="parameter groups"):
        fewer.load_state_dict(opt.state_dict())


def test_training_imports_no_torch_dynamo():
    """The point of the class: a process that builds maic's optimizer and updates never loads torch._dynamo."""
    code = ("import sys, torch\n"
            "from agents.config import ModelConfig\nfrom agents.net import AgentNet\n"
            "from learner.config import TrainConfig\nfrom learner.train import make_optimizer\n"
            "net = AgentNet(ModelConfig(window=4, image_height=12, image_width=12))\n"
            "opt = make_optimizer(net, 1, TrainConfig())\n"
            "before = net.predict[0].weight.clone()\n"
            "net.predict(torch.randn(3, 64)).sum().backward()\nopt.step(); opt.zero_grad()\n"
            "print(not torch.equal(before, net.predict[0].weight), 'torch._dynamo' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["True", "False"], out  # it updated, and without torch._dynamo
