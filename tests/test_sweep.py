"""Sweeps as flows: 2 envs x 2 methods x 2 seeds on a real Dask LocalCluster (2 worker
processes), tracked through a local MLflow tracking server; the report (tables,
success-curve figure, parent MLflow run); a second invocation that only reads back."""

import json
import time

import numpy as np
import pytest
from matplotlib.image import imread

from flows.sweep import SWEEP_EXPERIMENT, SWEEP_TAG, sweep_flow, sweep_run_id, write_partial_report
from flows.task_runners import make_task_runner
from infra.sweep_report import curve_band, read_results_json, results_json, success_curve_figure
from infra.tracking import client_for, default_artifact_root, default_tracking_uri
from infra.tracking_server import local_tracking_server
from tests.test_flow import _overrides

ENVS, METHODS, SEEDS, STEPS = ["four_rooms", "locobot"], ["gear", "gcsl"], [0, 1], 300
NAME = "tiny"


def _tiny() -> dict:
    return _overrides() | {"round_steps": 150, "warmup_steps": 150, "labels_per_round": 20,
                           "eval_every_rounds": 1, "eval_episodes": 2, "eval_video_frames": 0}  # videos: test_flow


def _gear_run_flow_runs() -> int:
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowFilter, FlowFilterName

    with get_client(sync_client=True) as client:
        return client.count_flow_runs(flow_filter=FlowFilter(name=FlowFilterName(any_=["gear-run"])))


@pytest.fixture(scope="module")
def sweeps(prefect_harness, tmp_path_factory):
    """The same sweep invoked twice through one tracking server over the data dir's
    store, as `gear sweep` runs it; the wall time and gear-run flow runs of each."""
    data_dir = tmp_path_factory.mktemp("sweep-data")
    backend = default_tracking_uri(str(data_dir))
    partial_reports = []  # results.md and results.json as written while the first invocation went on

    def record_partial_report(store, name, specs, results):
        write_partial_report(store, name, specs, results)
        report = data_dir / "sweeps" / name
        partial_reports.append(((report / "results.md").read_text(), json.loads((report / "results.json").read_text())))

    with local_tracking_server(backend, default_artifact_root(backend)) as uri, pytest.MonkeyPatch.context() as mp:
        mp.setenv("GEAR_TORCH_THREADS", "1")  # the Dask workers inherit it: 2 runs share the 2 cores
        mp.setattr("flows.sweep.write_partial_report", record_partial_report)

        def invoke():
            flow_runs, started = _gear_run_flow_runs(), time.perf_counter()
            summary = sweep_flow.with_options(task_runner=make_task_runner("dask", dask_workers=2))(
                envs=ENVS, methods=METHODS, seeds=SEEDS, steps=STEPS, data_dir=str(data_dir), tracking_uri=uri,
                name=NAME, overrides=_tiny())
            return summary, time.perf_counter() - started, _gear_run_flow_runs() - flow_runs

        first = invoke()
        client = client_for(uri)
        env_steps = {r["run_id"]: [(m.step, m.timestamp) for m in client.get_metric_history(r["mlflow_run_id"], "env_steps")]
                     for r in first[0]["rows"]}
        second = invoke()
        yield {"data_dir": data_dir, "uri": uri, "first": first, "second": second, "env_steps_after_first": env_steps,
               "partial_reports": partial_reports}


def test_a_sweep_trains_one_run_per_env_method_and_seed(sweeps):
    summary, _, gear_runs = sweeps["first"]
    rows = summary["rows"]
    assert sorted((r["env"], r["method"], r["seed"]) for r in rows) == sorted(
        (e, m, s) for e in ENVS for m in METHODS for s in SEEDS)
    assert summary["ran"] == 8 and summary["already_finished"] == 0 and gear_runs == 8
    client = client_for(sweeps["uri"])
    for r in rows:
        assert r["run_id"] == sweep_run_id(NAME, r["env"], r["method"], r["seed"]) and r["ran"]
        assert 0.0 <= r["final_success"] <= 1.0 and r["final_success"] <= r["best_success"] <= 1.0
        assert r["final_success_low"] <= r["final_success"] <= r["final_success_high"]  # 2 episodes: wide
        assert r["final_success_high"] - r["final_success_low"] > 0.5
        assert r["env_steps"] == STEPS and r["wall_s"] > 0
        assert (r["labels"] == 0) if r["method"] == "gcsl" else (r["labels"] > 0), r
        run = client.get_run(r["mlflow_run_id"])
        assert run.info.status == "FINISHED" and run.data.tags[SWEEP_TAG] == NAME
        assert client.get_experiment(run.info.experiment_id).name == f"gear-{r['env']}"
        curve = summary["curves"][r["env"]][r["method"]][r["seed"]]
        assert [s for s, _ in curve] == [150, 300] and curve[-1][1] == r["final_success"]


def test_the_report_holds_the_tables_and_a_two_panel_figure(sweeps):
    summary, _, _ = sweeps["first"]
    report = sweeps["data_dir"] / "sweeps" / NAME
    assert summary["paths"] == {kind: str(report / f) for kind, f in
                                [("markdown", "results.md"), ("csv", "results.csv"), ("json", "results.json"),
                                 ("figure", "success_curves.png")]}
    markdown = (report / "results.md").read_text()
    for env in ENVS:
        for method in METHODS:
            finals = [r["final_success"] for r in summary["rows"] if (r["env"], r["method"]) == (env, method)]
            assert f"| {env} | {method} | 0, 1 | {np.mean(finals):.2f} | " in markdown
    assert len((report / "results.csv").read_text().splitlines()) == 1 + 8
    stored = json.loads((report / "results.json").read_text())
    assert len(stored["rows"]) == 8 and len(stored["aggregated"]) == 4
    rows, curves = read_results_json([("results.json", (report / "results.json").read_text())])  # the file alone rebuilds the figure
    assert curves == {e: {m: {s: [tuple(p) for p in c] for s, c in seeds.items()} for m, seeds in methods.items()}
                      for e, methods in summary["curves"].items()}
    assert sorted(r["run_id"] for r in rows) == sorted(r["run_id"] for r in summary["rows"])
    image = imread(report / "success_curves.png")
    height, width = image.shape[:2]
    assert width > 1.5 * height > 400 and image.shape[2] in (3, 4)  # two panels side by side
    assert image[..., :3].std() > 0.05  # not a blank canvas


def test_a_partial_report_is_written_each_time_a_run_ends_while_others_train(sweeps):
    partial = sweeps["partial_reports"]  # 8 runs on 2 workers: one report as each of the first 7 ends
    finished = [len(stored["rows"]) for _, stored in partial]
    assert finished == list(range(1, 8)), finished
    all_ids = {sweep_run_id(NAME, e, m, s) for e in ENVS for m in METHODS for s in SEEDS}
    for markdown, stored in partial:
        done = {r["run_id"] for r in stored["rows"]}
        assert done < all_ids
        head = markdown.split("\n")[0]
        assert head.startswith(f"Partial report: {len(done)} of 8 runs finished")
        assert sorted(head.split("Not finished yet: ")[1].rstrip(".").split(", ")) == sorted(all_ids - done)
        assert all(f"| {r['run_id']} |" in markdown for r in stored["rows"])
    final = (sweeps["data_dir"] / "sweeps" / NAME / "results.md").read_text()
    assert "Partial" not in final and final.startswith("## Per env and method")


def test_the_parent_mlflow_run_holds_the_figure_and_the_tables(sweeps):
    client = client_for(sweeps["uri"])
    first, second = sweeps["first"][0], sweeps["second"][0]
    assert first["parent_mlflow_run_id"] == second["parent_mlflow_run_id"]  # found again by its tag
    experiment = client.get_experiment_by_name(SWEEP_EXPERIMENT)
    parents = client.search_runs([experiment.experiment_id], filter_string=f"tags.`{SWEEP_TAG}` = '{NAME}'")
    assert [p.info.run_id for p in parents] == [first["parent_mlflow_run_id"]]
    assert parents[0].info.status == "FINISHED"
    artifacts = {a.path for a in client.list_artifacts(first["parent_mlflow_run_id"])}
    assert {"results.md", "results.csv", "results.json", "success_curves.png"} <= artifacts
    assert parents[0].data.metrics["runs_already_finished"] == 8 and parents[0].data.metrics["runs_ran"] == 0


def test_invoking_the_sweep_again_reads_the_finished_runs_back_without_training(sweeps):
    (first, first_s, _), (second, second_s, gear_runs) = sweeps["first"], sweeps["second"]
    assert second["ran"] == 0 and second["already_finished"] == 8 and gear_runs == 0
    assert not any(r["ran"] for r in second["rows"])
    strip = lambda rows: sorted(({k: v for k, v in r.items() if k != "ran"} for r in rows), key=lambda r: r["run_id"])  # noqa: E731
    assert strip(second["rows"]) == strip(first["rows"])
    client = client_for(sweeps["uri"])
    for r in second["rows"]:
        history = [(m.step, m.timestamp) for m in client.get_metric_history(r["mlflow_run_id"], "env_steps")]
        assert history == sweeps["env_steps_after_first"][r["run_id"]]
    assert second_s < 0.4 * first_s, (second_s, first_s)


def _sweep_args(*argv):
    import argparse

    from flows.sweep_cli import add_sweep_parser

    parser = argparse.ArgumentParser(prog="gear")
    add_sweep_parser(parser.add_subparsers(dest="command"))
    return parser.parse_args(["sweep", *argv])


def test_gear_sweep_prints_the_table_and_refuses_to_change_a_stored_run(sweeps, capsys):
    from flows.sweep_cli import cmd_sweep

    same = ["--envs", *ENVS, "--methods", *METHODS, "--seeds", *map(str, SEEDS), "--steps", str(STEPS),
            "--data-dir", str(sweeps["data_dir"]), "--tracking-uri", sweeps["uri"], "--name", NAME,
            "--task-runner", "dask", "--dask-workers", "2", "--set", "round_steps=150", "--set", "eval_episodes=2"]
    assert cmd_sweep(_sweep_args(*same)) == 0
    out = capsys.readouterr().out
    for env in ENVS:
        for method in METHODS:
            assert f"| {env} | {method} | 0, 1 | " in out
    assert "0 trained, 8 already finished" in out and str(sweeps["data_dir"] / "sweeps" / NAME / "success_curves.png") in out
    with pytest.raises(ValueError, match=f"run '{sweep_run_id(NAME, 'four_rooms', 'gear', 0)}' is stored with "
                                         "eval_episodes=2, not 3; a sweep keeps its runs' config"):
        cmd_sweep(_sweep_args(*same, "--set", "eval_episodes=3"))
    with pytest.raises(ValueError, match="is stored with steps=300, more than the sweep's 150"):
        cmd_sweep(_sweep_args(*same, "--steps", "150"))


def test_a_bad_env_stops_the_sweep_before_anything_is_written(prefect_harness, tmp_path):
    data_dir = tmp_path / "data"
    with pytest.raises(ValueError, match="unknown env 'mars'; accepted: "):
        sweep_flow(envs=["mars"], methods=["gear"], seeds=[0], steps=300, data_dir=str(data_dir))
    assert not data_dir.exists()


def test_bad_sweep_values_are_named(tmp_path):
    from flows.sweep import plan_sweep

    def plan(**kw):
        args = dict(envs=["four_rooms"], methods=["gear"], seeds=[0], steps=300, data_dir=str(tmp_path / "d"),
                    name="ok", overrides=None, steps_per_env=None) | kw
        return plan_sweep(**args)

    assert [s.run_id for s in plan(seeds=[0, 2])] == ["sweep-ok-four_rooms-gear-s0", "sweep-ok-four_rooms-gear-s2"]
    for kw, message in [({"methods": ["sarsa"]}, "unknown method 'sarsa'"),
                        ({"name": "my sweep"}, "sweep name 'my sweep' is not accepted"),
                        ({"seeds": [1, 1]}, "1 is given twice"), ({"seeds": [-1]}, "seed -1 is not accepted"),
                        ({"steps": 0}, "steps 0 is not accepted"),
                        ({"steps_per_env": {"locobot": 100}}, "names 'locobot', which is not one of the sweep's envs"),
                        ({"overrides": {"policy.nope": 1}}, "unknown config field 'policy.nope'"),
                        ({"overrides_per_env": {"pusher": {"demos": 2}}}, "name 'pusher', which is not one of"),
                        ({"overrides_per_env": {"four_rooms": {"demos": 2}}}, "demos=2: env 'four_rooms' has no "
                                                                              "teleoperation script"),
                        ({"overrides_per_env": {"four_rooms": {"seed": 1}}},
                         "--set seed=1 is not accepted: the run's seed is given by --seed"),
                        ({"overrides": {"steps": 10}}, "--set steps=10 is not accepted: the run's steps")]:
        with pytest.raises(ValueError, match=message):
            plan(**kw)
    assert not (tmp_path / "d").exists()


def test_an_envs_own_overrides_go_over_the_sweeps_for_its_runs_only(tmp_path):
    from flows.sweep import plan_sweep
    from flows.sweep_cli import parse_overrides_per_env

    per_env = parse_overrides_per_env(["pusher:demos=10", "pusher:policy.demo_fraction=0.25", "four_rooms:eval_episodes=3"])
    assert per_env == {"pusher": {"demos": 10, "policy.demo_fraction": 0.25}, "four_rooms": {"eval_episodes": 3}}
    with pytest.raises(ValueError, match=r"--set-env 'pusher=demos' is not ENV:KEY=VALUE"):
        parse_overrides_per_env(["pusher=demos"])
    specs = plan_sweep(envs=["four_rooms", "pusher"], methods=["gcsl"], seeds=[0], steps=300,
                       data_dir=str(tmp_path / "d"), name="ok", overrides={"eval_episodes": 4, "demos": 0},
                       steps_per_env=None, overrides_per_env={"pusher": {"demos": 10, "policy.demo_fraction": 0.25}})
    assert {s.env: s.overrides for s in specs} == {
        "four_rooms": {"eval_episodes": 4, "demos": 0},
        "pusher": {"eval_episodes": 4, "demos": 10, "policy.demo_fraction": 0.25}}


def test_cli_values_are_checked_before_any_work(tmp_path):
    from flows.sweep_cli import cmd_sweep

    data_dir = tmp_path / "data"
    for argv, message in [(["--envs", "mars"], "unknown env 'mars'"),
                          (["--steps-per-env", "four_rooms:300"], "--steps-per-env 'four_rooms:300' is not ENV=N"),
                          (["--set", "policy.lr"], "--set 'policy.lr' is not KEY=VALUE"),
                          (["--task-runner", "dask", "--max-parallel", "2"], "--max-parallel 2 sets the threads runner")]:
        with pytest.raises(ValueError, match=message):
            cmd_sweep(_sweep_args("--data-dir", str(data_dir), *argv))
    assert not data_dir.exists()


def test_curve_band_is_the_mean_min_and_max_over_seeds():
    steps, mean, low, high = curve_band({0: [(100, 0.2), (200, 0.6), (300, 1.0)], 1: [(300, 0.5), (100, 0.4), (200, 0.2)]})
    assert steps.tolist() == [100, 200, 300]
    np.testing.assert_allclose(mean, [0.3, 0.4, 0.75])
    np.testing.assert_allclose(low, [0.2, 0.2, 0.5])
    np.testing.assert_allclose(high, [0.4, 0.6, 1.0])
    # unequal steps: the union within the range both cover, each seed interpolated onto it
    steps, mean, low, high = curve_band({0: [(0, 0.0), (100, 1.0)], 1: [(50, 0.5), (150, 0.5)], 2: []})
    assert steps.tolist() == [50, 100]
    np.testing.assert_allclose(low, [0.5, 0.5])
    np.testing.assert_allclose(high, [0.5, 1.0])
    np.testing.assert_allclose(mean, [0.5, 0.75])


def test_the_figure_has_one_panel_per_env(tmp_path):
    curves = {env: {"gear": {0: [(0, 0.0), (1000, 1.0)], 1: [(0, 0.2), (1000, 0.8)]}} for env in ("a", "b", "c")}
    height, width = imread(success_curve_figure(curves, tmp_path / "f.png")).shape[:2]
    one = imread(success_curve_figure({"a": curves["a"]}, tmp_path / "g.png")).shape[1]
    assert width > 2.5 * one and height < width / 2.5


def _row(env, method, seed, final):
    return {"env": env, "method": method, "seed": seed, "final_success": final, "final_success_low": final - 0.1,
            "final_success_high": min(1.0, final + 0.1), "best_success": final, "final_greedy_success": float("nan"),
            "subgoals_reached": 0.5, "labels": 10, "env_steps": 1000, "wall_s": 1.0,
            "run_id": f"sweep-x-{env}-{method}-s{seed}", "mlflow_run_id": "m", "ran": True}


def test_reports_of_several_sessions_merge_into_one_comparison(tmp_path):
    import subprocess
    import sys

    first = results_json([_row("four_rooms", "gear", 0, 0.5), _row("four_rooms", "vice", 0, 0.1)],
                         {"four_rooms": {"gear": {0: [(500, 0.2), (1000, 0.5)]}, "vice": {0: [(1000, 0.1)]}}})
    later = results_json([_row("four_rooms", "gear", 0, 0.9), _row("four_rooms", "gear", 1, 0.95)],
                         {"four_rooms": {"gear": {0: [(500, 0.9), (1000, 0.9)], 1: [(500, 0.3), (1000, 0.95)]}}})
    rows, curves = read_results_json([("a.json", first), ("b.json", later)])
    finals = {(r["method"], r["seed"]): r["final_success"] for r in rows}
    assert finals == {("gear", 0): 0.9, ("vice", 0): 0.1, ("gear", 1): 0.95}  # the later file wins
    assert curves["four_rooms"]["gear"] == {0: [(500, 0.9), (1000, 0.9)], 1: [(500, 0.3), (1000, 0.95)]}
    assert rows[0]["final_greedy_success"] != rows[0]["final_greedy_success"]  # null read back as nan
    with pytest.raises(ValueError, match="b.json: no 'rows' list"):
        read_results_json([("a.json", first), ("b.json", "{}")])
    with pytest.raises(ValueError, match="c.json: not JSON"):
        read_results_json([("c.json", "rows")])
    with pytest.raises(ValueError, match="d.json: row 0 lacks seed, final_success"):
        read_results_json([("d.json", '{"rows": [{"env": "four_rooms", "method": "gear"}]}')])
    (tmp_path / "a.json").write_text(first)
    (tmp_path / "b.json").write_text(later)
    out = subprocess.run([sys.executable, "bench/comparison.py", str(tmp_path / "a.json"), str(tmp_path / "b.json"),
                          "--out", str(tmp_path / "report")], capture_output=True, text=True, check=True).stdout
    assert "| four_rooms | gear | 0, 1 | 0.93 | 0.90, 0.95 |" in out
    assert "| four_rooms | gear | s0: 0.5k, s1: 1k |" in out and "| four_rooms | vice | s0: - |" in out
    assert (tmp_path / "report" / "comparison.md").read_text() in out
    assert imread(tmp_path / "report" / "success_curves.png").shape[1] > 400
