"""The policy as an MLflow Model, and the registry entry of each run's deployable policy.

At every evaluation the evaluated policy is logged as an MLflow Model (pyfunc flavour,
"Logged models" in the UI, linked to the run, the evaluation's numbers as its params). Its
signature: a DataFrame with columns ``state_0..state_{d-1}`` and ``goal_0..goal_{d-1}``
(floats) in, a column ``action`` (the discrete action) out; params ``temperature``
(0 = the most likely action; the default is the temperature the run was evaluated
with) and ``seed`` (for sampling). The model is saved as code (MLflow's "models from
code": ``infra/policy_pyfunc.py`` is copied into it, nothing is pickled); loading it
needs this package installed, for the policy network.

The deployable policy of a run (the rule: the evaluation with the best lower 95%
Wilson bound of success from rho_0; ties go to the later one) is registered as a
version of ``gear-<env>-<method>``; the alias ``best`` points to the version with the
best lower bound over every run of that env and method, and the alias
``run-<run id>`` to the run's own. Every step looks up what an earlier, interrupted
attempt left (by the tags ``gear.run_id`` and ``gear.round``), so nothing is logged or
registered twice.
"""

from __future__ import annotations

import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import mlflow.pyfunc
import numpy as np
import pandas as pd
from mlflow.exceptions import MlflowException
from mlflow.models.signature import ModelSignature
from mlflow.tracking import MlflowClient
from mlflow.types.schema import ColSpec, ParamSchema, ParamSpec, Schema

CHECKPOINT_ARTIFACT = "checkpoint"
MODEL_CODE = Path(__file__).with_name("policy_pyfunc.py")
_ALIAS_RE = re.compile(r"[^A-Za-z0-9_-]")


def policy_signature(state_dim: int, temperature: float) -> ModelSignature:
    cols = [ColSpec("double", f"state_{k}") for k in range(state_dim)]
    cols += [ColSpec("double", f"goal_{k}") for k in range(state_dim)]
    params = ParamSchema([ParamSpec("temperature", "double", float(temperature)), ParamSpec("seed", "long", 0)])
    return ModelSignature(inputs=Schema(cols), outputs=Schema([ColSpec("long", "action")]), params=params)


def registered_model_name(env: str, method: str) -> str:
    return f"gear-{env}-{method}"


def run_alias(run_id: str) -> str:
    return "run-" + _ALIAS_RE.sub("-", run_id)


@dataclass(frozen=True)
class PolicyModelInfo:
    """What a logged policy model is: where it came from and how it did."""

    run_id: str  # the gear run id
    mlflow_run_id: str
    experiment_id: str
    round_index: int
    env_steps: int
    checkpoint: str  # the checkpoint's file name, e.g. policy-000010.pt
    metrics: dict[str, float]

    @property
    def tags(self) -> dict[str, str]:
        return {"gear.run_id": self.run_id, "gear.round": str(self.round_index),
                "gear.env_steps": str(self.env_steps), "gear.checkpoint": self.checkpoint}


def find_logged_model(client: MlflowClient, info: PolicyModelInfo):
    """The policy model an earlier attempt logged for this run and round, or None."""
    found = client.search_logged_models(
        [info.experiment_id],
        filter_string=f"tags.`gear.run_id` = '{info.run_id}' AND tags.`gear.round` = '{info.round_index}'",
        max_results=5)
    return found[0] if len(found) else None


def log_policy_model(client: MlflowClient, info: PolicyModelInfo, checkpoint_bytes: bytes, state_dim: int,
                     temperature: float, pip_requirements: list[str]) -> str:
    """Logs the policy as an MLflow Model linked to the run (once per run and round);
    returns its model id."""
    model = find_logged_model(client, info)
    if model is not None and str(model.status) == "READY":
        return model.model_id
    if model is None:  # the evaluation's numbers go in as the model's params (as metrics they would
        # be a second value of the run's metric at the same step)
        params = {k: f"{v:.6g}" for k, v in sorted(info.metrics.items()) if k.startswith("eval_") and v == v}
        model = client.create_logged_model(info.experiment_id, name="policy", source_run_id=info.mlflow_run_id,
                                           tags=info.tags, params=params, model_type="gear-policy")
    with tempfile.TemporaryDirectory() as tmp:
        ck_path = Path(tmp) / "policy.pt"
        ck_path.write_bytes(checkpoint_bytes)
        out = Path(tmp) / "model"
        example = pd.DataFrame(np.zeros((1, 2 * state_dim)), columns=policy_signature(state_dim, temperature)
                               .inputs.input_names())
        mlflow.pyfunc.save_model(str(out), python_model=str(MODEL_CODE), artifacts={CHECKPOINT_ARTIFACT: str(ck_path)},
                                 signature=policy_signature(state_dim, temperature), input_example=example,
                                 pip_requirements=pip_requirements)
        client.log_model_artifacts(model.model_id, str(out))
    client.finalize_logged_model(model.model_id, "READY")
    return model.model_id


def _ensure_registered_model(client: MlflowClient, name: str) -> None:
    try:
        client.get_registered_model(name)
    except MlflowException:
        try:
            client.create_registered_model(name, description="GEAR policies: one version per run's deployable "
                                           "checkpoint; alias 'best' = best lower 95% bound of success from rho_0")
        except MlflowException as exc:
            if exc.error_code != "RESOURCE_ALREADY_EXISTS":
                raise


def _version_low(version) -> float:
    return float(version.tags.get("gear.eval_success_low", "-1"))


def register_deployable(client: MlflowClient, name: str, info: PolicyModelInfo, model_id: str) -> str:
    """Registers ``model_id`` as a version of ``name`` (once per run and round), points
    the run's alias at it and moves ``best`` to it when its lower bound is at least the
    current best's. Returns the version."""
    _ensure_registered_model(client, name)
    found = client.search_model_versions(f"name = '{name}' AND tags.`gear.run_id` = '{info.run_id}' "
                                         f"AND tags.`gear.round` = '{info.round_index}'")
    low = float(info.metrics.get("eval_success_low", 0.0))
    if found:
        version = found[0]
    else:
        # the model's artifact location, not models:/<id>: MLflow resolves that through the
        # process's global tracking URI, not the client's
        source = client.get_logged_model(model_id).artifact_location
        version = client.create_model_version(name, source=source, run_id=info.mlflow_run_id,
                                              model_id=model_id,
                                              tags=info.tags | {"gear.eval_success_low": f"{low:.6f}"},
                                              description=f"{info.checkpoint} of run {info.run_id} at "
                                                          f"{info.env_steps} env steps")
    client.set_registered_model_alias(name, run_alias(info.run_id), version.version)
    try:
        best = client.get_model_version_by_alias(name, "best")
    except MlflowException:
        best = None
    if best is None or low >= _version_low(best):
        client.set_registered_model_alias(name, "best", version.version)
    return str(version.version)
