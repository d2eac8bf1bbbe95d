"""Registers the MuJoCo benchmarks with the env registry (imported by ``envs``).

The kitchen needs the Franka kitchen assets of ``gymnasium-robotics``; it is registered
only when that package is installed, so the other envs work without it.
"""

from __future__ import annotations

import importlib.util

from envs import register
from envs.locobot import LocobotEnv
from envs.pusher import PusherEnv

register("locobot", LocobotEnv)
register("pusher", PusherEnv)

if importlib.util.find_spec("gymnasium_robotics") is not None:
    from envs.kitchen import KitchenEnv

    register("kitchen", KitchenEnv)
