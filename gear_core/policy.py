"""The goal-conditioned policy pi(a | s, g) over discrete actions, trained by GCSL."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np
import torch
from torch import nn

from gear_core.config import PolicyConfig
from gear_core.networks import GoalConditionedMLP, as_tensor
from gear_core.relabel import (already_reached, erase_loops, mixed_hindsight_indices, next_revisits, relabel_batch,
                               remove_stationary, stream_ends)


class GoalPolicy(nn.Module):
    def __init__(self, state_low, state_high, n_actions: int, config: PolicyConfig, seed: int,
                 periodic_dims: tuple[int, ...] = (), goal_dims: tuple[int, ...] = ()) -> None:
        super().__init__()
        self.n_actions = n_actions
        self.model = GoalConditionedMLP(state_low, state_high, n_actions, config.network, seed, periodic_dims, goal_dims)

    def logits(self, states: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        return self.model(states, goals)

    @torch.no_grad()
    def act(self, states: np.ndarray, goals: np.ndarray, rng: np.random.Generator, temperature: float = 0.0) -> np.ndarray:
        """Actions for a batch of (state, goal): greedy when temperature is 0, else
        sampled from softmax(logits / temperature) with ``rng``."""
        s = np.atleast_2d(states)
        g = np.atleast_2d(goals)
        return sample_actions(self.action_logits(s, g), rng, temperature)

    @torch.no_grad()
    def action_logits(self, states: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """The logits (float64 array, one row a (state, goal)) ``act`` chooses from."""
        return self.logits(as_tensor(np.atleast_2d(states)), as_tensor(np.atleast_2d(goals))).numpy().astype(np.float64)


def sample_actions(logits: np.ndarray, rng: np.random.Generator, temperature: float) -> np.ndarray:
    """The most likely action of each row of ``logits`` at temperature 0, else one
    drawn from softmax(logits / temperature) with ``rng``."""
    if temperature <= 0:
        return logits.argmax(axis=-1)
    z = logits / temperature
    z = z - z.max(axis=-1, keepdims=True)
    p = np.exp(z)
    p /= p.sum(axis=-1, keepdims=True)
    u = rng.random((len(p), 1))
    return np.minimum((p.cumsum(axis=-1) < u).sum(axis=-1), logits.shape[-1] - 1)


def untried_mode(logits: np.ndarray, tried: np.ndarray) -> np.ndarray:
    """The most likely action of each row of ``logits`` among those ``tried`` (bool, the
    same shape) leaves False; where every action has been tried, the most likely."""
    logits, tried = np.asarray(logits, dtype=np.float64), np.asarray(tried, dtype=bool)
    if logits.shape != tried.shape:
        raise ValueError(f"tried must have the logits' shape {logits.shape}, got {tried.shape}")
    masked = np.where(tried & ~tried.all(axis=-1, keepdims=True), -np.inf, logits)
    return masked.argmax(axis=-1)


class MoveMemory:
    """One episode's memory of the moves it took from each state it was in (states
    compared to ``decimals``), for acting greedily without taking a move twice from one
    state: ``choose`` returns the most likely move not taken from ``state`` yet (every
    move taken: the most likely) and remembers it. A robot's control loop keeps one per
    episode; the evaluation's memory mode (``gear_core.evaluation``) keeps one per rollout."""

    def __init__(self, n_actions: int, decimals: int = 6) -> None:
        self.n_actions, self.decimals = int(n_actions), int(decimals)
        self._taken: dict[tuple, np.ndarray] = {}

    def choose(self, logits: np.ndarray, state: np.ndarray) -> int:
        logits = np.asarray(logits, dtype=np.float64)
        if logits.shape != (self.n_actions,):
            raise ValueError(f"logits must be one row of {self.n_actions} actions, got shape {logits.shape}")
        taken = self._taken.setdefault(tuple(np.round(np.asarray(state, dtype=np.float64), self.decimals)),
                                       np.zeros(self.n_actions, dtype=bool))
        action = int(untried_mode(logits[None], taken[None])[0])
        taken[action] = True
        return action


def relabel_loss(logits: torch.Tensor, actions: torch.Tensor, steps_ahead: np.ndarray, discount: float) -> torch.Tensor:
    """Cross-entropy of the taken actions, each sample weighted by
    discount**steps_ahead (normalised); discount 1 is plain GCSL's mean."""
    ce = nn.functional.cross_entropy(logits, actions, reduction="none")
    if discount >= 1.0:
        return ce.mean()
    w = torch.as_tensor(discount ** np.asarray(steps_ahead, dtype=np.float64), dtype=torch.float32)
    return (w * ce).sum() / w.sum()


def blocked_loss(logits: torch.Tensor, blocked_actions: torch.Tensor) -> torch.Tensor:
    """Mean of -log(1 - pi(a_blocked | s, g)): pushes down, for whatever goal, the
    probability of a move that did not change the state (unlikelihood; its gradient
    vanishes once the move is unlikely). Computed as logsumexp(all) - logsumexp(others)."""
    others = logits.masked_fill(nn.functional.one_hot(blocked_actions, logits.shape[-1]).bool(), float("-inf"))
    return (torch.logsumexp(logits, dim=-1) - torch.logsumexp(others, dim=-1)).mean()


@torch.no_grad()
def blocked_mode_rate(policy: GoalPolicy, states: np.ndarray, blocked_actions: np.ndarray, goals: np.ndarray) -> float:
    """The detector of a policy stuck on blocked moves: the fraction of (state, goal)
    whose most likely action is the move recorded as going nowhere from that state (the
    greedy policy there takes it, and stays, forever)."""
    logits = policy.logits(as_tensor(np.atleast_2d(states)), as_tensor(np.atleast_2d(goals)))
    return float((logits.argmax(-1).numpy() == np.asarray(blocked_actions)).mean())


def split_blocked(states: np.ndarray, next_states: np.ndarray, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Row indices of the steps that moved the robot and of those that did not."""
    moved = remove_stationary(states, next_states, tol)
    return np.flatnonzero(moved), np.flatnonzero(~moved)


@torch.no_grad()
def ema_update(target: nn.Module, source: nn.Module, decay: float) -> None:
    """target <- decay * target + (1 - decay) * source, parameter by parameter."""
    for t, s in zip(target.parameters(), source.parameters()):
        t.mul_(decay).add_(s, alpha=1.0 - decay)


def train_policy(policy: GoalPolicy, optimizer: torch.optim.Optimizer, states: np.ndarray, actions: np.ndarray,
                 next_states: np.ndarray, stream_ids: np.ndarray, config: PolicyConfig,
                 rng: np.random.Generator, ema: GoalPolicy | None = None,
                 teleop: np.ndarray | None = None, blocked_states: np.ndarray | None = None,
                 blocked_actions: np.ndarray | None = None,
                 jitter_keeps: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
                 goes_nowhere: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
                 slid_moves: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
                 goal_index: np.ndarray | None = None,
                 jitter_index: np.ndarray | None = None,
                 jitter_source: np.ndarray | None = None) -> dict[str, float]:
    """``config.updates_per_round`` steps of cross-entropy on hindsight-relabelled
    batches (and, with ``ema``, the moving average updated after each step). When
    ``teleop`` marks demonstration rows, ``config.demo_fraction`` of each batch starts
    at one of them. With ``config.erase_loops`` the pairs are loop-erased
    (``relabel.erase_loops``). With ``blocked_states`` / ``blocked_actions`` (steps that did not
    move the robot, kept out of the relabelled rows) and ``config.blocked_weight`` > 0,
    each step adds ``blocked_weight`` times the blocked-move term on a batch of them,
    each with a goal drawn from ``next_states``. Returns the mean loss and the accuracy
    on the last batches and, with blocked steps, the mean probability the policy gave
    the blocked moves (when trained on) and ``blocked_mode_rate`` of the acting policy
    (the moving average with ``ema``) on up to 512 of them, whatever the weight. With
    ``config.state_jitter`` > 0 the relabelled states are moved by uniform noise on the
    dimensions ``jitter_index`` names (all when None), dimension i by the noise of
    dimension ``jitter_source[i]`` (its own when None), on ``config.jitter_fraction`` of
    each batch's pairs (the rest at their stored states); with ``jitter_keeps`` (states,
    actions, jittered states -> bool mask), a jittered state the mask refuses is trained
    at its stored state (``policy_jitter_kept``: the share of the jittered pairs kept); with
    ``goes_nowhere`` (states, actions -> bool mask) and ``config.blocked_weight`` > 0, a
    refused one from which the stored move goes nowhere also enters the blocked-move term,
    with the pair's goal
    (``policy_jitter_nowhere``: their share of the batch); with ``slid_moves`` (states,
    actions, jittered states -> the action naming the move made from there, -1: none), a
    refused one it names an action for is trained there on that action instead
    (``policy_jitter_slid``: their share of the batch). With ``config.relabel_min_gap`` > 0
    the pairs whose goal (``goal_index`` of next_states[t2], all dims when None) lies within
    it of states[t1] are left out (``policy_pairs_reached``: their share; a batch made of
    them alone is kept whole)."""
    if ema is not None and config.ema_decay is None:
        raise ValueError("train_policy was given a moving average but config.ema_decay is None (the env's): "
                         "resolve it first (RunConfig.policy_ema_decay), accepted: a number in [0, 1)")
    ends = stream_ends(stream_ids)
    jitter = config.state_jitter or 0.0  # None (the env's) is resolved by the caller; here: none
    if config.blocked_weight is None:  # the env's, resolved by the caller (tasks.train); here: 1
        config = replace(config, blocked_weight=1.0)
    revisits = next_revisits(states, stream_ids) if config.erase_loops else None
    # the jitter's layout, once a round: dimension i takes the noise of source[i] (None: its
    # own), and the dimensions ``still`` names are left alone (None: it moves them all)
    d = states.shape[1]
    source = None
    if jitter_source is not None and not np.array_equal(jitter_source, np.arange(d)):
        source = np.asarray(jitter_source, dtype=np.int64)
    still = None
    if jitter_index is not None and len(np.unique(jitter_index)) < d:
        still = np.ones(d, dtype=bool)
        still[np.asarray(jitter_index, dtype=np.int64)] = False
    erased, kept, nowhere_share, slid_share, reached = [], [], [], [], []
    use_blocked = (blocked_states is not None and blocked_actions is not None and len(blocked_actions) > 0
                   and config.blocked_weight > 0)
    if use_blocked:
        bs_t = as_tensor(blocked_states)
        ba_t = torch.as_tensor(np.array(blocked_actions, dtype=np.int64))
    blocked_p = []
    demo_rows = np.flatnonzero(teleop) if teleop is not None else np.zeros(0, dtype=np.int64)
    s_t = as_tensor(states)
    ns_t = as_tensor(next_states)
    a_t = torch.as_tensor(np.array(actions, dtype=np.int64))
    losses, accs = [], []
    policy.train()
    for _ in range(config.updates_per_round):
        t1, t2 = mixed_hindsight_indices(ends, config.relabel_window, config.batch_size, rng, demo_rows,
                                         config.demo_fraction)
        if revisits is not None:
            t0, t1 = t1, erase_loops(t1, t2, revisits)
            erased.append(float((t1 != t0).mean()))
        if config.relabel_min_gap > 0:
            far = ~already_reached(states[t1], next_states[t2], goal_index, config.relabel_min_gap)
            reached.append(1.0 - float(far.mean()))
            if far.any():
                t1, t2 = t1[far], t2[far]
        t1_t, t2_t = torch.as_tensor(t1), torch.as_tensor(t2)
        x = s_t[t1_t]
        y = a_t[t1_t]  # the actions trained on
        extra = []  # (states, goals, actions) of moves that go nowhere from a jittered state
        if jitter > 0:
            noise = rng.uniform(-jitter, jitter, size=tuple(x.shape))
            if source is not None:
                noise = noise[:, source]
            if still is not None:
                noise[:, still] = 0.0
            # the pairs jittered (None: all; drawn only below 1, so a full jitter keeps its stream)
            jittered = rng.random(len(noise)) < config.jitter_fraction if config.jitter_fraction < 1.0 else None
            if jittered is not None:
                noise[~jittered] = 0.0
            if jitter_keeps is not None:
                stored_s, stored_a = states[t1], actions[t1]
                moved_to = stored_s + noise
                ok = np.asarray(jitter_keeps(stored_s, stored_a, moved_to), dtype=bool)
                if jittered is not None:
                    ok |= ~jittered  # a pair left at its stored state is not checked
                if goes_nowhere is not None and config.blocked_weight > 0 and not ok.all():
                    rows = np.flatnonzero(~ok)
                    rows = rows[np.asarray(goes_nowhere(moved_to[rows], stored_a[rows]), dtype=bool)]
                    nowhere_share.append(len(rows) / len(t1))
                    if len(rows):
                        rt = torch.as_tensor(rows)
                        extra.append((torch.as_tensor(moved_to[rows], dtype=x.dtype), ns_t[t2_t[rt]], a_t[t1_t[rt]]))
                # the share of the jittered pairs kept, one entry an update (the shares below divide by the count)
                kept.append(float(ok[jittered].mean() if jittered is not None and jittered.any() else ok.mean()))
                if slid_moves is not None and not ok.all():
                    rows = np.flatnonzero(~ok)
                    made = np.asarray(slid_moves(stored_s[rows], stored_a[rows], moved_to[rows]), dtype=np.int64)
                    rows, made = rows[made >= 0], made[made >= 0]
                    slid_share.append(len(rows) / len(t1))
                    if len(rows):
                        y[torch.as_tensor(rows)] = torch.as_tensor(made)  # y is the batch's own copy
                        ok[rows] = True  # trained at the jittered state, on the move made there
                noise[~ok] = 0.0
            x = x + torch.as_tensor(noise, dtype=x.dtype)
        if use_blocked:
            b = torch.as_tensor(rng.integers(0, len(ba_t), size=config.blocked_batch_size))
            g = torch.as_tensor(rng.integers(0, len(ns_t), size=config.blocked_batch_size))
            extra.insert(0, (bs_t[b], ns_t[g], ba_t[b]))
        if extra:  # one forward pass for both terms
            both = policy.logits(torch.cat([x] + [e[0] for e in extra]), torch.cat([ns_t[t2_t]] + [e[1] for e in extra]))
            logits, b_logits = both[: len(t1)], both[len(t1):]
            b_actions = torch.cat([e[2] for e in extra])
            loss = relabel_loss(logits, y, t2 - t1, config.relabel_discount)
            loss = loss + config.blocked_weight * blocked_loss(b_logits, b_actions)
            if use_blocked:  # the buffer's blocked steps: the first of them
                with torch.no_grad():
                    n_b = config.blocked_batch_size
                    blocked_p.append(torch.softmax(b_logits[:n_b], -1).gather(1, b_actions[:n_b, None]).mean().item())
        else:
            logits = policy.logits(x, ns_t[t2_t])
            loss = relabel_loss(logits, y, t2 - t1, config.relabel_discount)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(policy.parameters(), config.grad_clip)
        optimizer.step()
        if ema is not None:
            ema_update(ema, policy, config.ema_decay)
        losses.append(loss.item())
        accs.append((logits.argmax(-1) == y).float().mean().item())
    policy.eval()
    k = max(1, len(losses) // 10)
    out = {"policy_loss": float(np.mean(losses[-k:])), "policy_accuracy": float(np.mean(accs[-k:]))}
    if erased:
        out["policy_loops_erased"] = float(np.mean(erased))  # share of the pairs whose t1 moved on
    if reached:
        out["policy_pairs_reached"] = float(np.mean(reached))
    if kept:
        out["policy_jitter_kept"] = float(np.mean(kept))
    if nowhere_share:
        out["policy_jitter_nowhere"] = float(np.sum(nowhere_share) / len(kept))
    if slid_share:
        out["policy_jitter_slid"] = float(np.sum(slid_share) / len(kept))
    if blocked_p:
        out["policy_blocked_prob"] = float(np.mean(blocked_p[-k:]))
    if blocked_actions is not None and len(blocked_actions) and len(next_states):
        n = min(512, len(blocked_actions))
        b, g = rng.integers(0, len(blocked_actions), n), rng.integers(0, len(next_states), n)
        out["policy_blocked_is_mode"] = blocked_mode_rate(ema if ema is not None else policy, blocked_states[b],
                                                          blocked_actions[b], next_states[g])
    return out


__all__ = ["GoalPolicy", "train_policy", "relabel_batch", "blocked_mode_rate", "split_blocked", "untried_mode", "MoveMemory"]
