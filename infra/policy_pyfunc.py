"""The policy's MLflow pyfunc model, saved as code (``infra.mlflow_models`` copies this
file into every logged policy model; MLflow runs it when the model is loaded).

Input: a DataFrame with columns ``state_0..state_{d-1}`` and ``goal_0..goal_{d-1}``;
output: a column ``action``; params ``temperature`` (0: the most likely action) and
``seed`` (for sampling at a temperature above 0)."""

from pathlib import Path

import mlflow.pyfunc
import numpy as np
import pandas as pd
from mlflow.models import set_model


def split_states_goals(frame: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """(states, goals) from a DataFrame with ``state_k`` and ``goal_k`` columns."""
    state_cols = sorted((c for c in frame.columns if str(c).startswith("state_")), key=lambda c: int(c.split("_")[1]))
    goal_cols = [f"goal_{c.split('_')[1]}" for c in state_cols]
    missing = [c for c in goal_cols if c not in frame.columns]
    if not state_cols or missing:
        raise ValueError(f"the policy takes columns state_0..state_k and goal_0..goal_k; got {list(frame.columns)}")
    return frame[state_cols].to_numpy(np.float64), frame[goal_cols].to_numpy(np.float64)


class GearPolicyModel(mlflow.pyfunc.PythonModel):
    """Rebuilds the policy from the model's checkpoint artifact and acts."""

    def load_context(self, context) -> None:
        from infra.checkpoints import policy_from_bytes

        self.policy, _ = policy_from_bytes(Path(context.artifacts["checkpoint"]).read_bytes())

    def predict(self, context, model_input: pd.DataFrame, params: dict | None = None) -> pd.DataFrame:
        params = params or {}
        states, goals = split_states_goals(model_input)
        rng = np.random.default_rng(int(params.get("seed", 0)))
        actions = self.policy.act(states, goals, rng, temperature=float(params.get("temperature", 0.0)))
        return pd.DataFrame({"action": np.asarray(actions, dtype=np.int64)})


set_model(GearPolicyModel())
