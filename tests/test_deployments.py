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


def test_every_env_has_a_deployment_and_harvest_is_scheduled_paused():
    from envs import available_envs

    envs = {d["parameters"].get("env") for d in DEPLOYMENTS}
    assert set(available_envs()) <= envs
    harvest = next(d for d in DEPLOYMENTS if d["name"] == "harvest-labels")
    assert harvest["schedules"][0]["interval"] <= 600
    assert harvest["schedules"][0]["active"] is False  # it needs credentials: deployed paused


def test_the_readme_steps_start_a_server_and_name_real_deployments():
    """The README's steps (run literally by scripts/check_prefect_steps.py) start the
    server they talk to, and every deployment they name exists as flow/deployment."""
    import sys

    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        from check_prefect_steps import readme_blocks
    finally:
        sys.path.pop(0)
    steps, resume = readme_blocks()[:2]
    lines = [line.split("#")[0].strip() for line in steps.splitlines()]
    server = next(i for i, line in enumerate(lines) if "prefect server start" in line)
    assert "--background" not in lines[server]  # its server dies at its first log line (README)
    assert server < lines.index("prefect work-pool create gear --type process")
    assert "export PREFECT_API_URL=http://127.0.0.1:4200/api" in lines
    names = set()
    for d in DEPLOYMENTS:
        path, name = d["entrypoint"].split(":")
        flow = getattr(importlib.import_module(path[:-3].replace("/", ".")), name)
        names.add(f"{flow.name}/{d['name']}")
    named = [n for block in (steps, resume) for n in __import__("re").findall(r"'([\w-]+/[\w-]+)'", block)]
    assert named and set(named) <= names, (named, names)


def test_deployment_overrides_build_a_valid_config():
    from flows.gear_flow import build_config

    for d in DEPLOYMENTS:
        p = d.get("parameters", {})
        if "env" in p and "overrides" in p:
            params = build_config(p["env"], p["method"], p["labeler"], p["steps"], p["seed"], p["overrides"]).to_params()
            for key, value in p["overrides"].items():
                assert params[key] == str(value), (d["name"], key)
