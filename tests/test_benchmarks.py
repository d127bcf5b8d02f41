"""The training benchmarks run, at toy sizes, and print the JSON line their README figures come from."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PEAK = "512"  # the peak's matmul side: 2048 (the default) took ~2.5 s of every toy run's few seconds of work
TOY = ["--agents", "2", "--window", "4", "--horizon", "3", "--rollouts", "2", "--batch-size", "4", "--threads", "1"]


def _run(script: str, *args: str) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "benchmarks"), str(ROOT)])}
    out = subprocess.run([sys.executable, f"benchmarks/{script}", *TOY, *args], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_paired_updates_times_maic_and_plain_alternately():
    row = _run("paired_updates.py", "--stage", "2", "--updates", "3")
    assert row["stage"] == 2 and row["updates"] == 3 and row["rollouts"] == 2
    assert row["maic_ms_median"] > 0 and row["plain_ms_median"] > 0
    assert row["speedup_over_plain_median"] == pytest.approx(row["plain_ms_median"] / row["maic_ms_median"], rel=0.01)
    assert row["clock"] == "wall"
    cpu = _run("paired_updates.py", "--stage", "2", "--policy-trains", "all", "--updates", "2", "--clock", "cpu")
    assert cpu["clock"] == "cpu" and cpu["policy_trains"] == "all" and cpu["maic_ms_median"] > 0


@pytest.mark.slow
def test_train_throughput_reports_the_run_it_measured():
    row = _run("train_throughput.py", "--stage", "1", "--policy-trains", "all", "--batches", "2", "--repeats", "2", "--plain",
               "--nproc", "2", "--peak-size", PEAK)
    assert row["policy_trains"] == "all" and row["when"].endswith("UTC") and row["nproc"] == 2
    assert row["gradient_sum"] == "auto" and row["plain_threads"] == 2  # the plain update on both processes' cores
    assert row["images_per_s"] > 0 and row["plain_images_per_s"] > 0 and 0 < row["fraction_of_peak"] < 1
    assert row["speedup_over_plain"] == pytest.approx(row["images_per_s"] / row["plain_images_per_s"], rel=0.01)
    assert row["speedup_per_block_pair"] > 0 and row["peak_matmul_gflop_s"] > 0


@pytest.mark.slow
def test_train_throughput_on_mnist_images_says_so(mnist_dir):
    row = _run("train_throughput.py", "--images", "mnist", "--data-dir", str(mnist_dir), "--batches", "2", "--repeats", "1",
               "--peak-size", PEAK)
    assert row["images"] == "mnist" and row["images_per_s"] > 0


def test_benchmark_images_are_mnist_or_random(mnist_dir):
    import torch

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from train_throughput import image_set
    from learner.config import TrainConfig

    mnist = image_set("mnist", 16, torch.Generator().manual_seed(0), TrainConfig(data_dir=str(mnist_dir)))
    assert mnist.images.shape == (16, 1, 28, 28) and (mnist.images == 0).float().mean() > 0.5  # the blank border
    rand = image_set("random", 16, torch.Generator().manual_seed(0))
    assert rand.images.shape == (16, 1, 28, 28) and not (rand.images == 0).any()
    with pytest.raises(ValueError, match="--images"):
        image_set("cifar", 4, torch.Generator())


def _plain_twin(stage: int, policy_trains: str, window: int = 4, **sizes: int):
    """A plain_reference network and a maic AgentNet with the same weights, the same modules training."""
    import torch

    sys.path.insert(0, str(ROOT / "benchmarks"))
    import plain_reference as plain
    from agents.config import ModelConfig
    from agents.net import AgentNet
    from learner.config import TrainConfig
    from learner.train import make_optimizer

    torch.manual_seed(0)
    ref, _ = plain.make(window, stage, policy_trains=policy_trains, **sizes)
    net = AgentNet(ModelConfig(window=window, channels=1, image_height=28, image_width=28, **sizes))
    cells = ("belief", "decision")
    state = {k: v for k, v in ref.state_dict().items() if k.split(".")[0] not in cells}
    assert net.load_state_dict(state, strict=False).unexpected_keys == []
    for name in cells:
        getattr(net, name).load_lstm_cell(getattr(ref, name))
    make_optimizer(net, stage, TrainConfig(policy_trains=policy_trains))  # sets maic's requires_grad as training does
    return plain, ref, net


def _gated_grads(cell):
    """An nn.LSTMCell's gradients in agents/net.GatedCell's layout (gate order i, f, o, g; [b, λ] | [d̄, h])."""
    import torch

    n = cell.hidden_size
    order = torch.cat([torch.arange(0, 2 * n), torch.arange(3 * n, 4 * n), torch.arange(2 * n, 3 * n)])
    w = cell.weight_ih.grad[order]
    return {"percept_weight": torch.cat([w[:, :n], w[:, 2 * n:]], dim=1),
            "recurrent_weight": torch.cat([w[:, n:2 * n], cell.weight_hh.grad[order]], dim=1),
            "bias": cell.bias_ih.grad[order]}


@pytest.mark.parametrize("stage,policy_trains,reward_kind,baseline,layout", [
    (1, "decision", "l2", False, "inner"), (1, "decision", "ce", True, "random"),
    (2, "decision", "l2", False, "inner"), (2, "decision", "ce", True, "random"),
    (2, "all", "l2", False, "inner"), (2, "all", "l2-softmax", True, "corners")])
def test_plain_reference_computes_maics_loss_and_gradients(stage, policy_trains, reward_kind, baseline, layout):
    """The yardstick is the same update: same weights and draws give maic's loss and gradients."""
    import torch

    from agents import world
    from agents.config import WorldConfig
    from agents.graph import load_graph
    from learner.loss import generalized_pg_loss, reward
    from learner.rollout import rollout

    sizes = dict(hidden=16, message=5, conv1=4, conv2=6)
    plain, ref, net = _plain_twin(stage, policy_trains, **sizes)
    g = torch.Generator().manual_seed(3)
    B, R, N, T, f = 3, 4, 3, 5, 4
    images, labels = torch.rand(B, 1, 28, 28, generator=g), torch.randint(0, 10, (B,), generator=g)
    pose0 = world.initial_poses(layout, B * R, N, 28, 28, f, g).view(B, R, N, 2)
    mix = load_graph("directed-ring", N).mix_matrix()
    drawn = plain.draws(stage, T, B * R * N, g)
    draw = dict(actions=drawn.view(T - 1, B, R, N)) if stage == 1 else dict(noise=drawn.view(T - 1, B, R, N))
    out = rollout(net, images, pose0, mix, WorldConfig(window=f, horizon=T, layout=layout),
                  "uniform" if stage == 1 else "sample", **draw)
    want = generalized_pg_loss(out.log_prob, reward(out.q_bar, labels, reward_kind), baseline)
    got = plain.loss_of(ref, images, labels, pose0, mix, T, f, stage, drawn, reward_kind, baseline)
    assert torch.allclose(got, want, atol=1e-6, rtol=1e-5)
    want.backward()
    got.backward()
    trained = plain.trained_modules(stage, policy_trains)
    compared = 0
    for name in trained:
        mine, theirs = getattr(net, name), getattr(ref, name)
        ours = _gated_grads(theirs) if name in ("belief", "decision") else dict(theirs.named_parameters())
        for key, p in mine.named_parameters():
            other = ours[key] if name in ("belief", "decision") else ours[key].grad
            # float32 noise: 1.1e-4 of a 4e-6 gradient (cancelling terms) on an AVX-512 host
            assert (p.grad - other).abs().max() <= 1e-4 * other.abs().max() + 1e-9, (name, key)
            compared += 1
    assert compared == sum(1 for name in trained for _ in getattr(net, name).parameters())
    assert all(p.grad is None for p in ref.parameters() if not p.requires_grad)
    if stage == 2:  # the policy-gradient term moved something: the check above is not vacuous
        assert ref.policy[-1].weight.grad.abs().sum() > 0


def test_time_to_accuracy_sums_training_seconds_and_takes_each_stages_accuracy(tmp_path):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from time_to_accuracy import curve

    rows = [{"epoch": 1, "stage": 1, "train_seconds": 30.0, "test_greedy": 0.5, "test_uniform": 0.8},
            {"epoch": 2, "stage": 2, "train_seconds": 90.0, "test_greedy": 0.97, "test_uniform": 0.7}]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    minutes, accuracy = curve(tmp_path)
    assert minutes == [0.5, 2.0] and accuracy == pytest.approx([80.0, 97.0])  # random walks in stage 1, then the policy


def test_agent_loop_times_an_agent_with_and_without_shared_percepts(mnist_dir, monkeypatch):
    monkeypatch.setenv("MAIC_DATA_DIR", str(mnist_dir))
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    from agent_loop import main
    from agents import episode

    real = episode.SeenPercepts
    rows = main(["--batch-size", "4", "--rollouts", "3", "--batches", "12", "--policies", "sample,greedy"])
    assert [r["policy"] for r in rows] == ["sample", "greedy"] and all(r["rows"] == 12 for r in rows)
    assert all(len(r["ms_per_batch"]) == 3 and t > 0 for r in rows for t in r["ms_per_batch"].values())
    assert episode.SeenPercepts is real  # the loop is left as it was


def test_as_maic_inverts_plain_state_exactly():
    import torch

    sys.path.insert(0, str(ROOT / "benchmarks"))
    import plain_reference as plain
    from agents.config import ModelConfig
    from agents.net import AgentNet
    from train_throughput import as_maic, plain_state

    torch.manual_seed(3)
    net = AgentNet(ModelConfig())
    twin = plain.PlainAgent(4)
    twin.load_state_dict(plain_state(net))
    back = as_maic(twin, net)
    assert back.state_dict().keys() == net.state_dict().keys()
    for name, value in net.state_dict().items():
        assert torch.equal(back.state_dict()[name], value), name


@pytest.mark.slow
def test_stage2_course_trains_both_copies_from_one_checkpoint(mnist_dir, tmp_path):
    row = _run("stage2_course.py", "--init", "models/mnist-f4t7.pt", "--data-dir", str(mnist_dir), "--epochs", "0.0005",
               "--test-images", "40", "--reward", "ce", "--baseline", "--policy-trains", "all", "--plot", str(tmp_path / "ms.png"))
    assert (tmp_path / "ms.png").read_bytes()[:4] == b"\x89PNG"
    assert row["updates"] == 7 and row["clock"] == "cpu" and row["policy_trains"] == "all" and row["baseline"] and row["batch_size"] == 4
    assert row["maic_s"] > 0 and row["plain_s"] > 0 and len(row["speedup_by_tenth"]) == 7  # 7 updates: tenths of one
    assert row["speedup_over_plain"] == pytest.approx(row["plain_s"] / row["maic_s"], rel=0.1)
    assert all(0 <= a <= 1 for a in row["greedy_accuracy"].values()) and set(row["loss_last_tenth"]) == {"maic", "plain"}


def test_matmul_floor_counts_products_by_shape_and_layout():
    import torch

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from matmul_floor import Products, operand

    a, b, c = torch.rand(5, 3), torch.rand(3, 4), torch.rand(4, 5)
    with Products() as products:
        a @ b
        a @ b
        torch.addmm(torch.zeros(3), c.t(), torch.rand(3, 4).t())  # both operands transposed in memory
        torch.nn.functional.linear(a, torch.rand(4, 3))  # a weight (out, in): read transposed
        with torch.autocast("cpu", dtype=torch.bfloat16):
            a @ b
    f32, bf16 = torch.float32, torch.bfloat16
    assert products.calls == {((5, 3), (3, 4), False, False, f32): 2, ((5, 4), (4, 3), True, True, f32): 1,
                              ((5, 3), (3, 4), False, True, f32): 1, ((5, 3), (3, 4), False, False, bf16): 1}
    assert operand((5, 3), True).shape == (5, 3) and operand((5, 3), True).stride() == (1, 5)
    assert operand((5, 3), False, bf16).dtype == bf16


@pytest.mark.slow
def test_matmul_floor_reports_both_updates():
    row = _run("matmul_floor.py", "--stage", "1")
    assert row["stage"] == 1 and row["batch_size"] == 4
    for name in ("maic", "plain"):
        assert row[f"{name}_products"] > 0 and row[f"{name}_floor_ms"] > 0 and row[f"{name}_matmul_mflop"] > 0
        assert row[f"{name}_gflop_s"] == pytest.approx(row[f"{name}_matmul_mflop"] / row[f"{name}_floor_ms"], rel=0.05)
