"""Teleoperation of the Block Pusher: what a person at the keyboard would do.

GEAR warm-starts the policy with "a few teleoperated or random trajectories". This
module stands in for the person: it drives the finger with the env's own 9 actions
along the route a person takes (the puck pushed up, right over wall 1, down, right
under wall 2, up into the goal; the reverse to bring it back), reading only the
state, as a keyboard operator watching the table would.

Two moves make up the route:

* *get behind the puck*: a breadth-first search over the finger positions the actions
  reach (walls and the hand range as the env enforces them), keeping clear of the
  puck except for the last step, to the reachable position nearest to
  ``puck - direction * contact``;
* *push*: step along the push direction, re-aligning (the move above) when the puck
  has slid off the finger's line, until the puck passes the segment's target
  coordinate. A round finger pushing a round puck off-centre deflects it, so when the
  puck has drifted from the segment's line the finger pushes a little to the drift's
  side, which steers the puck back.

When the finger cannot get behind the puck for a segment's push (a disturbance left the
puck on top of a wall, and "behind" lies inside it), the operator goes on to the next
segment. A trajectory ends when the goal's success test holds, after the last segment, or after
``max_steps``. The operator plans again from wherever the finger is when it is not
where the last move should have taken it (the caller stepped another move: a
disturbance, ``demonstrate``'s noise).
"""

from __future__ import annotations

from collections import deque
from typing import Iterator

import numpy as np

from envs.pusher import ACTION_DELTAS, HAND_RADIUS, PUCK_RADIUS, PusherEnv

CONTACT = HAND_RADIUS + PUCK_RADIUS  # centre distance at which finger and puck touch
CLEARANCE = CONTACT + 0.006  # how close the finger passes the puck when not pushing
ALIGN_TOLERANCE = 0.0145  # finger this close to the behind-the-puck point: push (every
# point has a finger position within 0.0142: the finger moves on a 0.02 lattice)

STEER_OFFSET = 0.008  # finger offset beside the puck's centre that steers it back to the line
STEER_DEADBAND = 0.004  # puck this close to its line: push through its centre

# (axis, sign, target, line): push the puck along axis (0: x, 1: y) in direction sign
# until its coordinate passes target, keeping its other coordinate near line.
FORWARD_ROUTE = ((1, +1, 0.690, -0.15), (0, +1, 0.000, 0.690), (1, -1, 0.508, 0.000),
                 (0, +1, 0.180, 0.508), (1, +1, 0.680, 0.180))
BACKWARD_ROUTE = ((1, -1, 0.508, 0.180), (0, -1, 0.000, 0.508), (1, +1, 0.690, 0.000),
                  (0, -1, -0.150, 0.690), (1, -1, 0.500, -0.150))


def _key(p: np.ndarray) -> tuple[int, int]:
    return (int(round(p[0] * 1000)), int(round(p[1] * 1000)))


def _hand_path(env: PusherEnv, hand: np.ndarray, puck: np.ndarray, target: np.ndarray,
               max_nodes: int = 4000) -> list[int]:
    """Fewest actions that take the finger from ``hand`` to within ``ALIGN_TOLERANCE``
    of ``target`` (else to the reachable position nearest it) without touching the
    puck on the way (the env's move rules)."""
    start = _key(hand)
    parents: dict[tuple[int, int], tuple[tuple[int, int], int] | None] = {start: None}
    positions = {start: hand}
    queue = deque([start])
    best, best_d = start, float(np.linalg.norm(hand - target))
    while queue and len(parents) < max_nodes:
        k = queue.popleft()
        p = positions[k]
        for a in range(1, len(ACTION_DELTAS)):
            q = env._hand_target(p, ACTION_DELTAS[a])
            kq = _key(q)
            gap = float(np.linalg.norm(q - puck))
            if kq in parents or gap < CONTACT - 0.004:
                continue
            parents[kq] = (k, a)
            positions[kq] = q
            if gap >= CLEARANCE:  # positions touching the puck end a path, never pass it on
                queue.append(kq)
            d = float(np.linalg.norm(q - target))
            if d < best_d - 1e-9:
                best, best_d = kq, d
            if d <= ALIGN_TOLERANCE:
                queue.clear()
                break
    actions: list[int] = []
    k = best
    while parents[k] is not None:
        k, a = parents[k]
        actions.append(a)
    return actions[::-1]


def _push_action(direction: np.ndarray) -> int:
    return int(np.argmin(np.linalg.norm(ACTION_DELTAS[1:] / np.linalg.norm(ACTION_DELTAS[1:], axis=1, keepdims=True)
                                        - direction, axis=1))) + 1


def teleop_actions(env: PusherEnv, direction: int, max_steps: int = 225) -> Iterator[int]:
    """Yields the operator's next action given ``env``'s current state (the caller
    steps the env between yields): the forward route (``direction`` 0) or the way back
    to the initial state (1)."""
    if direction not in (0, 1):
        raise ValueError(f"direction must be 0 (to the task goal) or 1 (back to the initial state), got {direction!r}")
    route = FORWARD_ROUTE if direction == 0 else BACKWARD_ROUTE
    goal = env.forward_goal if direction == 0 else env.backward_goal
    steps = 0
    for axis, sign, target, line in route:
        side = 1 - axis
        push = np.zeros(2)
        push[axis] = sign
        action = _push_action(push)
        stuck = 0  # times in this segment no finger move got closer: after 4 the operator moves on
        while steps < max_steps:
            s = env.state
            if env.is_success(s, goal) or sign * (s[2 + axis] - target) >= 0:
                break
            hand, puck = s[:2], s[2:4]
            behind = puck - push * CONTACT
            drift = puck[side] - line
            if abs(drift) > STEER_DEADBAND:  # push off-centre, on the drift's side
                behind[side] += np.sign(drift) * STEER_OFFSET
            if np.linalg.norm(hand - behind) > ALIGN_TOLERANCE:
                path = _hand_path(env, hand, puck, behind)
                if not path:
                    stuck += 1
                    if stuck > 3:  # no way behind the puck (a wall in between): on to the next segment
                        break
                    path = [action]
                for a in path:
                    expected = env._hand_target(env.state[:2], ACTION_DELTAS[a])
                    yield a
                    steps += 1
                    if not np.allclose(env.state[:2], expected):  # the caller stepped another move
                        break  # (a disturbance, ``demonstrate``'s noise): plan again from here
                continue
            yield action
            steps += 1
        if env.is_success(env.state, goal):
            return
