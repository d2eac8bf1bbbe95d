"""Frozen configuration of every component, validated when built.

Each field is documented once, here. ``RunConfig`` gathers the components and the
run-level knobs; ``RunConfig.to_params()`` flattens it for MLflow.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace

from gear_core import parts

MAX_COLLECTORS = 999  # shard names carry the collector id in three digits
LABELERS = ("oracle", "web", "mturk")
LABEL_QUERIES = ("random", "ranked")


def label_stretches(schedule: str) -> tuple[tuple[int, int], ...]:
    """``label_schedule``'s stretches: ``"100x5,20x25"`` -> ((100, 5), (20, 25)), that is 100
    comparisons a round for 5 rounds, then 20 a round for 25; "" -> ()."""
    stretches = []
    for part in schedule.replace(" ", "").split(",") if schedule.strip() else ():
        count, sep, rounds = part.partition("x")
        if not (sep and count.isdecimal() and rounds.isdecimal() and int(rounds) > 0):
            raise ValueError(f"label_schedule {schedule!r}: {part!r} is not COUNTxROUNDS; accepted: stretches such "
                             "as '100x5,20x25' (100 a round for 5 rounds, then 20 a round for 25, none after)")
        stretches.append((int(count), int(rounds)))
    return tuple(stretches)


def _whole(value, least: int = 0) -> bool:
    """Whether ``value`` is an int (not a bool) of at least ``least``."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= least


def _finite_number(value) -> bool:
    """Whether ``value`` is a finite int or float (not a bool)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _positive(owner: str, **values: float) -> None:
    for name, value in values.items():
        if not value > 0:
            raise ValueError(f"{owner}.{name} must be > 0, got {value!r}")


@dataclass(frozen=True)
class NetworkConfig:
    """hidden: widths of the MLP's hidden layers (the paper uses 400-600-600-300).
    fourier_scale: input width multiplier of the trainable Fourier features (40 in
        the paper); 0 disables them.
    fourier_std: the standard deviation the Fourier features' weights start from, on inputs
        normalised to [-1, 1] (None, the default: the paper's 0.5 / d for d inputs, 0.125
        for a 2-D state and goal): the larger, the sharper the features a policy starts
        with (a wall between two states 0.01 apart)."""

    hidden: tuple[int, ...] = (400, 600, 600, 300)
    fourier_scale: int = 40
    fourier_std: float | None = None

    def __post_init__(self) -> None:
        if not self.hidden or any(h <= 0 for h in self.hidden):
            raise ValueError(f"NetworkConfig.hidden must be positive widths, got {self.hidden!r}")
        if self.fourier_scale < 0:
            raise ValueError(f"NetworkConfig.fourier_scale must be >= 0, got {self.fourier_scale}")
        if self.fourier_std is not None and not (_finite_number(self.fourier_std) and self.fourier_std > 0):
            raise ValueError(f"NetworkConfig.fourier_std must be a finite number > 0 or None (the paper's 0.5 / d), "
                             f"got {self.fourier_std!r}")


@dataclass(frozen=True)
class PolicyConfig:
    """lr: Adam learning rate. batch_size / updates_per_round: hindsight batches per
    training round. grad_clip: max gradient norm. relabel_window: the farthest a
    relabelled goal lies after its step (in stored steps). ema_decay: the policy that
    acts (collects and is evaluated) is an exponential moving average of the trained
    weights with this decay per update (0 acts with the trained weights; None, the
    default: the env's ``ema_decay``, 0.999 on LoCoBot and 0.995 elsewhere). With
    updates_per_round updates a round, decay**updates_per_round of the last round's
    average is left after the next: 0.995**300 = 0.22, so 0.995 smooths the updates within
    a round, and 0.999 (0.74 left) also the swings from one checkpoint to the next (on
    LoCoBot it held seed 0's dip: bench/RESULTS.md, "A slower average for the acting
    policy"; on Four Rooms it learned later). relabel_discount: a relabelled
    sample whose goal lies k steps ahead weighs relabel_discount**k (1 = plain GCSL):
    among the ways the data got from s to g, the quicker ones count more (the
    discounted relabelling weight of weighted GCSL, Yang et al. 2022). demo_fraction:
    the share of each batch that starts at a teleoperated (warm-start demo) step, so
    the demos keep their weight as exploration fills the buffer (0: rows uniform).
    blocked_weight: weight of the blocked-move term: for stored steps that did not move
    the robot, -log(1 - pi(a_blocked | s, g)) for goals g drawn from the buffer's
    states, so no goal's most likely action at s is a move that goes nowhere (0: off;
    blocked steps are never relabelled as a way to reach a goal either way; None, the
    default: the env's ``blocked_weight``, 3 on Four Rooms and 1 elsewhere).
    blocked_batch_size: blocked steps in each update's blocked-move term.
    erase_loops: loop-erased relabelling: a pair (t1, t2) whose stream comes back to
    state[t1] at a row t <= t2 takes its action (and its steps ahead) from the last such
    row, so a detour that went round a loop and back is not a way to the goal (the
    steps' states are compared to 6 decimals: exact revisits, as on Four Rooms' grid).
    On by default with exploration.keep_blocked and the env's state_jitter: on Four
    Rooms v1 the three together reach 0.9 from rho_0 with at most 300 labels on 3 of 3
    seeds and stay at or above 0.87 after it (bench/RESULTS.md, "Four Rooms v1"); on the
    pusher's seed 0 the old defaults did better (0.67 against 0.33 at 30k, one seed).
    relabel_within_episode: t1 and t2 lie in one episode (one commanded goal), as GCSL
    picks them "in one trajectory"; off, they may lie in any episodes of one stream (one
    collector's round), so a step taken towards the start before the robot turned
    round counts as a way to the goal it reached after. Measured on Four Rooms: worse
    with it (bench/RESULTS.md), so off.
    relabel_min_gap: a relabelled pair whose goal (the env's goal dimensions of
    next_state[t2]) lies within this of state[t1]'s is left out of the batch: its goal was
    reached before the action, so any action would do (0: off, the default). On the
    pusher (goals: the puck) most self-collected pairs move the hand and leave the puck
    (bench/RESULTS.md, "Block Pusher: pairs that move the puck").
    state_jitter: each relabelled pair's state is moved by uniform noise of +-state_jitter
    (state units, on the env's ``jitter_dims``: every dimension but on LoCoBot, where it
    turns the heading alone; the pusher's puck moves by the hand's, ``jitter_with``)
    before the policy sees it, the action kept: on a grid world the stored states all lie
    on the grid of one step, and a reset-free LoCoBot turns in exact 30-degree steps from
    the one heading it started at, while evaluation starts from rho_0's noise off them
    (0: off; None, the default: the env's ``state_jitter``, 0.05 on Four Rooms and 0
    elsewhere).
    jitter_from_step: the env steps (all collectors together) a run has collected before
    its rounds train with the state jitter; the rounds before train at the stored states
    as with no jitter, on the same random stream (0, the default: from the first round).
    Measured on LoCoBot from 25k (+-15 degrees): the default's start kept, the argmax
    within 0.1 of the sampled rate at 54k on 1 of 3 seeds (bench/RESULTS.md).
    jitter_fraction: the share of each batch's pairs whose state is jittered (the rest are
    trained at their stored states, as with no jitter); 1, the default, jitters them all.
    Jittered pairs carry the stored action to a state it was not taken from, a noisier label
    (a turn that faced the goal from the stored heading may overshoot from the turned one),
    so a share below 1 keeps the stored pairs' exact signal beside the jittered ones'.
    Measured at 0.5 on LoCoBot's heading: no better than the whole batch (bench/RESULTS.md,
    "The argmax's failures: headings off the collection's lattice").
    jitter_checked: a jittered state is trained on only where the env's check
    (``GoalEnv.jitter_keeps``) says the stored move means the same from it (on Four
    Rooms: no wall in between, the same displacement); the others train at the stored
    state. Off, or for an env without a check: every jittered state is kept.
    jitter_blocked: with jitter_checked, a refused jittered state from which the stored
    move goes nowhere (the env's ``GoalEnv.goes_nowhere``: into a wall) also trains the
    blocked-move term (blocked_weight) for that move and the pair's goal: a hair off the
    grid, beside a door's corner, the stored way through is a push into the wall.
    jitter_into_walls: with jitter_checked, a refused jittered state from which the stored
    move falls short of the displacement its action names (the env's
    ``GoalEnv.falls_short``: it slides along a wall, stops, or is clipped at the edge)
    trains the blocked-move term for that move and the pair's goal, whether or not it goes
    nowhere (jitter_blocked: only those that go nowhere): a hair off a wall, the diagonal
    that went through a door's corner from the stored state slides along the wall. On by
    default: on Four Rooms seeds 0/1/2 the argmax policy reads 0.99 / 0.94 / 0.98 at 30k
    against 0.77 / 0.62 / 0.65 without (at blocked_weight 1; with Four Rooms' 3, 0.98 / 0.97 /
    0.99: bench/RESULTS.md, "moves into a wall from jittered states"); an env without
    ``falls_short`` (all but Four Rooms) keeps jitter_blocked's term.
    jitter_slides: with jitter_checked, a refused jittered state from which the stored
    move slides along a wall (or no longer slides) but ends near the stored move's end
    (the env's ``GoalEnv.slid_moves``) is trained there on the action naming the move
    it makes: beside a wall a diagonal that slid is the straight move it made. Off by
    default: measured on Four Rooms seeds 0/1/2 (bench/RESULTS.md, "slides trained as the
    move made") the greedy policy did no better (0.76 / 0.36 at 30k on seeds 0 and 1
    against 0.70 / 0.49 without; seed 2 0.26 at 16k against 1.00) and seed 1 reached 0.9
    sampled at 21k instead of 11k.
    name_made_moves: each stored step is trained on the action naming the move it made
    (the env's ``GoalEnv.made_moves``) where that is another than the stored action: a
    diagonal that slid along a wall is the straight move it made, so the policy is never
    taught a diagonal where the wall turns it into a straight move. Off by default; an
    env without ``made_moves`` (all but the pusher) refuses it."""

    network: NetworkConfig = field(default_factory=NetworkConfig)
    lr: float = 5e-4
    batch_size: int = 256
    updates_per_round: int = 300
    grad_clip: float = 5.0
    relabel_window: int = 150
    ema_decay: float | None = None
    relabel_discount: float = 0.97
    demo_fraction: float = 0.0
    blocked_weight: float | None = None
    blocked_batch_size: int = 64
    erase_loops: bool = True
    relabel_within_episode: bool = False
    state_jitter: float | None = None
    jitter_fraction: float = 1.0
    jitter_from_step: int = 0
    jitter_checked: bool = True
    jitter_blocked: bool = True
    jitter_slides: bool = False
    jitter_into_walls: bool = True
    relabel_min_gap: float = 0.0
    name_made_moves: bool = False

    def __post_init__(self) -> None:
        if self.state_jitter is not None and not (isinstance(self.state_jitter, (int, float))
                                                  and math.isfinite(self.state_jitter) and self.state_jitter >= 0.0):
            raise ValueError(f"PolicyConfig.state_jitter must be a finite number >= 0 (state units), got {self.state_jitter!r}")
        if not (_finite_number(self.jitter_fraction) and 0.0 < self.jitter_fraction <= 1.0):
            raise ValueError(f"PolicyConfig.jitter_fraction must be a number in (0, 1] (the share of each batch "
                             f"jittered), got {self.jitter_fraction!r}")
        if not _whole(self.jitter_from_step):
            raise ValueError(f"PolicyConfig.jitter_from_step must be a whole number of env steps >= 0, "
                             f"got {self.jitter_from_step!r}")
        if self.blocked_weight is not None and not (_finite_number(self.blocked_weight) and self.blocked_weight >= 0.0):
            raise ValueError(f"PolicyConfig.blocked_weight must be a finite number >= 0 or None (the env's), "
                             f"got {self.blocked_weight!r}")
        if not (math.isfinite(self.relabel_min_gap) and self.relabel_min_gap >= 0):
            raise ValueError(f"PolicyConfig.relabel_min_gap must be a finite number >= 0 (goal units), "
                             f"got {self.relabel_min_gap!r}")
        if not 0.0 <= self.demo_fraction < 1.0:
            raise ValueError(f"PolicyConfig.demo_fraction must be in [0, 1), got {self.demo_fraction}")
        if not 0.0 < self.relabel_discount <= 1.0:
            raise ValueError(f"PolicyConfig.relabel_discount must be in (0, 1], got {self.relabel_discount}")
        if self.ema_decay is not None and not (isinstance(self.ema_decay, (int, float))
                                               and 0.0 <= self.ema_decay < 1.0):
            raise ValueError(f"PolicyConfig.ema_decay must be a number in [0, 1) or None (the env's), "
                             f"got {self.ema_decay!r}")
        _positive("PolicyConfig", lr=self.lr, batch_size=self.batch_size, grad_clip=self.grad_clip,
                  updates_per_round=self.updates_per_round, relabel_window=self.relabel_window,
                  blocked_batch_size=self.blocked_batch_size)


@dataclass(frozen=True)
class ProximityConfig:
    """The goal selector d_phi(s, g) trained with the Bradley-Terry loss.
    steps / batch_size: updates per training round. holdout: fraction of labels kept
    out of training to measure accuracy."""

    network: NetworkConfig = field(default_factory=lambda: NetworkConfig(hidden=(256, 256), fourier_scale=40))
    lr: float = 1e-3
    batch_size: int = 64
    steps: int = 400
    grad_clip: float = 5.0
    holdout: float = 0.2

    def __post_init__(self) -> None:
        _positive("ProximityConfig", lr=self.lr, batch_size=self.batch_size, steps=self.steps,
                  grad_clip=self.grad_clip)
        if not 0.0 <= self.holdout < 1.0:
            raise ValueError(f"ProximityConfig.holdout must be in [0, 1), got {self.holdout}")


_MAX_AR_BINS = 32767  # the autoregressive density stores cells as int16


@dataclass(frozen=True)
class AutoregressiveDensityConfig:
    """bins: cells per state dimension (the paper: 20; 10 for LoCoBot, 5 for the pusher
        and Kitchen), one int for every dimension or one per state dimension; the goal
        dimensions take the same cells as the state's. None (the default in a run): the
        env's ``density_bins``, the tabular density's cells.
    hidden: widths of each conditional's hidden ReLU layers (the paper: 512, depth 3;
        smaller here to keep a fit cheap on a CPU core).
    fourier_scale: input width multiplier of each conditional's Fourier features; 0
        feeds the normalised cell centres as they are.
    lr: Adam learning rate. batch_size: window pairs per gradient step (the paper:
        4096). steps_per_fit: gradient steps of one ``fit`` call."""

    bins: int | tuple[int, ...] | None = None
    hidden: tuple[int, ...] = (128, 128)
    fourier_scale: int = 16
    lr: float = 3e-3
    batch_size: int = 1024
    steps_per_fit: int = 300

    def __post_init__(self) -> None:
        bins = self.bins if self.bins is None or isinstance(self.bins, int) else tuple(self.bins)
        object.__setattr__(self, "bins", bins)
        object.__setattr__(self, "hidden", tuple(self.hidden))
        each = () if bins is None else (bins,) if isinstance(bins, int) else bins
        if (bins is not None and not each) or any(isinstance(b, bool) or not isinstance(b, int) or not 1 <= b <= _MAX_AR_BINS for b in each):
            raise ValueError(f"AutoregressiveDensityConfig.bins must be an integer in [1, {_MAX_AR_BINS}] or one such "
                             f"integer per state dimension, got {self.bins!r}")
        if not self.hidden or any(isinstance(h, bool) or not isinstance(h, int) or h <= 0 for h in self.hidden):
            raise ValueError(f"AutoregressiveDensityConfig.hidden must be positive integer widths (one or more), "
                             f"got {self.hidden!r}")
        if isinstance(self.fourier_scale, bool) or not isinstance(self.fourier_scale, int) or self.fourier_scale < 0:
            raise ValueError(f"AutoregressiveDensityConfig.fourier_scale must be an integer >= 0 (0: no Fourier "
                             f"features), got {self.fourier_scale!r}")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"AutoregressiveDensityConfig.lr must be a finite number > 0, got {self.lr!r}")
        for name in ("batch_size", "steps_per_fit"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise ValueError(f"AutoregressiveDensityConfig.{name} must be a positive integer, got {v!r}")

    def bins_for(self, state_dim: int) -> tuple[int, ...]:
        """Cells of each of the ``state_dim`` state dimensions."""
        if self.bins is None:
            raise ValueError("AutoregressiveDensityConfig.bins is None (the env's density_bins): give the cells")
        if isinstance(self.bins, int):
            return (self.bins,) * state_dim
        if len(self.bins) != state_dim:
            raise ValueError(f"AutoregressiveDensityConfig.bins {self.bins!r} gives {len(self.bins)} dimensions; "
                             f"the state has {state_dim}: give one count per dimension or a single integer")
        return self.bins


@dataclass(frozen=True)
class DensityConfig:
    """Tabular reachability density over (state, later state) cell pairs.
    window: the farthest a "later state" lies after its step (stored steps).
    threshold: epsilon, the pair count at which a candidate counts as reachable.
    bins: cells per state dimension of the tabular density; empty takes the env's
        ``density_bins``.
    kind: the reachability model a method with ``from_config`` reachability (``gear``)
        uses: ``tabular`` or ``autoregressive`` (or any registered in gear_core.parts).
        Left unset, a run (``flows.gear_flow.build_config``) takes the env's
        ``density_kind``: autoregressive on Kitchen (the paper's choice) and LoCoBot (measured
        steadier there than the table), tabular elsewhere.
    autoregressive: the autoregressive density's own settings (its cells, network and fit)."""

    window: int = 20
    threshold: float = 5.0
    bins: tuple[int, ...] = ()
    kind: str = "tabular"
    autoregressive: AutoregressiveDensityConfig = field(default_factory=AutoregressiveDensityConfig)

    def __post_init__(self) -> None:
        _positive("DensityConfig", window=self.window, threshold=self.threshold)
        object.__setattr__(self, "bins", tuple(self.bins))
        if any(not isinstance(b, int) or b <= 0 for b in self.bins):
            raise ValueError(f"DensityConfig.bins must be positive integers (one per state dimension), got {self.bins!r}")


UNREACHABLE_CHOICES = ("random", "goal", "proximity")


@dataclass(frozen=True)
class ExplorationConfig:
    """subgoal_every: k, steps between sub-goal choices. n_candidates: N states drawn
    from the buffer at each choice. stop_window: the policy "stopped" when it moved
    less than the env's stop threshold over this many steps. random_steps: H, random
    actions after a stop (or when nothing is reachable). temperature: softmax
    temperature of the sub-goal choice over -d_phi. action_temperature: sampling
    temperature of the policy during collection (0 = greedy). epsilon: probability
    of a uniformly random action during collection. goal_as_candidate: gear also
    offers the episode's goal itself as a candidate, drawn by its learned distance like
    the others when the density says it is reachable (``goal_when_reachable`` commands it
    outright).
    episode_length: steps one goal is commanded before it flips; 0 takes the env's.
    cut_stalled: after a stop, the ``stop_window - 1`` steps that led to it are not
        stored (the GEAR code's cut).
    keep_blocked: steps that did not move the robot (next state == state: a push into a
        wall, the no-op) are stored too, cut or not, so the policy learns those moves go
        nowhere (``policy.blocked_weight``; issue 15), the default; off (the GEAR code's
        way) they are dropped. On v0 of Four Rooms alone it cost seed 1 its sampled rate;
        on v1 with ``policy.erase_loops`` and the env's ``policy.state_jitter`` it is the
        best measured (bench/RESULTS.md, "Four Rooms v1").
    skip_reached: gear's reachable candidates leave out those whose goal dimensions are
        already within the env's success threshold of where the robot is (off by default).
        On the pusher (goals: the puck's place) a sub-goal that differs from the state in
        the hand alone counts as reached at once and never asks the puck to move
        (bench/RESULTS.md, "Block Pusher: sub-goals that move the puck").
    unreachable: what gear commands when no candidate is reachable: ``random`` (H random
        actions, the GEAR code's way; the default), ``goal`` (the episode's goal itself,
        as GCSL) or ``proximity`` (the closest candidate not yet reached, as HuGE).
    goal_when_reachable: gear commands the episode's goal itself whenever the density says
        it is reachable from where the robot is, before any candidate is drawn: the
        reachable state closest to the goal is the goal (distance 0), whatever the learned
        proximity says of it. None, the default: the env's (on for Four Rooms, off
        elsewhere, where it is not measured yet); off, the learned proximity ranks the goal
        like any candidate (with ``goal_as_candidate``) or not at all; a caller of
        ``choose_subgoal`` passes it resolved (``RunConfig.exploration_for``). On Four Rooms
        seed 1 the backward episodes kept commanding (0.40, -0.30), 0.1 from the start, and
        stalled there (bench/RESULTS.md, "Four Rooms: the sub-goal trap at the start")."""

    subgoal_every: int = 5
    n_candidates: int = 1000
    stop_window: int = 10
    random_steps: int = 20
    temperature: float = 1.0
    action_temperature: float = 0.3
    epsilon: float = 0.05
    goal_as_candidate: bool = False
    episode_length: int = 0
    cut_stalled: bool = True
    keep_blocked: bool = True
    skip_reached: bool = False
    unreachable: str = "random"
    goal_when_reachable: bool | None = None

    def __post_init__(self) -> None:
        if self.goal_when_reachable is not None and not isinstance(self.goal_when_reachable, bool):
            raise ValueError(f"ExplorationConfig.goal_when_reachable must be true, false or None (the env's), "
                             f"got {self.goal_when_reachable!r}")
        if self.unreachable not in UNREACHABLE_CHOICES:
            raise ValueError(f"ExplorationConfig.unreachable must be one of {', '.join(UNREACHABLE_CHOICES)}, "
                             f"got {self.unreachable!r}")
        if self.episode_length < 0:
            raise ValueError(f"ExplorationConfig.episode_length must be >= 0 (0: the env's), got {self.episode_length}")
        _positive("ExplorationConfig", subgoal_every=self.subgoal_every, n_candidates=self.n_candidates,
                  stop_window=self.stop_window, temperature=self.temperature)
        if self.random_steps < 0 or self.action_temperature < 0 or not 0 <= self.epsilon <= 1:
            raise ValueError("ExplorationConfig: random_steps and action_temperature must be >= 0 "
                             f"and epsilon in [0, 1]; got {self.random_steps}, {self.action_temperature}, {self.epsilon}")


@dataclass(frozen=True)
class PPOConfig:
    """The on-policy learner of the RL baselines (``learner=ppo``: Human Preferences,
    VICE, FBRL): stable-baselines3's PPO, each round one update on the round's own
    rollouts (collected by the previous round's policy), with SB3's names: lr,
    n_epochs (passes over the rollouts), batch_size (minibatch), gamma, gae_lambda,
    clip_range, ent_coef, vf_coef, max_grad_norm. hidden: widths of the actor's and
    the critic's MLPs (tanh, SB3's MlpPolicy) over the normalised (state, goal)."""

    lr: float = 3e-4
    n_epochs: int = 10
    batch_size: int = 64
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    hidden: tuple[int, ...] = (256, 256)

    def __post_init__(self) -> None:
        _positive("PPOConfig", lr=self.lr, n_epochs=self.n_epochs, batch_size=self.batch_size,
                  clip_range=self.clip_range, max_grad_norm=self.max_grad_norm)
        for name in ("gamma", "gae_lambda"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ValueError(f"PPOConfig.{name} must be in (0, 1], got {getattr(self, name)!r}")
        if self.ent_coef < 0 or self.vf_coef < 0:
            raise ValueError(f"PPOConfig.ent_coef and vf_coef must be >= 0, got {self.ent_coef}, {self.vf_coef}")
        if not self.hidden or any(h <= 0 for h in self.hidden):
            raise ValueError(f"PPOConfig.hidden must be positive widths, got {self.hidden!r}")
        for name, least in (("n_epochs", 1), ("batch_size", 2)):  # SB3 asserts a minibatch of at least 2
            value = getattr(self, name)
            if not _whole(value, least):
                raise ValueError(f"PPOConfig.{name} must be an integer >= {least}, got {value!r}")


@dataclass(frozen=True)
class ClassifierConfig:
    """VICE's success classifier D(s, g) (``reward=classifier``): goal examples as
    positives, the states the policy visited (the latest rounds') as negatives, the
    reward log D(s', g). goal_examples: positives per commanded goal, drawn once from
    the env's goal sampler (``GoalEnv.sample_goal_examples``: the success region of
    the goal), the same number for every env. epochs: passes over the negatives each
    round (20, the paper's reward model epochs). negatives: the most recent visited
    states it trains on. batch_size / lr: balanced minibatches (half positives)."""

    network: NetworkConfig = field(default_factory=lambda: NetworkConfig(hidden=(256, 256), fourier_scale=40))
    goal_examples: int = 64
    epochs: int = 20
    negatives: int = 5000
    batch_size: int = 128
    lr: float = 1e-3

    def __post_init__(self) -> None:
        _positive("ClassifierConfig", goal_examples=self.goal_examples, epochs=self.epochs,
                  negatives=self.negatives, batch_size=self.batch_size, lr=self.lr)


# Fields added after runs were stored, with the value that does what the code did
# before them: a resumed run keeps its behaviour (a new run gets the dataclass default).
LEGACY_VALUES: dict[str, dict] = {
    "policy": {"blocked_weight": 0.0, "erase_loops": False, "relabel_within_episode": False,
               "state_jitter": 0.0, "jitter_checked": False,
               "jitter_blocked": False, "jitter_slides": False, "jitter_into_walls": False},
    "exploration": {"keep_blocked": False, "goal_when_reachable": False},
}
# The oracle a run stored before ``RunConfig.oracle`` existed used, by env (others: the
# env's only one).
LEGACY_ORACLES: dict[str, str] = {"pusher": "straight"}
# The label schedule a run stored before ``RunConfig.label_schedule`` existed asked when its
# config left it to the env, by env (the env's count, cap and queries since changed).
LEGACY_LABELS: dict[str, dict] = {"locobot": {"labels_per_round": 100, "max_labels": 0, "label_queries": "random"}}


@dataclass(frozen=True)
class RunConfig:
    """One training run.

    env / method / labeler: what to train, how (a method of ``gear_core.parts.METHODS``:
        gear, gear-ar, huge, gcsl, human-preferences, vice, fbrl), with which labels.
    steps: env-step budget of the run, all collectors together. seed: seeds every
        generator of the run.
    collectors: robots (or simulated envs) collecting side by side, one learner; each
        has its own env, seed, reset-free state and episode counter and writes its own
        shard a round.
    round_steps: env steps each collector collects per round (one collect task each).
    warmup_steps: steps each collector takes to seed the buffer before the first
        round: the ``demos`` first, random actions for the rest.
    collect_ahead: collection of round r+1 runs while round r trains, acting with the
        checkpoints of round r-1 (a staleness of one round, recorded in each shard's
        ``policy_round``); off: each round collects with the previous round's.
    demos: teleoperated trajectories at the start of the warm start, alternating
        forward and backward (GEAR's "a few teleoperated trajectories"); only envs with
        a teleoperation script take them, and each counts in the step budget.
    demo_noise: the probability that a demo step is a uniformly random action instead
        of the operator's (stored as random, not as a demo), the operator carrying on
        from where it left the robot: disturbances while demonstrating (DART), so the
        demos show the way back to the route from beside it. 0, the default: none; only
        envs whose script plans again after a disturbance (the pusher) take it.
    labels_per_round: comparisons requested per round (None, the default: the env's, 25 on
        Four Rooms, 40 on LoCoBot and 100 elsewhere; 0 asks none).
    label_schedule: comparisons a round by stretches of rounds, ``"N1xR1,N2xR2,..."``: N1 a
        round for the first R1 rounds, then N2 a round for the next R2, and none after the
        last stretch (``max_labels`` still caps the total); empty, the default:
        ``labels_per_round`` every round. Not both.
    max_labels: stop requesting once this many have been requested (0 = no cap; None,
        the default: the env's ``label_budget``, 300 for Four Rooms, 1,000 for LoCoBot, no
        cap elsewhere).
    label_queries: which pairs are asked: ``random`` (uniform over the recent rounds'
        states) or ``ranked`` (among the states the latest proximity model ranks
        closest to the goal, the ones sub-goal selection picks from; gear_core/queries.py);
        None, the default: the env's (``ranked`` on LoCoBot, ``random`` elsewhere).
    label_top_fraction: with ``ranked``, the share of the pool that counts as "closest".
    label_pool_rounds: the states a round's comparisons are drawn from are those of the
        shards of the last this many rounds (every collector's); 0: of every round so far.
    oracle: the env's synthetic human (its ``EnvSpec.oracles``: the oracle distance the
        oracle labeller, FBRL's reward and the logged distances use); empty, the default:
        the env's own. The pusher: ``paths`` (the puck's way round the walls, its
        default) or ``straight`` (GEAR's straight line; runs stored before the choice
        existed ran it and resume with it).
    oracle_noise: probability the oracle labeller flips an answer.
    eval_every_rounds: checkpoint evaluation from rho_0 every this many rounds.
    eval_episodes / eval_batch / eval_half_width: each evaluation (sampled and greedy
        alike) runs batches of ``eval_batch`` episodes until the success rate's 95%
        Wilson interval is at most +-``eval_half_width`` or ``eval_episodes`` have run:
        20 episodes for 20 of 20, 40 for 36 of 40, 100 near 0.5 (+-0.1).
        ``eval_episodes=10`` is the paper's 10-episode protocol (and what a run stored
        before the batches ran).
    eval_video_frames: frames of the evaluation video logged at each evaluation (an
        episode from rho_0, evenly subsampled; a MuJoCo render costs up to 0.3 s a
        frame); 0 logs no video.
    eval_temperature: the policy's sampling temperature in the evaluation whose success
        rate is reported (``eval_success_rate``); a greedy evaluation is logged beside
        it (``eval_greedy_success_rate``). 0 makes the reported one greedy.
    eval_memory: also evaluate the greedy policy with a memory of the moves tried
        (``gear_core.evaluation.evaluate_policy``'s ``memory``: from a state an episode is
        in again, the most likely move not taken from it yet), logged as
        ``eval_memory_success_rate``: a deterministic way to act that a push into a wall
        or a two-move loop does not hold for ever.
    """

    env: str = "four_rooms"
    method: str = "gear"
    labeler: str = "oracle"
    steps: int = 30_000
    seed: int = 0
    collectors: int = 1
    round_steps: int = 1000
    warmup_steps: int = 1000
    demos: int = 0
    demo_noise: float = 0.0
    labels_per_round: int | None = None
    label_schedule: str = ""
    max_labels: int | None = None
    label_queries: str | None = None
    label_top_fraction: float = 0.1
    label_pool_rounds: int = 5
    oracle: str = ""
    oracle_noise: float = 0.0
    eval_every_rounds: int = 5
    eval_episodes: int = 100
    eval_batch: int = 10
    eval_half_width: float = 0.1
    eval_temperature: float = 1.0
    eval_memory: bool = True
    eval_video_frames: int = 60
    collect_ahead: bool = False
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    proximity: ProximityConfig = field(default_factory=ProximityConfig)
    density: DensityConfig = field(default_factory=DensityConfig)
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)

    def __post_init__(self) -> None:
        parts.method(self.method)  # unknown names: the errors name the accepted ones
        parts.reachability_part(self.density.kind)
        if self.labeler not in LABELERS:
            raise ValueError(f"unknown labeler {self.labeler!r}; accepted: {', '.join(LABELERS)}")
        if not isinstance(self.steps, int) or self.steps <= 0:
            raise ValueError(f"steps (the env-step budget) must be a positive integer, got {self.steps!r}")
        if not _whole(self.collectors, 1) or self.collectors > MAX_COLLECTORS:
            raise ValueError(f"collectors must be an integer from 1 to {MAX_COLLECTORS}, got {self.collectors!r}")
        if not isinstance(self.collect_ahead, bool):
            raise ValueError(f"collect_ahead must be true or false, got {self.collect_ahead!r}")
        if self.collect_ahead and self.learner == "ppo":
            raise ValueError(f"collect_ahead=true does not fit method {self.method!r}: its learner (ppo) is "
                             "on-policy and trains on the rollouts of the policy it updates; accepted: false")
        if self.round_steps <= 0 or self.warmup_steps < 0:
            raise ValueError(f"round_steps must be > 0 and warmup_steps >= 0, got {self.round_steps}, {self.warmup_steps}")
        if not _whole(self.demos):
            raise ValueError(f"demos (teleoperated warm-start trajectories) must be an integer >= 0, got {self.demos!r}")
        if not (_finite_number(self.demo_noise) and 0.0 <= self.demo_noise < 1.0):
            raise ValueError(f"demo_noise (the share of demo steps replaced by a random action) must be a number "
                             f"in [0, 1), got {self.demo_noise!r}")
        if any(v is not None and v < 0 for v in (self.labels_per_round, self.max_labels)):
            raise ValueError(f"labels_per_round and max_labels must be >= 0, got {self.labels_per_round}, {self.max_labels}")
        if label_stretches(self.label_schedule) and self.labels_per_round is not None:
            raise ValueError(f"label_schedule={self.label_schedule!r} and labels_per_round={self.labels_per_round} "
                             "both set the comparisons a round; accepted: one of them")
        if self.label_queries is not None and self.label_queries not in LABEL_QUERIES:
            raise ValueError(f"unknown label_queries {self.label_queries!r}; accepted: {', '.join(LABEL_QUERIES)}")
        if not 0.0 < self.label_top_fraction <= 1.0:
            raise ValueError(f"label_top_fraction must be in (0, 1], got {self.label_top_fraction!r}")
        if not _whole(self.label_pool_rounds):
            raise ValueError(f"label_pool_rounds must be an integer >= 0 (0: every round so far), "
                             f"got {self.label_pool_rounds!r}")
        if not 0.0 <= self.oracle_noise <= 0.5:
            raise ValueError(f"oracle_noise must be in [0, 0.5], got {self.oracle_noise}")
        if self.eval_temperature < 0:
            raise ValueError(f"eval_temperature must be >= 0, got {self.eval_temperature}")
        if not _whole(self.eval_video_frames):
            raise ValueError(f"eval_video_frames must be an integer >= 0 (0: no video), got {self.eval_video_frames!r}")
        if self.eval_every_rounds <= 0 or self.eval_episodes <= 0 or self.eval_batch <= 0:
            raise ValueError("eval_every_rounds, eval_episodes and eval_batch must be > 0, got "
                             f"{self.eval_every_rounds}, {self.eval_episodes}, {self.eval_batch}")
        if not 0.0 < self.eval_half_width <= 1.0:
            raise ValueError(f"eval_half_width must be in (0, 1] (the 95% interval's half width to stop at), "
                             f"got {self.eval_half_width!r}")

    @property
    def uses_labels(self) -> bool:
        return parts.method(self.method).uses_labels

    @property
    def reachability(self) -> str:
        """The reachability model's name (``none`` for a method without one)."""
        return parts.method(self.method).reachability_kind(self.density.kind)

    @property
    def subgoal_strategy(self) -> str:
        return parts.method(self.method).subgoals

    def queries(self, env_label_queries: str) -> str:
        """Which pairs the run asks (``label_queries``; None: the env's)."""
        return env_label_queries if self.label_queries is None else self.label_queries

    def label_cap(self, env_label_budget: int) -> int:
        """The most comparisons the run asks (0: no cap)."""
        return env_label_budget if self.max_labels is None else self.max_labels

    def policy_state_jitter(self, env_state_jitter: float) -> float:
        """The policy's state jitter (``policy.state_jitter``; None: the env's)."""
        return env_state_jitter if self.policy.state_jitter is None else self.policy.state_jitter

    def policy_state_jitter_in_round(self, env_state_jitter: float, round_index: int) -> float:
        """The state jitter round ``round_index`` trains with: none before the run has
        collected ``policy.jitter_from_step`` env steps, the policy's after."""
        if self.steps_through_round(round_index) < self.policy.jitter_from_step:
            return 0.0
        return self.policy_state_jitter(env_state_jitter)

    def exploration_for(self, env_goal_when_reachable: bool) -> "ExplorationConfig":
        """The exploration config with the env's choices filled in where it leaves them
        (``goal_when_reachable`` None: the env's)."""
        if self.exploration.goal_when_reachable is not None:
            return self.exploration
        return replace(self.exploration, goal_when_reachable=bool(env_goal_when_reachable))

    def policy_blocked_weight(self, env_blocked_weight: float) -> float:
        """The weight of the policy's blocked-move term (``policy.blocked_weight``; None: the env's)."""
        return env_blocked_weight if self.policy.blocked_weight is None else self.policy.blocked_weight

    def policy_ema_decay(self, env_ema_decay: float) -> float:
        """The acting policy's moving-average decay (``policy.ema_decay``; None: the env's)."""
        return env_ema_decay if self.policy.ema_decay is None else self.policy.ema_decay

    def labels_each_round(self, env_labels_per_round: int) -> int:
        """The comparisons the run asks a round without a ``label_schedule``."""
        return env_labels_per_round if self.labels_per_round is None else self.labels_per_round

    def labels_in_round(self, round_index: int, env_labels_per_round: int) -> int:
        """The comparisons the run asks in round ``round_index`` (its schedule's, else
        ``labels_each_round``); ``max_labels`` applies on top."""
        stretches = label_stretches(self.label_schedule)
        if not stretches:
            return self.labels_each_round(env_labels_per_round)
        for count, rounds in stretches:
            if round_index < rounds:
                return count
            round_index -= rounds
        return 0

    @property
    def learner(self) -> str:
        """The policy learner (``gear_core.parts.POLICY_LEARNERS``): ``gcsl`` or ``ppo``."""
        return parts.method(self.method).learner

    @property
    def reward(self) -> str:
        """The reward an RL learner optimises (``gear_core.parts.REWARD_MODELS``; ``none``
        for GCSL)."""
        return parts.method(self.method).reward

    @property
    def uses_density(self) -> bool:
        return parts.method(self.method).uses_density

    @property
    def n_rounds(self) -> int:
        n = self.collectors
        return -(-max(self.steps - n * self.warmup_steps, 0) // (n * self.round_steps))

    def steps_through_round(self, round_index: int) -> int:
        """Env steps of all collectors once round ``round_index`` is collected (round
        0: the warm start)."""
        n = self.collectors
        warm = n * self.warmup_steps
        return warm + min(round_index * n * self.round_steps, max(self.steps - warm, 0))

    def collector_steps(self, round_index: int, collector: int) -> int:
        """Env steps collector ``collector`` takes in round ``round_index`` (the round's
        steps shared evenly; the last round may be short)."""
        total = self.steps_through_round(round_index) - (self.steps_through_round(round_index - 1) if round_index else 0)
        base, extra = divmod(total, self.collectors)
        return base + (1 if collector < extra else 0)

    def with_overrides(self, **kwargs) -> "RunConfig":
        return replace(self, **kwargs)

    def to_params(self) -> dict[str, str]:
        """Every config value, flattened with dotted keys (for MLflow params)."""
        out: dict[str, str] = {}

        def walk(prefix: str, obj) -> None:
            for f in fields(obj):
                value = getattr(obj, f.name)
                key = f"{prefix}{f.name}"
                if hasattr(value, "__dataclass_fields__"):
                    walk(key + ".", value)
                else:
                    out[key] = str(value)

        walk("", self)
        return out

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "RunConfig":
        def net(x):
            return NetworkConfig(hidden=tuple(x["hidden"]), fourier_scale=x["fourier_scale"],
                                 fourier_std=x.get("fourier_std"))  # stored before it existed: the paper's

        d = dict(d)
        d.setdefault("oracle", LEGACY_ORACLES.get(d.get("env"), ""))  # stored before the choice: the old one
        if "label_schedule" not in d:  # stored before: what "the env's" label schedule was then
            for key, value in LEGACY_LABELS.get(d.get("env"), {}).items():
                if d.get(key) is None:
                    d[key] = value
        pol = dict(d.pop("policy"))
        pol["network"] = net(pol["network"])
        prox = dict(d.pop("proximity"))
        prox["network"] = net(prox["network"])
        dens = dict(d.pop("density"))
        if "autoregressive" in dens:
            dens["autoregressive"] = AutoregressiveDensityConfig(**dens["autoregressive"])
        dens = DensityConfig(**dens)
        expl = dict(d.pop("exploration"))
        for section, values in ((pol, LEGACY_VALUES["policy"]), (expl, LEGACY_VALUES["exploration"])):
            for key, value in values.items():
                section.setdefault(key, value)  # a config stored before the field existed: the old behaviour
        expl = ExplorationConfig(**expl)
        ppo = dict(d.pop("ppo", {}))  # runs stored before the RL baselines: the defaults (unused by them)
        if "hidden" in ppo:
            ppo["hidden"] = tuple(ppo["hidden"])
        clf = dict(d.pop("classifier", {}))
        if "network" in clf:
            clf["network"] = net(clf["network"])
        return RunConfig(**d, policy=PolicyConfig(**pol), proximity=ProximityConfig(**prox),
                         density=dens, exploration=expl, ppo=PPOConfig(**ppo), classifier=ClassifierConfig(**clf))
