"""Optional TensorBoard scalars (`--tensorboard`): the same numbers as the JSONL records, which stay
the record; this is only a view for people who already watch runs in TensorBoard.

`open_writer(False, ...)` is a writer that does nothing (the default, so training with it off runs
exactly the code it ran before). With it on, the events go to `<out>/tensorboard/`; a missing
`tensorboard` package is a one-line TensorBoardMissing naming the extra to install.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Mapping

SUBDIR = "tensorboard"
EXTRA_HINT = 'pip install "maic[tensorboard]" (or pip install tensorboard)'


class TensorBoardMissing(RuntimeError):
    """--tensorboard without the tensorboard package."""


def require() -> None:
    """Raise TensorBoardMissing unless torch.utils.tensorboard can be imported."""
    try:
        import torch.utils.tensorboard  # noqa: F401  (needs the tensorboard package)
    except ImportError:
        raise TensorBoardMissing(f"--tensorboard: the tensorboard package is not installed; {EXTRA_HINT}") from None


class Writer:
    """Scalars under `prefix/name`; every method is a no-op when the writer is off."""

    def __init__(self, log_dir: str | Path | None = None):
        self._w = None
        self._last_time = 0.0
        self.step = 0  # the next update's number (the trainer counts it)
        if log_dir is not None:
            require()
            from torch.utils.tensorboard import SummaryWriter

            self._w = SummaryWriter(log_dir=str(log_dir))
            self._last_time = time.perf_counter()

    @property
    def on(self) -> bool:
        return self._w is not None

    def scalars(self, prefix: str, values: Mapping[str, float], step: int) -> None:
        if self._w is None:
            return
        for name, value in values.items():
            self._w.add_scalar(f"{prefix}/{name}", float(value), step)

    def update(self, images: int, **values: float) -> None:
        """Update number `step` (then counted on): `values` plus images/s since the previous update."""
        if self._w is None:
            return
        now = time.perf_counter()
        seconds, self._last_time = now - self._last_time, now
        self.scalars("update", {**values, "images_per_s": images / seconds if seconds > 0 else 0.0}, self.step)
        self.step += 1

    def restart_clock(self) -> None:
        """Start the images/s clock anew (an epoch's first update should not count the evaluation before it)."""
        if self._w is not None:
            self._last_time = time.perf_counter()

    def flush(self) -> None:
        if self._w is not None:
            self._w.flush()

    def close(self) -> None:
        if self._w is not None:
            self._w.close()
            self._w = None


def open_writer(enabled: bool, out: str | Path) -> Writer:
    """A writer into `<out>/tensorboard/` when `enabled`, else one that does nothing."""
    return Writer(Path(out) / SUBDIR if enabled else None)
