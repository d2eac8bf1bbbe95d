"""Goal-conditioned, reset-free environments and the registry the CLI uses.

Importing ``envs`` also registers every env with Gymnasium (``GYMNASIUM_IDS``), so
``gymnasium.make("gear/FourRooms-v0")`` works after ``import envs`` (or in one step:
``gymnasium.make("envs:gear/FourRooms-v0")``), with the env's episode length as
``max_episode_steps``."""

from __future__ import annotations

import threading
from typing import Callable

from envs.base import EnvSpec, GoalEnv

_REGISTRY: dict[str, Callable[[], GoalEnv]] = {}


def register(name: str, factory: Callable[[], GoalEnv]) -> None:
    _REGISTRY[name] = factory


def available_envs() -> list[str]:
    _load_builtin()
    return sorted(_REGISTRY)


def make_env(name: str, oracle: str = "") -> GoalEnv:
    """Build the env registered as ``name``, with its synthetic human ``oracle`` (one of
    its spec's ``oracles``; empty: the env's default); unknown names get a clear error."""
    _load_builtin()
    if name not in _REGISTRY:
        raise ValueError(f"unknown env {name!r}; accepted: {', '.join(sorted(_REGISTRY))}")
    if not oracle:
        return _REGISTRY[name]()
    accepted = env_spec(name).oracles
    if oracle not in accepted:
        raise ValueError(f"unknown oracle {oracle!r} for env {name!r}; accepted: "
                         f"{', '.join(accepted) if accepted else 'none (the env has one, left empty)'}")
    return _REGISTRY[name](oracle=oracle)


def env_spec(name: str) -> EnvSpec:
    """The static facts of env ``name`` (without building it when its class says them)."""
    _load_builtin()
    spec = getattr(_REGISTRY.get(name), "spec_", None)
    return spec if isinstance(spec, EnvSpec) else make_env(name).spec_


JITTER_HOOKS = ("jitter_keeps", "goes_nowhere", "slid_moves", "falls_short")


def jitter_checks(name: str, hooks: tuple[str, ...] = JITTER_HOOKS[:3]) -> tuple:
    """Env ``name``'s checks of jittered training states, the ``hooks`` named (by default
    ``GoalEnv.jitter_keeps``, ``GoalEnv.goes_nowhere``, ``GoalEnv.slid_moves``; also
    ``GoalEnv.falls_short``), each None where the env has none."""
    unknown = [h for h in hooks if h not in JITTER_HOOKS]
    if unknown:
        raise ValueError(f"jitter_checks: unknown hook(s) {unknown!r}, accepted: {', '.join(JITTER_HOOKS)}")
    return tuple(_class_fact(name, hook) for hook in hooks)


def _class_fact(name: str, attribute: str, default=None):
    """A class-level fact (``GoalEnv`` attribute) of env ``name``'s registered factory,
    read without building the env; ``default`` where it has none."""
    _load_builtin()
    return getattr(_REGISTRY.get(name), attribute, default)


def env_made_moves(name: str):
    """Env ``name``'s ``GoalEnv.made_moves`` (states, actions, next_states -> the actions
    naming the moves made), None where it has none."""
    return _class_fact(name, "made_moves")


def has_teleop(name: str) -> bool:
    """Whether env ``name`` has a teleoperation script (demonstrations for a warm start)."""
    return bool(_class_fact(name, "has_teleop", False))


def takes_disturbances(name: str) -> bool:
    """Whether env ``name``'s teleoperation script plans again after a move it did not
    choose (demos with ``demo_noise``)."""
    return bool(_class_fact(name, "teleop_takes_disturbances", False))


def teleop_envs() -> list[str]:
    return [n for n in available_envs() if has_teleop(n)]


_BUILTIN_LOADED = False
_BUILTIN_LOCK = threading.RLock()


def _load_builtin() -> None:
    # a flag, not "is the registry empty": importing envs.mujoco_envs first registers the
    # MuJoCo envs, and Four Rooms must still be registered after it; set once the
    # imports are done, under a lock (a sweep's runs on threads ask at the same time)
    global _BUILTIN_LOADED
    if _BUILTIN_LOADED:
        return
    with _BUILTIN_LOCK:
        if _BUILTIN_LOADED:
            return
        from envs.four_rooms import FourRoomsEnv

        if "four_rooms" not in _REGISTRY:
            register("four_rooms", FourRoomsEnv)
        try:  # the MuJoCo benchmarks register themselves when their modules exist
            from envs import mujoco_envs  # noqa: F401
        except ImportError:
            pass
        _BUILTIN_LOADED = True


# gear name -> (Gymnasium id, entry point, episode length: the env's own spec_.episode_length,
# written here so that registering imports no simulator; a test keeps the two equal)
GYMNASIUM_IDS: dict[str, tuple[str, str, int]] = {
    "four_rooms": ("gear/FourRooms-v1", "envs.four_rooms:FourRoomsEnv", 100),
    "locobot": ("gear/LoCoBot-v0", "envs.locobot:LocobotEnv", 40),
    "pusher": ("gear/BlockPusher-v0", "envs.pusher:PusherEnv", 75),
    "kitchen": ("gear/Kitchen-v1", "envs.kitchen:KitchenEnv", 100),
}


def _register_gymnasium_ids() -> None:
    import importlib.util

    import gymnasium

    for name, (gym_id, entry_point, steps) in GYMNASIUM_IDS.items():
        if name == "kitchen" and importlib.util.find_spec("gymnasium_robotics") is None:
            continue
        if gym_id not in gymnasium.registry:
            gymnasium.register(id=gym_id, entry_point=entry_point, max_episode_steps=steps)
    # v0: Four Rooms before its walls were sealed at the arena's edge (a gap at each
    # end that meets the edge); kept to reproduce data stored then
    if "gear/FourRooms-v0" not in gymnasium.registry:
        gymnasium.register(id="gear/FourRooms-v0", entry_point="envs.four_rooms:FourRoomsEnv",
                           max_episode_steps=100, kwargs={"edge_gaps": True})
    # Four Rooms with its walls' ends closed (a move touching a door's corner is blocked):
    # measured, not gear's Four Rooms (bench/RESULTS.md, "Four Rooms with closed wall ends")
    if "gear/FourRoomsClosedEnds-v0" not in gymnasium.registry:
        gymnasium.register(id="gear/FourRoomsClosedEnds-v0", entry_point="envs.four_rooms:FourRoomsEnv",
                           max_episode_steps=100, kwargs={"closed_ends": True})
    # v0: Kitchen without the door stop (the asset's range: the door could swing out of reach)
    if "gear/Kitchen-v1" in gymnasium.registry and "gear/Kitchen-v0" not in gymnasium.registry:
        gymnasium.register(id="gear/Kitchen-v0", entry_point="envs.kitchen:KitchenEnv",
                           max_episode_steps=100, kwargs={"door_stop": False})


_register_gymnasium_ids()

__all__ = ["EnvSpec", "GoalEnv", "available_envs", "env_spec", "has_teleop", "JITTER_HOOKS", "jitter_checks", "make_env", "teleop_envs", "register", "GYMNASIUM_IDS"]
