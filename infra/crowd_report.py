"""Annotator and cost report of a run's MTurk labels (``gear labels report``, and the
MLflow artifacts ``labels/report.md`` + ``labels/workers.csv``).

Read from the run's store alone (no MTurk call): the verdicts under ``mturk/reviews/``,
the HIT records under ``mturk/hits/``, the stored labels and the round records. Per
worker: assignments accepted / rejected / approved-and-discarded, agreement with the
control questions (every reviewed assignment), agreement with the majority (each stored
label against the majority of the other workers' left/right answers to the same pair;
stored labels are those of accepted assignments, so a rejected worker has none), the
labels they gave and what their approved work cost. Costs, per worker and in total, are
``MTurkRequester.costs``'s (MTurk's price list; per worker, over that worker's verdicts):
committed and spent, cost
per accepted label and per success point (dollars per percentage point of the success
rate from rho_0 at the run's latest evaluation).
"""

from __future__ import annotations

import copy
import io
import math
from dataclasses import dataclass, field
from decimal import Decimal
from typing import Callable

import pandas as pd

from infra.shards import RunStore

WORKER_COLUMNS = ["worker_id", "assignments", "accepted", "rejected", "approved_discarded", "control_correct",
                  "control_total", "control_agreement", "majority_compared", "majority_agreement", "labels",
                  "reward_usd", "cost_usd"]
APPROVED = ("accept", "approve_discard")
REJECTED = ("reject", "duplicate")


@dataclass(frozen=True)
class CrowdReport:
    """workers: one row a worker (WORKER_COLUMNS); totals: run-level numbers (see
    ``crowd_report``)."""

    run_id: str
    workers: pd.DataFrame
    totals: dict = field(default_factory=dict)

    def workers_csv(self) -> bytes:
        buf = io.StringIO()
        self.workers.to_csv(buf, index=False, float_format="%.4f")
        return buf.getvalue().encode()

    def markdown(self) -> str:
        t = self.totals
        money = lambda v: "n/a" if v is None else f"${v:,.3f}" if 0 < v < 1 else f"${v:,.2f}"  # noqa: E731
        rate = lambda v: "n/a" if v is None or v != v else f"{v:.0%}"  # noqa: E731
        success = (f"{t['success_rate']:.2f} at {t['success_env_steps']:,} env steps" if t["success_rate"] is not None
                   else "not evaluated yet")
        lines = [
            f"# Crowd labels of run {self.run_id}", "",
            f"- HITs created: {t['hits']}, assignments reviewed: {t['assignments']} "
            f"({t['accepted']} accepted, {t['rejected']} rejected, {t['approved_discarded']} approved and discarded)",
            f"- Workers: {t['workers']}; accepted labels stored: {t['labels']}",
            f"- Committed: {money(t['committed_usd'])}; spent: {money(t['spent_usd'])} (rewards + MTurk's fees)",
            f"- Cost per accepted label: {money(t['usd_per_label'])}",
            f"- Success from rho_0: {success}; cost per success point (1 percentage point): "
            f"{money(t['usd_per_success_point'])}", "",
            "| worker | assignments | accepted | rejected | approved, discarded | controls right | "
            "majority agreement | labels | cost |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for w in self.workers.to_dict("records"):
            controls = f"{w['control_correct']}/{w['control_total']} ({rate(w['control_agreement'])})"
            majority = (f"{rate(w['majority_agreement'])} of {w['majority_compared']}" if w["majority_compared"]
                        else "n/a")
            lines.append(f"| {w['worker_id']} | {w['assignments']} | {w['accepted']} | {w['rejected']} | "
                         f"{w['approved_discarded']} | {controls} | {majority} | {w['labels']} | "
                         f"{money(w['cost_usd'])} |")
        lines.append("")
        return "\n".join(lines)


def majority_agreement(labels: pd.DataFrame) -> pd.DataFrame:
    """Per annotator: ``majority_compared`` (their left/right labels on pairs where other
    annotators gave a left/right answer with a strict majority) and ``majority_agreed``
    (how many of those matched that majority of the others)."""
    decided = labels[labels["answer"].isin(["i", "j"])][["pair_id", "annotator", "answer"]]
    if decided.empty:
        return pd.DataFrame(columns=["annotator", "majority_compared", "majority_agreed"])
    counts = decided.groupby(["pair_id", "answer"]).size().unstack(fill_value=0).reindex(columns=["i", "j"],
                                                                                         fill_value=0)
    rows = decided.join(counts, on="pair_id")
    others_i = rows["i"] - (rows["answer"] == "i")
    others_j = rows["j"] - (rows["answer"] == "j")
    compared = others_i != others_j
    majority = others_i.gt(others_j).map({True: "i", False: "j"})
    rows = rows.assign(compared=compared, agreed=compared & (majority == rows["answer"]))
    out = rows.groupby("annotator").agg(majority_compared=("compared", "sum"), majority_agreed=("agreed", "sum"))
    return out.reset_index()


def worker_table(reviews: pd.DataFrame, labels: pd.DataFrame,
                 spent_usd: Callable[[pd.DataFrame], float]) -> pd.DataFrame:
    """The per-worker table (WORKER_COLUMNS) from verdicts and stored MTurk labels;
    ``spent_usd(reviews of one worker)`` prices that worker's approved assignments."""
    if reviews.empty:
        return pd.DataFrame(columns=WORKER_COLUMNS)
    r = reviews[reviews["decision"] != "skipped"].copy()
    cost = {w: float(spent_usd(rows)) for w, rows in r.groupby("worker_id")}
    r["paid_reward"] = [Decimal(str(w)) if d in APPROVED else Decimal(0) for w, d in zip(r["reward"], r["decision"])]
    g = r.groupby("worker_id")
    out = pd.DataFrame({
        "assignments": g.size(),
        "accepted": g["decision"].agg(lambda d: int((d == "accept").sum())),
        "rejected": g["decision"].agg(lambda d: int(d.isin(REJECTED).sum())),
        "approved_discarded": g["decision"].agg(lambda d: int((d == "approve_discard").sum())),
        "control_correct": g["control_correct"].sum().astype(int),
        "control_total": g["control_total"].sum().astype(int),
        "reward_usd": g["paid_reward"].agg(lambda v: float(sum(v, Decimal(0)))),
    })
    out["cost_usd"] = pd.Series(cost).reindex(out.index)
    out["control_agreement"] = out["control_correct"] / out["control_total"].where(out["control_total"] > 0)
    mturk = labels[labels["source"] == "mturk"] if len(labels) else labels
    given = mturk.groupby("annotator").size() if len(mturk) else pd.Series(dtype=int)
    out["labels"] = given.reindex(out.index).fillna(0).astype(int)
    agree = majority_agreement(mturk).set_index("annotator") if len(mturk) else pd.DataFrame()
    compared = agree["majority_compared"] if len(agree) else pd.Series(dtype=int)
    agreed = agree["majority_agreed"] if len(agree) else pd.Series(dtype=int)
    out["majority_compared"] = compared.reindex(out.index).fillna(0).astype(int)
    out["majority_agreement"] = agreed.reindex(out.index).fillna(0) / out["majority_compared"].where(
        out["majority_compared"] > 0)
    return out.reset_index().rename(columns={"index": "worker_id"})[WORKER_COLUMNS].sort_values(
        ["accepted", "worker_id"], ascending=[False, True], ignore_index=True)


def latest_success(run: RunStore) -> tuple[float | None, int | None]:
    """(eval_success_rate, env steps) of the run's latest evaluated round, from its
    round records; (None, None) before the first evaluation."""
    state = run.read_state() or {}
    for r in range(int(state.get("completed_rounds", -1)), -1, -1):
        record = run.read_record(f"round-{r:06d}")  # tasks.records.record_name("round", r)
        if record and "eval_success_rate" in record.get("metrics", {}):
            return float(record["metrics"]["eval_success_rate"]), int(record["step"])
    return None, None


def crowd_report(run: RunStore, requester, success: tuple[float | None, int | None] | None = None) -> CrowdReport:
    """The report of ``run``'s MTurk labels. ``requester``: an ``MTurkRequester`` (only its
    record readers and ``costs`` are used: no MTurk call); ``success``: (success rate,
    env steps) to price against, else the run's latest recorded evaluation."""
    reviews = requester.read_reviews(run)
    labels = run.read_labels()
    hits = {h["hit_id"]: h for h in requester.created_hits(run) if h.get("hit_id")}
    workers = worker_table(reviews, labels, lambda rows: _spent_on(requester, run, rows))
    costs = requester.costs(run)
    spent = float(costs["spent_usd"])
    n_labels = int((labels["source"] == "mturk").sum()) if len(labels) else 0
    rate, steps = success if success is not None else latest_success(run)
    per_point = spent / (100 * rate) if rate is not None and rate > 0 and math.isfinite(rate) else None
    counted = reviews[reviews["decision"] != "skipped"] if len(reviews) else reviews
    totals = {
        "hits": len(hits), "assignments": int(len(counted)),
        "accepted": int(workers["accepted"].sum()), "rejected": int(workers["rejected"].sum()),
        "approved_discarded": int(workers["approved_discarded"].sum()), "workers": int(len(workers)),
        "labels": n_labels, "committed_usd": float(costs["committed_usd"]), "spent_usd": spent,
        "usd_per_label": spent / n_labels if n_labels else None,
        "success_rate": rate, "success_env_steps": steps, "usd_per_success_point": per_point,
    }
    return CrowdReport(run.run_id, workers, totals)


def _spent_on(requester, run: RunStore, reviews: pd.DataFrame) -> float:
    """What ``requester.costs`` says was spent on these assignments alone: the same
    price list as the run's totals (MTurk's fees are reckoned there, not here)."""
    view = copy.copy(requester)
    view.read_reviews = lambda _run: reviews
    return float(view.costs(run)["spent_usd"])


class _NoImages:
    """The image store of a requester that only reads records (a report makes no HIT)."""

    def presigned_url(self, key: str, expires_s: int = 0) -> str:
        raise RuntimeError("a report reads records only; it makes no images")


def records_requester(config=None):
    """An MTurkRequester that reads a run's MTurk records and prices them (no client)."""
    from infra.mturk_client import MTurkConfig, MTurkRequester

    return MTurkRequester(None, None, config or MTurkConfig(), _NoImages())


REPORT_ARTIFACTS = ("labels", "report.md", "workers.csv")


def log_report(client, mlflow_run_id: str, report: CrowdReport) -> None:
    """Log ``labels/report.md`` and ``labels/workers.csv`` to an MLflow run (replaced each time)."""
    from infra.tracking import log_bytes

    folder, md, csv = REPORT_ARTIFACTS
    log_bytes(client, mlflow_run_id, report.markdown().encode(), folder, md)
    log_bytes(client, mlflow_run_id, report.workers_csv(), folder, csv)


def report_to_mlflow(run: RunStore, client, mlflow_run_id: str,
                     success: tuple[float | None, int | None] | None = None) -> bool:
    """Build the run's report and log it (``log_report``); a failure is logged as a
    warning and returns False: a report never stops a round or a harvest."""
    import logging

    from infra.mturk_client import mturk_config_from_environment

    try:
        log_report(client, mlflow_run_id, crowd_report(run, records_requester(mturk_config_from_environment()),
                                                       success))
        return True
    except Exception as exc:  # the report is a by-product; the run goes on
        logging.getLogger(__name__).warning("crowd report of run %s not logged: %s: %s", run.run_id,
                                            type(exc).__name__, exc)
        return False
