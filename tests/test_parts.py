"""Methods as parts (gear_core.parts): a density registered from this file alone runs in
a flow; the autoregressive density runs as ``gear-ar``; bad part names and parts that
do not fit the env stop before any work."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from flows.cli import main as cli_main
from flows.gear_flow import build_config, gear_run_flow
from gear_core.config import AutoregressiveDensityConfig, DensityConfig
from gear_core.density import TabularDensity
from gear_core.parts import REACHABILITY_MODELS, ReachabilityPart, reachability_part, register_reachability
from gear_core.relabel import remove_stationary, stream_ends
from infra.checkpoints import density_from_bytes
from infra.blob_store import LocalBlobStore
from infra.shards import RunStore
from tasks.buffer import frame_states, stream_ids
from tests.test_flow import _overrides


class RadiusDensity:
    """A toy reachability model: a candidate is reachable when it lies within ``radius``
    of the state; it counts the window pairs it was given and the fits it had."""

    def __init__(self, radius: float, pairs: int = 0, fits: int = 0) -> None:
        self.radius, self.pairs, self.fits = radius, pairs, fits

    def add_streams(self, states, next_states, stream_ids_, window):
        ends = stream_ends(stream_ids_)
        added = int(np.minimum(window, ends - np.arange(len(states)) + 1).sum()) if len(states) else 0
        self.pairs += added
        return added

    def fit(self, rng):
        self.fits += 1
        return {"fits": float(self.fits)}

    def reachable(self, state, candidates, threshold):
        return np.linalg.norm(np.atleast_2d(candidates) - np.asarray(state), axis=-1) <= self.radius

    def summary(self):
        return {"density_pairs": float(self.pairs)}

    def to_bytes(self):
        return json.dumps({"radius": self.radius, "pairs": self.pairs, "fits": self.fits}).encode()

    @classmethod
    def from_bytes(cls, data):
        return cls(**json.loads(data))


@pytest.fixture
def radius_part():
    part = register_reachability(ReachabilityPart(
        "radius", create=lambda spec, config, seed: RadiusDensity(0.3), load=RadiusDensity.from_bytes))
    yield part
    del REACHABILITY_MODELS["radius"]


def test_a_density_registered_from_a_test_file_runs_in_a_flow(prefect_harness, tmp_path, radius_part):
    over = {**_overrides(), "density.kind": "radius", "eval_video_frames": 0}
    summary = gear_run_flow(steps=1200, seed=6, data_dir=str(tmp_path), run_id="radius", overrides=over)
    assert summary["env_steps"] == 1200
    run = RunStore(LocalBlobStore(tmp_path), "radius")
    dens, counted = density_from_bytes(run.store.get_bytes(run.checkpoint_key("density", 2)), "radius")
    assert isinstance(dens, RadiusDensity) and dens.fits == 3 and len(counted) == 3  # one fit a round, 3 shards
    # it was handed the same window pairs the tabular density counts from the same shards
    tab = TabularDensity(np.full(2, -0.6), np.full(2, 0.6), (24, 24))
    for key in run.shards():
        df = run.read_shard(key)
        s, ns = frame_states(df, "obs", 2), frame_states(df, "next_obs", 2)
        moved = remove_stationary(s, ns)
        tab.add_streams(s[moved], ns[moved], stream_ids(df)[moved], 20)
    assert dens.pairs == tab.total_pairs > 0
    # and collection asked it: rounds 1 and 2 record candidates seen and reachable
    records = [run.read_record(f"collect-{r:06d}-c000") for r in (1, 2)]
    seen = sum(r["stats"]["candidates_seen"] for r in records)
    assert seen > 0 and 0 < sum(r["stats"]["candidates_reachable"] for r in records) < seen


def test_gear_ar_trains_the_autoregressive_density_in_the_flow_and_resumes(prefect_harness, tmp_path):
    from gear_core.ar_density import AutoregressiveDensity

    over = {**_overrides(), "eval_video_frames": 0, "density.autoregressive.steps_per_fit": 20,
            "density.autoregressive.batch_size": 128, "density.autoregressive.hidden": (16,)}
    gear_run_flow(method="gear-ar", steps=800, seed=7, data_dir=str(tmp_path), run_id="ar", overrides=over)
    run = RunStore(LocalBlobStore(tmp_path), "ar")
    first, _ = density_from_bytes(run.store.get_bytes(run.checkpoint_key("density", 1)), "autoregressive")
    assert isinstance(first, AutoregressiveDensity) and first.fit_steps == 40  # rounds 0 and 1, 20 steps each
    summary = gear_run_flow(method="gear-ar", steps=1200, seed=7, data_dir=str(tmp_path), run_id="ar", overrides=over)
    assert summary["env_steps"] == 1200
    second, counted = density_from_bytes(run.store.get_bytes(run.checkpoint_key("density", 2)), "autoregressive")
    assert second.fit_steps == 60 and len(counted) == 3 and second.total_pairs > first.total_pairs
    assert second.config.steps_per_fit == 20 and second.config.hidden == (16,)


def test_an_unknown_part_stops_before_any_work_naming_the_accepted_ones(tmp_path, capsys):
    with pytest.raises(ValueError, match=r"unknown density.kind 'kde'; accepted: autoregressive, tabular"):
        build_config("four_rooms", "gear", "oracle", 1000, 0, {"density.kind": "kde"})
    rc = cli_main(["run", "--steps", "800", "--data-dir", str(tmp_path), "--set", "density.kind=kde"])
    assert rc == 2 and "accepted: autoregressive, tabular" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing written
    with pytest.raises(ValueError, match=r"unknown method 'gear-kde'; accepted: gear, gear-ar, huge, gcsl"):
        build_config("four_rooms", "gear-kde", "oracle", 1000, 0, None)


def test_a_part_that_does_not_fit_the_env_is_refused_with_what_would():
    no_bins = SimpleNamespace(low=np.zeros(4), high=np.ones(4), density_bins=(), periodic_dims=())
    with pytest.raises(ValueError, match=r"tabular.*4-D state.*no density_bins.*density.bins.*autoregressive"):
        reachability_part("tabular").check(no_bins, DensityConfig())
    reachability_part("tabular").check(no_bins, DensityConfig(bins=(5, 5, 5, 5)))  # bins given: fits
    with pytest.raises(ValueError, match=r"autoregressive.*4-D state.*no density_bins.*density.autoregressive.bins"):
        reachability_part("autoregressive").check(no_bins, DensityConfig())
    reachability_part("autoregressive").check(no_bins, DensityConfig(autoregressive=AutoregressiveDensityConfig(bins=5)))
    with pytest.raises(ValueError, match=r"kitchen: .*bins \(5, 5\) gives 2 dimensions; the state has 4"):
        build_config("kitchen", "gear-ar", "oracle", 1000, 0, {"density.autoregressive.bins": (5, 5)})


def test_gear_parts_names_modules_that_register_parts_before_the_cli_reads_its_arguments(tmp_path, monkeypatch,
                                                                                          capsys):
    (tmp_path / "lab_parts.py").write_text(
        "from gear_core.parts import Method, register_method\n"
        "register_method(Method('gear-lab', 'proximity_reachable', 'autoregressive', 'bradley_terry'))\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("GEAR_PARTS", "lab_parts")
    from flows.cli import build_parser
    from gear_core.parts import METHODS

    try:
        args = build_parser().parse_args(["run", "--method", "gear-lab"])
        assert args.method == "gear-lab" and build_config("four_rooms", "gear-lab", "oracle", 1000, 0,
                                                          None).reachability == "autoregressive"
    finally:
        METHODS.pop("gear-lab", None)
    monkeypatch.setenv("GEAR_PARTS", "lab_parts, no_such_lab_module")
    assert cli_main(["envs"]) == 2
    assert "GEAR_PARTS='lab_parts, no_such_lab_module': cannot import 'no_such_lab_module'" in capsys.readouterr().err


def test_a_locobot_run_stored_with_the_table_resumes_with_it_after_the_default_became_autoregressive():
    from dataclasses import replace

    from flows.gear_flow import resumed_config
    from gear_core.config import RunConfig

    new = build_config("locobot", "gear", "oracle", 60_000, 0, {})
    assert new.density.kind == "autoregressive"  # LoCoBot's default since 2026-12-20
    assert build_config("locobot", "gear", "oracle", 60_000, 0, {"density.kind": "tabular"}).density.kind == "tabular"
    stored = RunConfig.from_dict(json.loads(json.dumps(
        replace(new, steps=54_000, density=replace(new.density, kind="tabular")).to_dict())))
    resumed = resumed_config(stored, new, "lb-s0", overridden=("steps",))
    assert resumed.density.kind == "tabular" and resumed.steps == 60_000


def test_the_acting_average_s_decay_is_the_env_s_and_a_stored_run_keeps_its_own():
    from dataclasses import replace

    import torch

    from envs import env_spec
    from flows.gear_flow import resumed_config
    from gear_core.config import PolicyConfig, RunConfig
    from gear_core.policy import GoalPolicy, train_policy

    assert env_spec("locobot").ema_decay == 0.999  # LoCoBot's since 2026-12-23
    assert env_spec("four_rooms").ema_decay == env_spec("pusher").ema_decay == 0.995
    new = build_config("locobot", "gear", "oracle", 60_000, 0, {})
    assert new.policy.ema_decay is None and new.policy_ema_decay(env_spec("locobot").ema_decay) == 0.999
    assert build_config("locobot", "gear", "oracle", 60_000, 0, {"policy.ema_decay": 0}).policy_ema_decay(0.999) == 0.0
    # a run stored before the env chose (its config says 0.995) resumes with 0.995
    stored = RunConfig.from_dict(json.loads(json.dumps(
        replace(new, steps=54_000, policy=replace(new.policy, ema_decay=0.995)).to_dict())))
    resumed = resumed_config(stored, new, "lb-s0", overridden=("steps",))
    assert resumed.policy_ema_decay(env_spec("locobot").ema_decay) == 0.995 and resumed.steps == 60_000
    for bad in (1.0, -0.1, "0.9"):
        with pytest.raises(ValueError, match=r"ema_decay must be a number in \[0, 1\) or None"):
            PolicyConfig(ema_decay=bad)
    with pytest.raises(ValueError, match=r"--set policy.ema_decay=1.5 is not accepted"):
        build_config("locobot", "gear", "oracle", 60_000, 0, {"policy.ema_decay": 1.5})
    # gear_core does not guess the env's: a moving average with an unresolved decay is refused
    policy = GoalPolicy(np.zeros(2), np.ones(2), 4, PolicyConfig(), 0)
    states = np.random.default_rng(0).random((20, 2)).astype(np.float32)
    with pytest.raises(ValueError, match="config.ema_decay is None"):
        train_policy(policy, torch.optim.Adam(policy.parameters()), states, np.zeros(20, np.int64), states,
                     np.zeros(20, np.int64), PolicyConfig(), np.random.default_rng(0), ema=policy)
