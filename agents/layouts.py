"""The initial layouts' names and explicit "y,x;y,x" poses: torch-free, so the options can be checked
(learner/config.py) in a process that never loads torch; agents/world.py places the agents by them."""
from __future__ import annotations

LAYOUTS = ("inner", "inner-random", "centre", "corners", "spread", "random")


def parse_layout(layout: str) -> list[tuple[int, int]] | None:
    """An explicit layout "y,x;y,x;..." as a list of poses, or None for a named layout."""
    if layout in LAYOUTS:
        return None
    try:
        poses = [tuple(int(v) for v in part.split(",")) for part in layout.split(";") if part.strip()]
    except ValueError:
        poses = []
    if not poses or any(len(p) != 2 for p in poses):
        raise ValueError(
            f"initial layout {layout!r} is neither one of {', '.join(LAYOUTS)} nor a list 'y,x;y,x;...'"
        )
    return [(p[0], p[1]) for p in poses]
