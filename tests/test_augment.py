"""--augment-shift: the shifted pixels, and the schedule's draws with and without it."""
from __future__ import annotations

import pytest
import torch

from learner.augment import batch_images, draw_shifts, shift_images
from learner.config import TrainConfig
from learner.schedule import epoch_batches


def shifted_by_loop(image: torch.Tensor, dy: int, dx: int) -> torch.Tensor:
    """The definition, pixel by pixel: out[y, x] = image[y - dy, x - dx] where that is inside, else 0."""
    C, H, W = image.shape
    out = torch.zeros_like(image)
    for y in range(H):
        for x in range(W):
            if 0 <= y - dy < H and 0 <= x - dx < W:
                out[:, y, x] = image[:, y - dy, x - dx]
    return out


@pytest.mark.parametrize("channels", [1, 3])
def test_shift_images_moves_each_image_by_its_own_shift(channels):
    gen = torch.Generator().manual_seed(0)
    images = torch.rand(6, channels, 7, 9, generator=gen)
    shifts = torch.tensor([[0, 0], [1, 0], [0, -2], [-3, 3], [2, 1], [-1, -1]])
    out = shift_images(images, shifts)
    for b in range(len(images)):
        assert torch.equal(out[b], shifted_by_loop(images[b], *shifts[b].tolist())), b
    assert out.is_contiguous() and torch.equal(images, torch.rand(6, channels, 7, 9, generator=torch.Generator().manual_seed(0)))


def test_no_shift_is_the_images_themselves_and_bad_shifts_are_refused():
    images = torch.rand(4, 1, 5, 5)
    assert torch.equal(shift_images(images, torch.zeros(4, 2, dtype=torch.long)), images)
    assert torch.equal(batch_images(images, torch.tensor([2, 0]), None), images[[2, 0]])
    with pytest.raises(ValueError, match="want"):
        shift_images(images, torch.zeros(3, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="out of its frame"):
        shift_images(images, torch.tensor([[0, 5], [0, 0], [0, 0], [0, 0]]))


def test_shifts_cover_the_range_and_nothing_else():
    shifts = draw_shifts(5000, 2, torch.Generator().manual_seed(1))
    assert shifts.dtype == torch.long and set(shifts.flatten().tolist()) == {-2, -1, 0, 1, 2}


def test_the_augmentation_draws_apart_from_the_schedules_other_draws():
    """Turning --augment-shift on changes no image order, pose or T of the run; the shifts are the same every
    time an epoch is made again (so --resume and a swarm's world agree) and new in every epoch."""
    plain = TrainConfig(horizon=5, horizon_min=2, rollouts=3, batch_size=16)
    shifted = TrainConfig(horizon=5, horizon_min=2, rollouts=3, batch_size=16, augment_shift=2)
    for epoch in (0, 1):
        a, b, c = (list(epoch_batches(cfg, epoch, 40, 28, 28)) for cfg in (plain, shifted, shifted))
        for x, y, z in zip(a, b, c):
            assert x.shifts is None and tuple(y.shifts.shape) == (len(y.image_ids), 2)
            assert torch.equal(x.image_ids, y.image_ids) and torch.equal(x.poses0, y.poses0) and x.horizon == y.horizon
            assert torch.equal(y.shifts, z.shifts)
    first, second = (torch.cat([b.shifts for b in epoch_batches(shifted, e, 40, 28, 28)]) for e in (0, 1))
    assert not torch.equal(first, second)
