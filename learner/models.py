"""Shipped models: turn a short name ("mnist-f4t7") or a path into a checkpoint file.

maic ships small trained checkpoints in the repository's ``models/`` folder (models/README.md is
their model card), so that ``maic eval``, ``maic show`` and ``maic swarm --eval`` work right after
install without a training run. A checkout or an editable install (``pip install -e .``) reads them
from ``models/`` beside the packages; a wheel installs them as data files under
``<prefix>/share/maic/models/`` (pyproject.toml, ``[tool.setuptools.data-files]``), because
``models/`` is not a Python package and a top-level package with so generic a name could clash.

``resolve_model(spec)``: a *name* is a spec without a path separator and without the ``.pt``
suffix; it names ``models/<name>.pt`` when such a file is shipped. Anything else, or a name that no
shipped model has, is a path (``~`` expanded). A spec that is neither is a one-line
ModelNotFound (a CheckpointError, so the CLI prints it like any bad checkpoint) listing the shipped
names.
"""
from __future__ import annotations

import os
import site
import sys
import sysconfig
from pathlib import Path

from learner.checkpoint import CheckpointError

SUFFIX = ".pt"
REPO_MODELS = Path(__file__).resolve().parents[1] / "models"
INSTALLED = Path("share") / "maic" / "models"


class ModelNotFound(CheckpointError):
    """Neither a shipped model's name nor an existing checkpoint file."""


def model_dirs() -> list[Path]:
    """Folders that may hold shipped models, in lookup order (existing ones only, no duplicates)."""
    roots = [sys.prefix, sysconfig.get_path("data")]
    user = getattr(site, "USER_BASE", None)
    if user:
        roots.append(user)
    candidates = [REPO_MODELS] + [Path(r) / INSTALLED for r in roots if r]
    seen, out = set(), []
    for d in candidates:
        key = d.resolve() if d.exists() else d
        if d.is_dir() and key not in seen:
            seen.add(key)
            out.append(d)
    return out


def shipped_models() -> dict[str, Path]:
    """{name: path} of every shipped checkpoint; the first folder of model_dirs() wins a name."""
    found: dict[str, Path] = {}
    for d in model_dirs():
        for p in sorted(d.glob("*" + SUFFIX)):
            if p.is_file():
                found.setdefault(p.stem, p)
    return found


def is_name(spec: str) -> bool:
    """Whether `spec` is written as a model name (no path separator, no .pt), not as a path."""
    seps = [os.sep] + ([os.altsep] if os.altsep else [])
    return bool(spec) and not any(s in spec for s in seps) and not spec.endswith(SUFFIX)


def resolve_model(name_or_path: str | os.PathLike) -> Path:
    """The checkpoint file that `name_or_path` means; see the module docstring."""
    spec = os.fspath(name_or_path)
    if is_name(spec):
        shipped = shipped_models()
        if spec in shipped:
            return shipped[spec]
    path = Path(spec).expanduser()
    if path.is_file():
        return path
    names = ", ".join(sorted(shipped_models())) or "none found"
    what = "no shipped model and no file" if is_name(spec) else "no such checkpoint"
    raise ModelNotFound(f"{spec}: {what} (shipped models: {names}; or give the path of a .pt checkpoint)")
