#!/usr/bin/env bash
# Install maic and its test tools into the active Python environment.
# torch/torchvision are pinned here (not in pyproject.toml, which declares ranges) to the builds
# that install on the development machines; users with their own torch skip this line.
set -euo pipefail
python -m pip install -q --upgrade pip
python -m pip install -q "torch==2.14.1" "torchvision==0.29.1"
python -m pip install -q -e ".[test,tsne,tensorboard,secure,watch]"
