"""Shared test set-up: loopback-only ROS 2 discovery, one torch thread per test process."""

from __future__ import annotations

import os

from tools.monitor import ros_env

ros_env.apply(os.environ)  # ROS 2 sockets on 127.0.0.1 only, for the tests and every process they start
os.environ.setdefault("MAVLINK20", "1")

try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # the onboard-only install has no torch
    pass
