"""Registers the MuJoCo benchmarks with the env registry (imported by ``envs``)."""

from __future__ import annotations

from envs import register
from envs.locobot import LocobotEnv
from envs.pusher import PusherEnv

register("locobot", LocobotEnv)
register("pusher", PusherEnv)
