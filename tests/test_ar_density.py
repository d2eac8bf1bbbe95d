"""The autoregressive density: a proper distribution over cell pairs, maximum likelihood
that reaches the entropy of a known joint, reachability that agrees with the tabular
counts on Four Rooms, and bytes that load back to the same model."""

from __future__ import annotations

import itertools
import re

import numpy as np
import pytest
import torch

from envs import make_env
from gear_core.ar_density import AutoregressiveDensity, AutoregressiveDensityConfig
from gear_core.density import TabularDensity
from gear_core.relabel import hindsight_indices, remove_stationary, stream_ends

torch.set_num_threads(1)
SMALL = AutoregressiveDensityConfig(bins=3, hidden=(32, 32), fourier_scale=4, batch_size=256)


def grid_centres(bins: int, dims: int) -> np.ndarray:
    """Every combination of cell centres of [0, 1]^dims cut into ``bins`` cells a dimension."""
    return (np.array(list(itertools.product(range(bins), repeat=dims))) + 0.5) / bins


# ---- 1. a distribution over the grid -----------------------------------------------------
@pytest.mark.parametrize("periodic_dims", [(), (1,)])
def test_the_modelled_joint_sums_to_one_over_all_cell_pairs(periodic_dims):
    rng = np.random.default_rng(0)
    dens = AutoregressiveDensity(np.zeros(2), np.ones(2), SMALL, seed=3, periodic_dims=periodic_dims)
    x = grid_centres(3, 4)  # 2 state dims + 2 goal dims, 3 cells each: 81 cell pairs
    assert len(x) == 81
    before = np.exp(dens.log_prob(x[:, :2], x[:, 2:]))
    assert before.sum() == pytest.approx(1.0, abs=1e-5)
    # trained on a skewed set of pairs it is no longer near uniform, and still sums to 1
    s = rng.random((500, 2)) * [1.0, 0.3]
    dens.add_pairs(s, np.clip(s + rng.normal(0, 0.1, s.shape), 0, 1))
    dens.fit(rng, steps=100)
    after = np.exp(dens.log_prob(x[:, :2], x[:, 2:]))
    assert after.sum() == pytest.approx(1.0, abs=1e-5)
    assert after.max() > 5 * before.max()
    # a mass of a cell pair: any point of the cell pair has the centres' log_prob
    jitter = x + rng.uniform(-1 / 6 + 1e-9, 1 / 6 - 1e-9, x.shape)
    np.testing.assert_allclose(dens.log_prob(jitter[:, :2], jitter[:, 2:]), np.log(after), atol=1e-6)


def test_cells_are_the_tabular_cells():
    low, high = np.array([-0.6, -1.0]), np.array([0.6, 2.0])
    ar = AutoregressiveDensity(low, high, AutoregressiveDensityConfig(bins=(24, 5)), seed=0)
    tab = TabularDensity(low, high, (24, 5))
    s = np.random.default_rng(1).uniform(low - 0.1, high + 0.1, size=(1000, 2))  # some outside: edge cells
    np.testing.assert_array_equal(np.ravel_multi_index(ar.cell_indices(s).T, (24, 5)), tab.cells(s))


def test_pairs_are_the_tabular_window_pairs_drawn_uniformly():
    # 1-d states in [0, 1) with 4 cells, the hand-counted streams of test_gear_core:
    # window 2 on cells 0 -> 1 -> 2 -> 3 gives the pairs (0,1) (0,2) (1,2) (1,3) (2,3)
    ar = AutoregressiveDensity(np.array([0.0]), np.array([1.0]), AutoregressiveDensityConfig(bins=4), seed=0)
    added = ar.add_streams(np.array([[0.1], [0.3], [0.6]]), np.array([[0.3], [0.6], [0.9]]), np.zeros(3, int), 2)
    assert added == 5 and ar.total_pairs == 5
    # a second call never pairs with the first; its two streams never pair with each other
    assert ar.add_streams(np.array([[0.1], [0.9]]), np.array([[0.3], [0.1]]), np.array([5, 6]), window=3) == 2
    pairs = ar.sample_pairs(np.random.default_rng(0), 70000)
    keys, freq = np.unique(pairs[:, 0] * 4 + pairs[:, 1], return_counts=True)
    expected = {(0, 1): 2, (0, 2): 1, (1, 2): 1, (1, 3): 1, (2, 3): 1, (3, 0): 1}  # 7 pairs
    assert dict(zip(keys.tolist(), (freq / 70000).round(2).tolist())) == \
        {a * 4 + b: round(c / 7, 2) for (a, b), c in expected.items()}


# ---- 2. maximum likelihood reaches the entropy -------------------------------------------
def test_learnt_nll_approaches_the_entropy_of_a_known_joint():
    rng = np.random.default_rng(0)
    bins = 4
    cells = np.array(list(itertools.product(range(bins), repeat=4)))  # 256 cell pairs
    p = rng.dirichlet(np.full(len(cells), 0.5))
    entropy = -(p * np.log(p)).sum()
    assert entropy == pytest.approx(4.865, abs=1e-3)

    def draw(n: int) -> tuple[np.ndarray, np.ndarray]:
        x = (cells[rng.choice(len(p), size=n, p=p)] + rng.random((n, 4))) / bins  # anywhere in the cells
        return x[:, :2], x[:, 2:]

    config = AutoregressiveDensityConfig(bins=bins, hidden=(64, 64), fourier_scale=16, batch_size=1024)
    dens = AutoregressiveDensity(np.zeros(2), np.ones(2), config, seed=0)
    dens.add_pairs(*draw(50000))
    fit = dens.fit(rng, steps=500)
    assert fit["nll_first"] > entropy + 0.3
    held_out = -dens.log_prob(*draw(20000)).mean()
    assert abs(held_out - entropy) < 0.05  # measured: 0.015
    centres = (cells + 0.5) / bins
    q = np.exp(dens.log_prob(centres[:, :2], centres[:, 2:]))
    kl = (p * np.log(p / q)).sum()  # the exact gap: cross-entropy - H
    assert 0 <= kl < 0.05  # measured: 0.024


# ---- 3. reachability against the tabular counts on Four Rooms ----------------------------
@pytest.fixture(scope="module")
def four_rooms_walks():
    """40 random walks of 400 steps from uniform starts, stationary steps removed."""
    env, rng = make_env("four_rooms"), np.random.default_rng(0)
    states, next_states, ids = [], [], []
    for i in range(40):
        env.reset(seed=i, options={"state": rng.uniform(-0.6, 0.6, 2)})
        for _ in range(400):
            states.append(env.state.copy())
            env.step(int(rng.integers(9)))
            next_states.append(env.state.copy())
            ids.append(i)
    states, next_states, ids = np.array(states), np.array(next_states), np.array(ids)
    moved = remove_stationary(states, next_states)
    return env.spec_, states[moved], next_states[moved], ids[moved]


@pytest.fixture(scope="module")
def fitted_pair(four_rooms_walks):
    spec, s, ns, ids = four_rooms_walks
    tab = TabularDensity(spec.low, spec.high, (12, 12))
    ar = AutoregressiveDensity(spec.low, spec.high, AutoregressiveDensityConfig(bins=12), seed=0)
    assert tab.add_streams(s, ns, ids, window=20) == ar.add_streams(s, ns, ids, window=20) == tab.total_pairs
    ar.fit(np.random.default_rng(1), steps=500)
    return tab, ar


def test_reachable_agrees_with_the_tabular_counts_on_four_rooms(four_rooms_walks, fitted_pair):
    _, s, ns, ids = four_rooms_walks
    tab, ar = fitted_pair
    rng = np.random.default_rng(2)
    t1, t2 = hindsight_indices(stream_ends(ids), 20, 500, rng)  # pairs the robot made within 20 steps
    a, b = rng.integers(0, len(s), 500), rng.integers(0, len(s), 500)  # any two visited states
    for fr, to, tab_rate in ((s[t1], ns[t2], (0.95, 1.0)), (s[a], ns[b], (0.15, 0.35))):
        by_count = tab.count(fr, to) >= 5
        by_model = np.array([ar.reachable(f, c[None], 5)[0] for f, c in zip(fr, to)])
        assert tab_rate[0] <= by_count.mean() <= tab_rate[1]
        assert (by_model == by_count).mean() >= 0.93  # measured: 0.972 on window pairs, 0.964 on random ones
    # the same mass, queried state against many candidates at once
    np.testing.assert_allclose(ar.expected_count(s[a[0]], ns[b[:50]]),
                               [ar.expected_count(s[a[0]], c[None])[0] for c in ns[b[:50]]], rtol=1e-5)


def test_across_a_wall_with_no_door_nearby_nothing_is_reachable(fitted_pair):
    """The two right rooms share a wall (y = 0, x in (0, 0.6)) and no door: the way
    round goes through all four rooms, far over 20 steps. Next to each other in a
    room, both densities see a way."""
    tab, ar = fitted_pair
    xs = np.array([0.15, 0.25, 0.35, 0.45])
    below = [np.stack([xs, np.full(4, y)], 1) for y in (-0.05, -0.15)]
    above = [np.stack([xs, np.full(4, y)], 1) for y in (0.05, 0.15)]
    fr = np.concatenate([below[0], below[0], below[1], above[0]])
    to = np.concatenate([above[0], above[1], above[0], below[0]])
    assert (tab.count(fr, to) == 0).all()
    counts = np.array([ar.expected_count(f, c[None])[0] for f, c in zip(fr, to)])
    assert not np.array([ar.reachable(f, c[None], 5)[0] for f, c in zip(fr, to)]).any()
    assert counts.max() < 3.5  # measured: 2.79 (seeds 0-3: 1.99-2.84); the tabular count: 0
    near = np.stack([xs, np.full(4, -0.15)], 1)
    assert (tab.count(near, below[0]) >= 5).all()
    assert np.array([ar.reachable(f, c[None], 5)[0] for f, c in zip(near, below[0])]).all()


# ---- 4. bytes and bad input ---------------------------------------------------------------
def test_bytes_round_trip_gives_identical_log_probs_and_training():
    rng = np.random.default_rng(0)
    dens = AutoregressiveDensity(np.array([-1.0, 0.0]), np.array([1.0, 3.0]), SMALL, seed=5, periodic_dims=(0,))
    s = rng.uniform([-1, 0], [1, 3], size=(300, 2))
    dens.add_streams(s[:-1], s[1:], np.repeat([0, 1, 2], [100, 100, 99]), window=7)
    dens.fit(rng, steps=20)
    again = AutoregressiveDensity.from_bytes(dens.to_bytes())
    q = rng.uniform([-1, 0], [1, 3], size=(200, 2))
    np.testing.assert_array_equal(again.log_prob(q[:100], q[100:]), dens.log_prob(q[:100], q[100:]))
    assert (again.total_pairs, again.fit_steps, again.config, again.periodic_dims) == \
        (dens.total_pairs, 20, SMALL, (0,))
    # it trains on from where it was: same pairs, same optimiser state
    dens.fit(np.random.default_rng(9), steps=10)
    again.fit(np.random.default_rng(9), steps=10)
    np.testing.assert_array_equal(again.log_prob(q[:100], q[100:]), dens.log_prob(q[:100], q[100:]))


@pytest.mark.parametrize("field, value, accepted", [
    ("bins", 0, r"an integer in \[1, 32767\]"),
    ("bins", (20, -1), r"an integer in \[1, 32767\]"),
    ("hidden", (64, 0), "positive integer widths"),
    ("fourier_scale", -2, "an integer >= 0"),
    ("lr", float("nan"), "a finite number > 0"),
    ("batch_size", 0, "a positive integer"),
    ("steps_per_fit", 2.5, "a positive integer"),
])
def test_bad_config_values_say_what_is_accepted(field, value, accepted):
    with pytest.raises(ValueError, match=rf"AutoregressiveDensityConfig\.{field} must be {accepted}.*got {re.escape(repr(value))}"):
        AutoregressiveDensityConfig(**{field: value})


def test_bad_inputs_say_what_is_accepted():
    with pytest.raises(ValueError, match=r"bins \(20, 20, 20\) gives 3 dimensions; the state has 2"):
        AutoregressiveDensity(np.zeros(2), np.ones(2), AutoregressiveDensityConfig(bins=(20, 20, 20)), seed=0)
    with pytest.raises(ValueError, match=r"state_high \[1.0, 0.0\] must lie above state_low \[0.0, 0.0\]"):
        AutoregressiveDensity(np.zeros(2), np.array([1.0, 0.0]), SMALL, seed=0)
    dens = AutoregressiveDensity(np.zeros(2), np.ones(2), SMALL, seed=0)
    with pytest.raises(ValueError, match="no pairs to fit"):
        dens.fit(np.random.default_rng(0), steps=1)
    with pytest.raises(ValueError, match="window must be a positive integer.*got 0"):
        dens.add_streams(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros(3), window=0)
    with pytest.raises(ValueError, match="not an autoregressive density checkpoint"):
        AutoregressiveDensity.from_bytes(b"not a checkpoint")
