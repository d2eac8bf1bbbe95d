"""prefect.yaml: every deployment points at a real flow and passes only parameters it takes."""

import importlib
import inspect
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
DEPLOYMENTS = yaml.safe_load((ROOT / "prefect.yaml").read_text())["deployments"]


@pytest.mark.parametrize("deployment", DEPLOYMENTS, ids=[d["name"] for d in DEPLOYMENTS])
def test_deployment_entrypoint_and_parameters_match_the_flow(deployment):
    path, name = deployment["entrypoint"].split(":")
    module = importlib.import_module(path[:-3].replace("/", "."))
    flow = getattr(module, name)
    params = inspect.signature(flow.fn).parameters
    assert set(deployment.get("parameters", {})) <= set(params), deployment["name"]
    assert deployment["work_pool"]["name"] == "gear"


def test_every_env_has_a_deployment_and_harvest_is_scheduled():
    from envs import available_envs

    envs = {d["parameters"].get("env") for d in DEPLOYMENTS}
    assert set(available_envs()) <= envs
    harvest = next(d for d in DEPLOYMENTS if d["name"] == "harvest-labels")
    assert harvest["schedules"][0]["interval"] <= 600


def test_deployment_overrides_build_a_valid_config():
    from flows.gear_flow import build_config

    for d in DEPLOYMENTS:
        p = d.get("parameters", {})
        if "env" in p and "overrides" in p:
            params = build_config(p["env"], p["method"], p["labeler"], p["steps"], p["seed"], p["overrides"]).to_params()
            for key, value in p["overrides"].items():
                assert params[key] == str(value), (d["name"], key)
