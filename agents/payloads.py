"""Whole-payload checks of what the world and the learner send, made on arrival, before a payload
can displace anything in a receiver's mailbox.

bus/wire.py's `decode` checks a payload on its own terms (types, dtypes, numbers of dimensions);
these check what only a receiver knows: that the tensors of one payload agree with each other, with
the graph's N and with the network (when the receiver has one). A payload that fails is a
WireError, which the listener drops and counts, so a malformed `episodes` payload can no longer
abort the batch being run (docs/WIRE.md, "What a receiver checks").
"""
from __future__ import annotations

import torch

from agents.config import ModelConfig
from agents.net import AgentNet
from bus.wire import WireError

MAX_HORIZON = 10_000  # steps per episode at most: a step message naming a later step is dropped (agents/node.py)
MAX_ROUNDS = 1_000_000


def check_episodes(ep: dict, n: int, cfg: ModelConfig | None = None) -> None:
    """An `episodes` payload whose tensors fit each other, N agents and (if known) the network; else WireError."""
    images, poses0, ids = ep["images"], ep["poses0"], ep["image_ids"]
    B, C, H, W = images.shape
    if B < 1 or tuple(ids.shape) != (B,) or poses0.shape[0] != B or poses0.shape[1] < 1:
        raise WireError(f"poses0 {tuple(poses0.shape)} / image_ids {tuple(ids.shape)} do not fit {B} images")
    if poses0.shape[2] != n or poses0.shape[3] != 2:
        raise WireError(f"poses0 {tuple(poses0.shape)}: not (B, R, {n} agents, 2)")
    f = ep["window"]
    if not 1 <= f <= min(H, W) or not 1 <= ep["horizon"] <= MAX_HORIZON or not 0 <= ep["stride"] <= max(H, W):
        raise WireError(f"window {f}, stride {ep['stride']}, horizon {ep['horizon']} do not fit {H}x{W} images")
    if not ep["tol"] > 0 or not 1 <= ep["max_rounds"] <= MAX_ROUNDS or ep["version"] < 0 or ep["slot"] < 0:
        raise WireError(f"tol {ep['tol']}, max_rounds {ep['max_rounds']}, version {ep['version']}, slot {ep['slot']}")
    if bool((poses0 < 0).any()) or bool((poses0[..., 0] > H - f).any()) or bool((poses0[..., 1] > W - f).any()):
        raise WireError("initial poses outside the image")
    if bool((ids < 0).any()) or not bool(torch.isfinite(images).all()):
        raise WireError("negative image ids or non-finite pixels")
    if cfg is not None:
        fits_network(ep, cfg)


def fits_network(ep: dict, cfg: ModelConfig) -> None:
    """The network part of check_episodes: images and window the network takes; else WireError.
    An agent that had no weights when the payload arrived checks this part alone before running it."""
    (C, H, W), f = ep["images"].shape[1:], ep["window"]
    if (C, H, W) != (cfg.channels, cfg.image_height, cfg.image_width) or f != cfg.window:
        raise WireError(f"images {(C, H, W)} / window {f}, the network takes "
                        f"{(cfg.channels, cfg.image_height, cfg.image_width)} / {cfg.window}")


class WeightsCheck:
    """`weights` payloads that load: a model config that parses and tensors of its network's names,
    shapes and dtypes, all finite. The expected shapes are computed once per model config."""

    def __init__(self) -> None:
        self._shapes: dict[tuple, dict[str, tuple[tuple[int, ...], torch.dtype]]] = {}

    def __call__(self, msg: dict) -> ModelConfig:
        try:
            cfg = ModelConfig.from_dict(msg["model_config"])
        except Exception as exc:
            raise WireError(f"weights version {msg['version']}: model config does not parse ({exc})") from None
        key = tuple(sorted(cfg.to_dict().items()))
        if key not in self._shapes:
            if len(self._shapes) > 8:
                self._shapes.clear()
            try:
                net = AgentNet(cfg)
            except Exception as exc:
                raise WireError(f"weights version {msg['version']}: no network for that config ({exc})") from None
            self._shapes[key] = {k: (tuple(v.shape), v.dtype) for k, v in net.state_dict().items()}
        want, got = self._shapes[key], msg["tensors"]
        if set(got) != set(want):
            raise WireError(f"weights version {msg['version']}: tensors {sorted(set(got) ^ set(want))[:4]} differ")
        for name, t in got.items():
            if (tuple(t.shape), t.dtype) != want[name] or (t.is_floating_point() and not bool(torch.isfinite(t).all())):
                raise WireError(f"weights version {msg['version']}: {name} {tuple(t.shape)} {t.dtype}, "
                                f"expected {want[name][0]} {want[name][1]}, finite")
        return cfg


def trajectory_shape_error(p: dict, horizon: int, rows: int, classes: int) -> str:
    """Why one agent's trajectory tensors do not have the shapes of a batch of `rows` episodes of
    `horizon` steps ('' when they do): poses (T, G, 2), actions (T−1, G), log_prob (G,), q (G, M)."""
    T, G = horizon, rows
    want = {"poses": (T, G, 2), "actions": (T - 1, G), "log_prob": (G,), "q": (G, classes)}
    for name, shape in want.items():
        if tuple(p[name].shape) != shape:
            return f"{name} of shape {tuple(p[name].shape)}, expected {shape}"
    return ""


def trajectory_fits(p: dict, ep: dict, cfg: ModelConfig) -> str:
    """Why agent p['sender']'s trajectory does not fit the batch `ep` ('' when it fits)."""
    B, R = ep["poses0"].shape[:2]
    G = B * R
    wrong = trajectory_shape_error(p, ep["horizon"], G, cfg.classes)
    if wrong:
        return wrong
    if p["policy"] != ep["policy"]:
        return f"policy {p['policy']}, the batch's is {ep['policy']}"
    if not (bool(torch.isfinite(p["log_prob"]).all()) and bool(torch.isfinite(p["q"]).all())):
        return "non-finite log_prob or q"
    if len(p["actions"].reshape(-1)) and not 0 <= int(p["actions"].min()) <= int(p["actions"].max()) < cfg.actions:
        return f"actions outside 0..{cfg.actions - 1}"
    i = p["sender"]
    if not torch.equal(p["poses"][0], ep["poses0"][:, :, i].reshape(G, 2)):
        return "its first poses are not the batch's initial poses"
    return ""
