"""Teleoperation of Kitchen: what a person at the keyboard would do with the 7 moves.

GEAR warm-starts the policy with "a few teleoperated or random trajectories". This
module stands in for the person: reading only the state (fingertip position, door
angle), it drives the fingertip with the env's own actions.

Opening (``direction`` 0), from a closed door (within ``CLOSED`` of 0 rad):

* *approach*: around the door's free edge into the slot behind the handle, one axis at
  a time: back off to ``y <= CLEAR_Y`` if in front of the door, up to ``APPROACH_Z``,
  right to ``APPROACH_X`` (clear of the door), forward to the slot's plane, down to the
  handle's height, then left into the slot;
* *pull along the arc* until the door is within ``ANGLE_MARGIN`` of the goal's angle
  (not merely inside the success tolerance): a pull straight back (-y) opens the door
  only to about -0.28 rad, where the handle, swinging left, slips off the fingertip. So
  the operator follows it: a step left (-x) whenever the fingertip lies more than half a
  step right of the hook (``kitchen.hook_point`` at the current angle), else a pull (-y).

Closing (1), from the hooked handle: the mirror image (+x when the fingertip lies half
a step left of the hook, else a push +y), until the door stops turning (the box's far
side holds the fingertip about 0.05 rad short of shut, within the goal's tolerance);
then out of the slot to the right, up, and back to the start pose.

From anywhere else (an open door with the fingertip off the handle) the operator
does not know a safe way in and hands over at once: the generator yields nothing. A
trajectory ends at its route's end, or after ``max_steps``.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np

from envs.kitchen import ACTION_NAMES, EE_HIGH, START_EE, STEP, KitchenEnv, hook_point

CLOSED = 0.06  # rad: a door this near 0 counts as shut (closing leaves it ~0.05 open)
ENGAGED = 0.05  # m: the fingertip this near the hook point holds the handle (pulling, it sits ~0.025 in front)
CLEAR_Y = 0.5  # y in front of the closed door's handle, free to move in x and z
APPROACH_X = START_EE[0]  # right of the door's free edge
APPROACH_Z = START_EE[2]  # above the handle
HANDLE_Z = float(hook_point(0.0)[2])
SLOT_Y = float(EE_HIGH[1])  # the slot's plane at the closed door (the box's far side)
HALF = STEP / 2
ANGLE_MARGIN = 0.02  # rad: opening stops this near the goal's angle (not at the edge of success)

# the action moving the fingertip along each axis (0: x, 1: y, 2: z), either way
PLUS = {axis: ACTION_NAMES.index(f"+{c}") for axis, c in enumerate("xyz")}
MINUS = {axis: ACTION_NAMES.index(f"-{c}") for axis, c in enumerate("xyz")}


def _engaged(s: np.ndarray) -> bool:
    return bool(np.linalg.norm(s[:3] - hook_point(s[3])) < ENGAGED)


def _toward(env: KitchenEnv, axis: int, target: float, budget: list[int]) -> Iterator[int]:
    """Steps along ``axis`` until within half a step of ``target`` (or a move is blocked)."""
    while budget[0] > 0:
        pos = env.state[axis]
        if abs(pos - target) <= HALF:
            return
        yield PLUS[axis] if target > pos else MINUS[axis]
        budget[0] -= 1
        if abs(env.state[axis] - pos) < 1e-9:  # blocked (a bound or the door): give up this leg
            return


def _follow_arc(env: KitchenEnv, opening: bool, budget: list[int]) -> Iterator[int]:
    """Keeps the fingertip in the hook while turning the door (see the module text)."""
    open_to = env.forward_goal[3] + ANGLE_MARGIN
    last_angle, still = env.state[3], 0
    while budget[0] > 0 and not (opening and env.state[3] <= open_to):
        s = env.state
        dx = s[0] - hook_point(s[3])[0]
        if opening:
            yield MINUS[0] if dx > HALF else MINUS[1]
        else:
            yield PLUS[0] if dx < -HALF else PLUS[1]
        budget[0] -= 1
        angle = env.state[3]
        still = still + 1 if abs(angle - last_angle) < 1e-4 else 0
        last_angle = angle
        if still >= 2 or not _engaged(env.state) or (not opening and angle > -CLOSED / 2):
            return


def teleop_actions(env: KitchenEnv, direction: int, max_steps: int = 300) -> Iterator[int]:
    """Yields the operator's next action given ``env``'s current state (the caller steps
    the env between yields): the door opened (``direction`` 0) or shut and the arm back
    at its start pose (1)."""
    if direction not in (0, 1):
        raise ValueError(f"direction must be 0 (open the door) or 1 (close it, back to the start pose), got {direction!r}")
    budget = [int(max_steps)]
    s = env.state
    if direction == 0:
        if not _engaged(s):
            if abs(s[3]) > CLOSED:
                return  # the door open and the handle not held: no known way in
            if s[1] > CLEAR_Y and s[0] < APPROACH_X - HALF:
                yield from _toward(env, 1, CLEAR_Y, budget)
            for axis, target in ((2, APPROACH_Z), (0, APPROACH_X), (1, SLOT_Y), (2, HANDLE_Z),
                                 (0, float(hook_point(env.state[3])[0]))):
                yield from _toward(env, axis, target, budget)
            if not _engaged(env.state):
                return
        yield from _follow_arc(env, True, budget)
        return
    if abs(s[3]) > CLOSED:
        if not _engaged(s):
            return
        yield from _follow_arc(env, False, budget)
    for axis, target in ((0, APPROACH_X), (2, APPROACH_Z), (1, float(START_EE[1])), (0, float(START_EE[0]))):
        if env.is_success(env.state, env.backward_goal):
            return
        yield from _toward(env, axis, target, budget)
