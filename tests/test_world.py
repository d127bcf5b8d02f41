"""agents/world.py: the observation window o(I, p), the motion map g(p, a), poses and layouts."""
from __future__ import annotations

import pytest
import torch

from agents import world
from agents.world import DOWN, LEFT, RIGHT, UP

DELTA = {UP: (-1, 0), DOWN: (1, 0), LEFT: (0, -1), RIGHT: (0, 1)}


def _images(count, channels, height, width, seed=0):
    return torch.rand(count, channels, height, width, generator=torch.Generator().manual_seed(seed))


def _all_poses(height, width, window):
    return [(y, x) for y in range(height - window + 1) for x in range(width - window + 1)]


# ---------------------------------------------------------------------------------------------- observe


@pytest.mark.parametrize(
    "channels,height,width,window",
    [(1, 28, 28, 4), (3, 7, 10, 3), (2, 9, 5, 5), (1, 6, 6, 6), (3, 5, 8, 1), (1, 11, 4, 2)],
)
def test_observe_equals_hand_sliced_patch_at_every_pose(channels, height, width, window):
    """Every pose (so every border and corner), every image, rows in shuffled order."""
    images = _images(3, channels, height, width)
    poses = _all_poses(height, width, window)
    rows = [(b, y, x) for b in range(3) for (y, x) in poses]
    perm = torch.randperm(len(rows), generator=torch.Generator().manual_seed(1)).tolist()
    rows = [rows[i] for i in perm]
    index = torch.tensor([b for b, _, _ in rows])
    pose = torch.tensor([(y, x) for _, y, x in rows])
    out = world.observe(images, index, pose, window)
    assert out.shape == (len(rows), channels, window, window)
    for r, (b, y, x) in enumerate(rows):
        assert torch.equal(out[r], images[b, :, y : y + window, x : x + window]), (b, y, x)


def test_observe_corners_of_a_non_square_multichannel_image_explicitly():
    # pixel value encodes (channel, y, x), so a transposed or shifted window cannot pass
    C, H, W, f = 3, 6, 9, 2
    c, y, x = torch.meshgrid(torch.arange(C), torch.arange(H), torch.arange(W), indexing="ij")
    image = (100 * c + 10 * y + x).float()[None]
    corners = torch.tensor([[0, 0], [0, W - f], [H - f, 0], [H - f, W - f]])
    out = world.observe(image, torch.zeros(4, dtype=torch.long), corners, f)
    assert out[0, 2].tolist() == [[200, 201], [210, 211]]
    assert out[1, 0].tolist() == [[7, 8], [17, 18]]
    assert out[2, 1].tolist() == [[140, 141], [150, 151]]
    assert out[3, 1].tolist() == [[147, 148], [157, 158]]


# ---------------------------------------------------------------------------------------------- move


@pytest.mark.parametrize(
    "height,width,window,stride",
    [(28, 28, 4, 4), (10, 12, 4, 3), (9, 13, 3, 1), (8, 11, 2, 5), (7, 7, 3, 6)],
)
def test_move_at_every_pose_and_action(height, width, window, stride):
    """A move is taken iff it keeps the window inside the image; otherwise the pose stays."""
    poses = _all_poses(height, width, window)
    hi_y, hi_x = height - window, width - window
    for action, (dy, dx) in DELTA.items():
        old = torch.tensor(poses)
        new = world.move(old, torch.full((len(poses),), action), stride, height, width, window)
        assert new.dtype == torch.long and torch.equal(old, torch.tensor(poses))  # input untouched
        for (y, x), (ny, nx) in zip(poses, new.tolist()):
            ty, tx = y + dy * stride, x + dx * stride
            if 0 <= ty <= hi_y and 0 <= tx <= hi_x:
                assert (ny, nx) == (ty, tx), (y, x, action)
            else:
                assert (ny, nx) == (y, x), (y, x, action)


def test_move_hand_cases_stride_differs_from_window():
    # 10x12 image, f = 4: poses 0..6 x 0..8; stride 3
    H, W, f, s = 10, 12, 4, 3
    cases = [
        ((0, 0), UP, (0, 0)), ((0, 0), LEFT, (0, 0)), ((0, 0), DOWN, (3, 0)), ((0, 0), RIGHT, (0, 3)),
        ((6, 8), DOWN, (6, 8)), ((6, 8), RIGHT, (6, 8)), ((6, 8), UP, (3, 8)), ((6, 8), LEFT, (6, 5)),
        ((0, 8), UP, (0, 8)), ((0, 8), RIGHT, (0, 8)), ((0, 8), DOWN, (3, 8)), ((0, 8), LEFT, (0, 5)),
        ((6, 0), DOWN, (6, 0)), ((6, 0), LEFT, (6, 0)), ((6, 0), UP, (3, 0)), ((6, 0), RIGHT, (6, 3)),
        ((5, 7), DOWN, (5, 7)), ((5, 7), RIGHT, (5, 7)),  # 8 > 6 and 10 > 8: a partial move is not taken
        ((2, 2), UP, (2, 2)), ((2, 2), LEFT, (2, 2)),  # -1 < 0
        ((3, 3), UP, (0, 3)), ((3, 3), DOWN, (6, 3)), ((3, 3), LEFT, (3, 0)), ((3, 3), RIGHT, (3, 6)),
    ]
    old = torch.tensor([c[0] for c in cases])
    actions = torch.tensor([c[1] for c in cases])
    new = world.move(old, actions, s, H, W, f)
    assert new.tolist() == [list(c[2]) for c in cases]


# ---------------------------------------------------------------------------------------------- normalise_pose


@pytest.mark.parametrize("height,width,window", [(28, 28, 4), (10, 16, 4), (9, 7, 3)])
def test_normalise_pose_maps_extremes_to_minus_and_plus_one(height, width, window):
    hi_y, hi_x = height - window, width - window
    poses = torch.tensor([[0, 0], [hi_y, hi_x], [0, hi_x], [hi_y, 0]])
    out = world.normalise_pose(poses, height, width, window)
    assert out.dtype == torch.float32
    assert torch.equal(out, torch.tensor([[-1.0, -1.0], [1.0, 1.0], [-1.0, 1.0], [1.0, -1.0]]))
    every = world.normalise_pose(torch.tensor(_all_poses(height, width, window)), height, width, window)
    assert every.min() == -1 and every.max() == 1


def test_normalise_pose_midpoint_and_full_window():
    out = world.normalise_pose(torch.tensor([[3, 6]]), 10, 16, 4)  # spans 6 and 12
    assert torch.allclose(out, torch.zeros(1, 2))
    # a window as large as the image has a single pose: finite, not a division by zero
    assert torch.equal(world.normalise_pose(torch.tensor([[0, 0]]), 6, 6, 6), torch.tensor([[-1.0, -1.0]]))


# ---------------------------------------------------------------------------------------------- layouts

SHAPES = [(28, 28, 4), (10, 16, 4), (9, 7, 3), (28, 28, 12), (6, 6, 6), (28, 20, 1)]


@pytest.mark.parametrize("layout", world.LAYOUTS)
@pytest.mark.parametrize("height,width,window", SHAPES)
@pytest.mark.parametrize("agents", [1, 2, 3, 5, 8])
def test_named_layouts_stay_inside_the_image(layout, height, width, window, agents):
    gen = torch.Generator().manual_seed(3)
    poses = world.initial_poses(layout, 40, agents, height, width, window, gen)
    assert poses.shape == (40, agents, 2) and poses.dtype == torch.long
    assert poses[..., 0].min() >= 0 and poses[..., 0].max() <= height - window
    assert poses[..., 1].min() >= 0 and poses[..., 1].max() <= width - window
    if layout not in ("random", "inner-random"):  # deterministic: every episode alike
        assert torch.equal(poses, poses[:1].expand_as(poses))


def test_deterministic_layouts_by_hand():
    H, W, f = 10, 16, 4  # poses 0..6 x 0..12
    corners = world.initial_poses("corners", 2, 5, H, W, f)
    assert corners[0].tolist() == [[0, 0], [6, 12], [0, 12], [6, 0], [0, 0]]
    centre = world.initial_poses("centre", 2, 3, H, W, f)
    assert centre[0].tolist() == [[3, 6]] * 3
    for layout in ("inner", "spread"):
        poses = world.initial_poses(layout, 1, 4, 28, 28, 4)[0]
        assert len({tuple(p) for p in poses.tolist()}) == 4, layout  # the agents start apart


def test_inner_random_stays_in_the_central_box_and_random_covers_the_image():
    gen = torch.Generator().manual_seed(0)
    inner = world.initial_poses("inner-random", 2000, 2, 28, 28, 4, gen)
    # the window must lie inside rows/cols 4..23 (the middle 20/28): poses 4..20
    assert inner.min() == 4 and inner.max() == 20
    every = world.initial_poses("random", 2000, 2, 10, 16, 4, gen)
    assert every[..., 0].min() == 0 and every[..., 0].max() == 6  # both ends are drawn
    assert every[..., 1].min() == 0 and every[..., 1].max() == 12


@pytest.mark.parametrize("layout", ["random", "inner-random"])
def test_random_layouts_are_reproducible_per_seed(layout):
    def draw(seed):
        return world.initial_poses(layout, 30, 3, 28, 28, 4, torch.Generator().manual_seed(seed))

    a, b, c = draw(5), draw(5), draw(6)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    assert not torch.equal(a, a[:1].expand_as(a))  # drawn per episode


def test_explicit_layout_parses():
    poses = world.initial_poses("3,4;0,12", 5, 2, 10, 16, 4)
    assert poses.tolist() == [[[3, 4], [0, 12]]] * 5
    assert world.parse_layout(" 1, 2 ; 6,0 ;") == [(1, 2), (6, 0)]
    assert world.parse_layout("inner") is None


@pytest.mark.parametrize("bad", ["3,4;5", "a,b", "", ";", "1,2,3", "1;2", "inner,1", "1.5,2", "3,4 5,6"])
def test_malformed_explicit_layouts_raise_a_clear_error(bad):
    with pytest.raises(ValueError) as err:
        world.initial_poses(bad, 1, 2, 28, 28, 4)
    msg = str(err.value)
    assert repr(bad) in msg and "y,x;y,x" in msg and "inner" in msg


def test_explicit_layout_with_wrong_count_or_outside_raises():
    with pytest.raises(ValueError, match="lists 1 poses for 2 agents"):
        world.initial_poses("1,1", 1, 2, 28, 28, 4)
    with pytest.raises(ValueError, match=r"\(0,13\) is outside 0\.\.6 x 0\.\.12"):
        world.initial_poses("0,0;0,13", 1, 2, 10, 16, 4)
    with pytest.raises(ValueError, match="outside"):
        world.initial_poses("-1,0", 1, 1, 10, 16, 4)
    with pytest.raises(ValueError, match="does not fit"):
        world.initial_poses("inner", 1, 1, 10, 16, 11)
