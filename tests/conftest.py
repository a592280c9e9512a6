"""Shared test set-up: loopback-only ROS 2 discovery, one torch thread per test process."""

from __future__ import annotations

import os

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("MAVLINK20", "1")

try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # the onboard-only install has no torch
    pass
