"""Where comparison answers come from: one interface, several sources.

A source is handed batches of comparison pairs (``request``) and later asked to bring
in whatever answers have arrived (``harvest``). Neither call ever waits for a person:
``request`` queues and returns, ``harvest`` takes what is there. Answers end up as label
shards in the run's store (see ``infra.shards``), deduplicated by label id, so harvesting
twice, or after a crash half way, never counts an answer twice. Either call may raise
(a crowd platform's outage, throttling, a refused value): ``request`` raises
``RequestRefused`` when asking again would not help (a budget cap), anything else for
trouble that may pass; the label tasks catch both, record them and let the run go on.

The pairs frame handed to ``request`` has the columns ``pair_id`` (unique within the
run), ``s_i``, ``s_j``, ``goal`` (lists of floats, one state each) and ``request_id``.

Sources: ``oracle`` (here: the env's own distance, optionally noisy: the paper's
synthetic human), ``web`` (infra.label_web: a local labelling page) and ``mturk``
(infra.mturk_client: HIT batches through boto3).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np
import pandas as pd

from infra.shards import RunStore


class RequestRefused(Exception):
    """A source refuses a batch for a reason that asking again will not change (MTurk:
    the budget cap). Nothing was asked; the caller records the refusal and goes on."""


@dataclass
class HarvestReport:
    """What one harvest brought in."""

    source: str
    new_labels: int = 0
    annotators: set[str] = field(default_factory=set)
    accepted_assignments: int = 0
    rejected_assignments: int = 0
    spent_usd: float = 0.0
    notes: list[str] = field(default_factory=list)


class LabelSource(Protocol):
    name: str

    def request(self, run: RunStore, request_id: str, pairs: pd.DataFrame) -> None: ...

    def harvest(self, run: RunStore) -> HarvestReport: ...


@dataclass(frozen=True)
class OracleConfig:
    """The synthetic human.

    noise: probability that an answer is flipped (a careless human).
    unknown_margin: when the two distances differ by less than this, answer "unknown".
    """

    noise: float = 0.0
    unknown_margin: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.noise <= 0.5:
            raise ValueError(f"oracle noise must be in [0, 0.5], got {self.noise}")
        if self.unknown_margin < 0:
            raise ValueError(f"oracle unknown_margin must be >= 0, got {self.unknown_margin}")


def oracle_answers(dist_i: np.ndarray, dist_j: np.ndarray, config: OracleConfig,
                   rng: np.random.Generator) -> np.ndarray:
    """Answers in {"i", "j", "unknown"} from two arrays of oracle distances."""
    closer_i = dist_i < dist_j
    flip = rng.random(len(dist_i)) < config.noise
    closer_i = np.where(flip, ~closer_i, closer_i)
    answers = np.where(closer_i, "i", "j").astype(object)
    answers[np.abs(dist_i - dist_j) < config.unknown_margin] = "unknown"
    return answers


class OracleLabelSource:
    """Answers at once with the env's oracle distance; harvest has nothing left to do."""

    name = "oracle"

    def __init__(self, distance: Callable[[np.ndarray, np.ndarray], np.ndarray], config: OracleConfig,
                 rng: np.random.Generator) -> None:
        self.distance = distance
        self.config = config
        self.rng = rng

    def request(self, run: RunStore, request_id: str, pairs: pd.DataFrame) -> None:
        if pairs.empty:
            return
        s_i = np.stack(pairs["s_i"].map(np.asarray).to_list())
        s_j = np.stack(pairs["s_j"].map(np.asarray).to_list())
        goal = np.stack(pairs["goal"].map(np.asarray).to_list())
        answers = oracle_answers(self.distance(s_i, goal), self.distance(s_j, goal), self.config, self.rng)
        now = pd.Timestamp(time.time(), unit="s", tz="UTC")
        labels = pd.DataFrame({
            "label_id": [f"oracle:{p}" for p in pairs["pair_id"]],
            "run_id": run.run_id,
            "request_id": request_id,
            "pair_id": pairs["pair_id"].to_numpy(),
            "s_i": pairs["s_i"].to_list(),
            "s_j": pairs["s_j"].to_list(),
            "goal": pairs["goal"].to_list(),
            "answer": answers,
            "source": "oracle",
            "annotator": "oracle",
            "hit_id": "",
            "assignment_id": "",
            "created_at": now,
        })
        run.write_labels(f"oracle-{request_id}", labels)

    def harvest(self, run: RunStore) -> HarvestReport:
        return HarvestReport(source=self.name)
