"""Comparison labels from Amazon Mechanical Turk: launch HIT batches, harvest, pay, account.

``MTurkRequester`` drives the boto3 ``mturk`` client (sandbox by default, production
only with ``production=True`` and a budget cap):

* ``launch_batch(run, request_id, pairs, rng)`` cuts the pairs into HITs of 8 targets
  plus 4 control questions (clear-cut pairs by the env's oracle, half of them with the
  closer state on the left), shuffles the questions and the sides, stores one composed
  image a question (goal | left | right) on S3 and references it by presigned URL,
  checks the budget, then creates the HITs. A HIT's Question always fits MTurk's
  65,535 bytes: the batch is planned with as many targets a HIT as fit beside the
  controls, measured on a presigned URL of the store (a session token of temporary
  credentials rides in every URL), and the Question is checked again before CreateHIT.
  What each HIT holds (question ids, states, control answers) is written to the run's
  store *before* the HIT is created; a HIT's id is recorded once created, and creation
  uses ``UniqueRequestToken``, so launching the same request again creates nothing twice.
* ``harvest(run)`` lists every assignment of every open HIT (all pages), parses the
  answers (never raising on hostile input), applies the paper's filter, writes the
  accepted answers as labels (``label_id = "<assignment id>:<question id>"``) *before*
  approving or rejecting, and records every verdict with its reason. Harvesting twice,
  or again after a crash half way, stores each answer exactly once and tolerates
  assignments that are already approved or rejected.

Layout under ``runs/<run_id>/mturk/``::

    batches/<request_id>.json   the HITs a request was cut into (questions, controls)
    hits/<hit_key>.json         the MTurk HIT id of each created HIT
    reviews/<uuid>.json         verdicts of one harvest: worker, decision, feedback, counts, problems
    done/<hit id>               a HIT fully reviewed and closed
    workers.parquet             per-worker statistics, rewritten by each harvest

Costs are derived from those records by MTurk's price list (``infra.mturk_prices``: 20%
commission, 40% on HITs of 10 or more assignments, at least $0.01 an assignment, 5% more
with Masters): committed = the full cost of every created HIT, spent = the cost of every
approved assignment. The budget cap is checked against the committed cost before the
batch and again before each CreateHIT.
Credentials never enter this module's objects: boto3 finds them (environment, profile,
instance role); the config holds only a profile name.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import uuid
from dataclasses import asdict, dataclass, field
from decimal import Decimal

import numpy as np
import pandas as pd

from infra.label_images import comparison_key, panel_gap, store_comparison_images
from infra.label_sources import HarvestReport, RequestRefused
from infra.mturk_protocol import (QUESTION_XML_LIMIT, SUBMIT_URLS, ParsedAnswers, QuestionView, Review, ReviewRules,
                                  build_question_html, clean_text, parse_answers, question_xml_bytes,
                                  review_assignment, unreadable_feedback, wrap_html_question)
from infra.mturk_prices import fee_per_assignment, fee_rule_text, fee_terms, hit_cost, parse_budget, parse_reward
from infra.shards import RunStore

log = logging.getLogger(__name__)

SANDBOX_ENDPOINT = "https://mturk-requester-sandbox.us-east-1.amazonaws.com"
PRODUCTION_ENDPOINT = "https://mturk-requester.us-east-1.amazonaws.com"
MASTERS_QUALIFICATION = {"production": "2F1QJWKUDD8XADTFD2Q0G6UTO95ALH", "sandbox": "2ARFPLSP75KLA8M8DH1HTEQVJT3SY6"}
PAGE_SIZE = 100  # MaxResults of a listing call: MTurk's largest page
# MTurk's WorkerId (its API model's CustomerId): "A" then uppercase letters and digits, 64 at most
WORKER_ID = re.compile(r"A[A-Z0-9]{1,63}")
ASSIGNMENT_ID = re.compile(r"[A-Z0-9]{1,64}")


class BudgetExceeded(RequestRefused, ValueError):
    """A batch would take the run past its budget cap or the account's balance."""


@dataclass(frozen=True)
class MTurkConfig:
    """How HITs are built, paid and reviewed.

    production: post to the real marketplace (paid); False posts to the sandbox.
    budget_usd: cap on money committed by this run (rewards + MTurk's fees), a finite
        number of dollars above 0; required in production. None: no cap (sandbox only).
    endpoint_url: override of the requester endpoint (a local server in tests).
    region: AWS region of the requester API (MTurk lives in us-east-1).
    aws_profile: boto3 profile to take credentials from (None: the default chain).
    reward: dollars per assignment in whole cents; normalised to two decimals ("0.5" ->
        "0.50"), as MTurk's Reward takes it.
    questions_per_hit / controls_per_hit: 12 and 4 as in the paper (8 targets a HIT).
    assignments_per_hit: workers that answer each HIT.
    lifetime_s / assignment_duration_s / auto_approval_delay_s: MTurk's timers (seconds).
    use_masters: require the Masters qualification (the paper did).
    qualification_requirements: extra MTurk QualificationRequirement dicts.
    title / description / keywords: what workers see in the HIT list; ``{n}`` in the
        title becomes the HIT's number of questions.
    rules: the acceptance filter (paper: complete, <= 1 wrong, <= 1 don't know on controls).
    on_fail: "reject" an assignment that fails the quality check, or "approve" it and
        discard its answers.
    on_unreadable: what an answer that cannot be read gets (malformed, empty, a DTD,
        oversized): "approve" it and discard it (the default: the fault may be ours or
        MTurk's, not the worker's) or "reject" it.
    block_after_rejections: block a worker (CreateWorkerBlock) after this many rejected
        assignments; 0 never blocks.
    control_margin / control_ratio: a control pair is clear-cut when the oracle distances
        differ by at least the margin and the nearer is at most ratio x the farther.
    image_size: pixels of each rendered image; url_expiry_s: presigned URL lifetime (at
        least lifetime_s + assignment_duration_s, at most 7 days, S3's limit).
    delete_done_hits: DeleteHIT once every assignment of a HIT has been reviewed.
    """

    production: bool = False
    budget_usd: float | None = None
    endpoint_url: str | None = None
    region: str = "us-east-1"
    aws_profile: str | None = None
    reward: str = "0.50"
    questions_per_hit: int = 12
    controls_per_hit: int = 4
    assignments_per_hit: int = 1
    lifetime_s: int = 3 * 24 * 3600
    assignment_duration_s: int = 20 * 60
    auto_approval_delay_s: int = 3 * 24 * 3600
    use_masters: bool = True
    qualification_requirements: tuple = ()
    title: str = "Which robot position is closer to the goal? ({n} quick image comparisons)"
    description: str = "Look at a goal and two robot positions in a maze; pick the one that would reach the goal sooner."
    keywords: str = "image, comparison, robot, quick"
    rules: ReviewRules = field(default_factory=ReviewRules)
    on_fail: str = "reject"
    on_unreadable: str = "approve"
    block_after_rejections: int = 0
    control_margin: float = 0.3
    control_ratio: float = 0.5
    image_size: int = 128
    url_expiry_s: int = 7 * 24 * 3600
    delete_done_hits: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "reward", parse_reward(self.reward))
        if self.production and self.budget_usd is None:
            raise ValueError("production=True needs a positive budget_usd cap, got None")
        if self.budget_usd is not None:
            object.__setattr__(self, "budget_usd", float(parse_budget(self.budget_usd)))
        if not 1 <= self.controls_per_hit < self.questions_per_hit <= 100:
            raise ValueError(f"need 1 <= controls_per_hit ({self.controls_per_hit}) < questions_per_hit "
                             f"({self.questions_per_hit}) <= 100")
        if not 1 <= self.assignments_per_hit <= 1000:
            raise ValueError(f"assignments_per_hit must be in [1, 1000], got {self.assignments_per_hit}")
        for name in ("lifetime_s", "assignment_duration_s"):
            if not 30 <= getattr(self, name) <= 31536000:
                raise ValueError(f"{name} must be between 30 and 31536000 seconds, got {getattr(self, name)}")
        if not 0 <= self.auto_approval_delay_s <= 2592000:
            raise ValueError(f"auto_approval_delay_s must be in [0, 2592000], got {self.auto_approval_delay_s}")
        if not self.lifetime_s + self.assignment_duration_s <= self.url_expiry_s <= 7 * 24 * 3600:
            raise ValueError(f"url_expiry_s {self.url_expiry_s} is not accepted: images must stay reachable at least "
                             f"lifetime_s + assignment_duration_s ({self.lifetime_s + self.assignment_duration_s} s) "
                             "and presigned URLs last at most 604800 s (7 days)")
        for name in ("on_fail", "on_unreadable"):
            if getattr(self, name) not in ("reject", "approve"):
                raise ValueError(f"{name} {getattr(self, name)!r} is not accepted; accepted: 'approve', 'reject'")
        if self.block_after_rejections < 0:
            raise ValueError(f"block_after_rejections must be >= 0, got {self.block_after_rejections}")
        if self.control_margin <= 0 or not 0 < self.control_ratio < 1:
            raise ValueError(f"control_margin must be > 0 and control_ratio in (0, 1), got "
                             f"{self.control_margin}, {self.control_ratio}")
        for q in self.qualification_requirements:
            if not isinstance(q, dict) or "QualificationTypeId" not in q or "Comparator" not in q:
                raise ValueError(f"qualification requirement {q!r} needs QualificationTypeId and Comparator")

    @property
    def marketplace(self) -> str:
        return "production" if self.production else "sandbox"

    @property
    def endpoint(self) -> str:
        return self.endpoint_url or (PRODUCTION_ENDPOINT if self.production else SANDBOX_ENDPOINT)

    @property
    def targets_per_hit(self) -> int:
        return self.questions_per_hit - self.controls_per_hit

    @property
    def cost_per_hit(self) -> Decimal:
        """What creating one HIT commits, by MTurk's price list (``infra.mturk_prices``)."""
        return hit_cost(self.reward, self.assignments_per_hit, self.use_masters)

    @property
    def fee_per_assignment(self) -> Decimal:
        return fee_per_assignment(self.reward, self.assignments_per_hit, self.use_masters)

    def qualifications(self) -> list[dict]:
        quals = [dict(q) for q in self.qualification_requirements]
        if self.use_masters:
            quals.append({"QualificationTypeId": MASTERS_QUALIFICATION[self.marketplace], "Comparator": "Exists",
                          "ActionsGuarded": "Accept"})
        return quals

    def to_params(self) -> dict:
        """Flat values for MLflow params (no credentials: the config holds none)."""
        out = {f"mturk.{k}": v for k, v in asdict(self).items() if k not in ("rules", "qualification_requirements")}
        out.update({f"mturk.rules.{k}": v for k, v in asdict(self.rules).items()})
        return out


def make_boto_client(config: MTurkConfig):
    """A boto3 mturk client for the configured endpoint; credentials from boto3's chain."""
    import boto3

    session = boto3.session.Session(profile_name=config.aws_profile) if config.aws_profile else boto3.session.Session()
    return session.client("mturk", region_name=config.region, endpoint_url=config.endpoint)


def make_control_pairs(env, pool: np.ndarray, n: int, margin: float, ratio: float,
                       rng: np.random.Generator) -> list[dict]:
    """``n`` clear-cut comparisons by the oracle; half put the nearer state on the left."""
    spec = env.spec_
    uniform = rng.uniform(spec.low, spec.high, size=(max(64, 8 * n), spec.state_dim))
    states = np.concatenate([pool, uniform]) if len(pool) else uniform
    chosen: list[tuple] = []
    for _ in range(20):
        m = 64 * n
        a, b, g = (states[rng.integers(0, len(states), m)] for _ in range(3))
        da, db = env.oracle_distance(a, g), env.oracle_distance(b, g)
        near, far = np.minimum(da, db), np.maximum(da, db)
        clear = np.flatnonzero((far - near >= margin) & (near <= ratio * far))
        for k in clear[: n - len(chosen)]:
            nearer, farther = (a[k], b[k]) if da[k] < db[k] else (b[k], a[k])
            chosen.append((nearer, farther, g[k]))
        if len(chosen) == n:
            break
    if len(chosen) < n:
        raise RuntimeError(f"found only {len(chosen)} of {n} clear-cut control pairs; lower control_margin "
                           f"({margin}) or raise control_ratio ({ratio})")
    out = []
    for k, (nearer, farther, goal) in enumerate(chosen):
        left_nearer = k < (n + 1) // 2
        left, right = (nearer, farther) if left_nearer else (farther, nearer)
        out.append({"kind": "control", "left_state": left.tolist(), "right_state": right.tolist(),
                    "goal": goal.tolist(), "expected": "left" if left_nearer else "right"})
    return out


class MTurkRequester:
    """Launches and harvests HIT batches for runs; see the module docstring."""

    def __init__(self, client, env, config: MTurkConfig, image_store) -> None:
        if not hasattr(image_store, "presigned_url"):
            raise ValueError("MTurk images must be hosted where workers can fetch them: pass an S3BlobStore "
                             f"(it makes presigned URLs), got {type(image_store).__name__}")
        self.client = client
        self.env = env
        self.config = config
        self.image_store = image_store

    # ---- storage helpers ----
    @staticmethod
    def _key(run: RunStore, *parts: str) -> str:
        return "/".join((run.base, "mturk") + parts)

    @staticmethod
    def _read_json_dir(run: RunStore, sub: str) -> list[dict]:
        return [json.loads(run.store.get_bytes(k)) for k in run.store.list(MTurkRequester._key(run, sub) + "/")
                if k.endswith(".json")]

    @staticmethod
    def created_hits(run: RunStore) -> list[dict]:
        """The HIT records of a run (readable without a client)."""
        return MTurkRequester._read_json_dir(run, "hits")

    def read_reviews(self, run: RunStore) -> pd.DataFrame:
        rows = [{k: _encodable(v) for k, v in r.items()}  # text that cannot be UTF-8 (older records) made safe
                for chunk in self._read_json_dir(run, "reviews") for r in chunk["reviews"]]
        return pd.DataFrame(rows).drop_duplicates("assignment_id", keep="first") if rows else pd.DataFrame(
            columns=["assignment_id", "hit_id", "worker_id", "decision", "feedback"])

    def _masters(self, record: dict) -> bool:
        # a HIT record from before "masters" was recorded: the config's choice
        return bool(record.get("masters", self.config.use_masters))

    def committed(self, run: RunStore) -> Decimal:
        """Dollars committed by the run's created HITs (rewards + MTurk's fees)."""
        return sum((hit_cost(h["reward"], h["max_assignments"], self._masters(h)) for h in self.created_hits(run)),
                   Decimal(0))

    def costs(self, run: RunStore) -> dict:
        """Committed (created HITs) and spent (approved assignments), in dollars, both by
        MTurk's price list (``infra.mturk_prices``)."""
        hits = {h["hit_id"]: h for h in self.created_hits(run)}
        reviews = self.read_reviews(run)
        approved = reviews[reviews["decision"].isin(["accept", "approve_discard"])] if len(reviews) else reviews
        spent = Decimal(0)
        for r in approved.to_dict("records"):
            h = hits.get(r["hit_id"], {"max_assignments": self.config.assignments_per_hit})
            spent += Decimal(r["reward"]) + fee_per_assignment(r["reward"], h["max_assignments"], self._masters(h))
        return {"committed_usd": float(self.committed(run)), "spent_usd": float(spent)}

    # ---- launch ----
    def launch_batch(self, run: RunStore, request_id: str, pairs: pd.DataFrame, rng: np.random.Generator) -> list[str]:
        """Create the HITs for ``pairs`` (idempotent per request id); returns their HIT ids."""
        batch_key = self._key(run, "batches", f"{request_id}.json")
        if run.store.exists(batch_key):
            batch = json.loads(run.store.get_bytes(batch_key))
        else:
            batch = self._plan_batch(run, request_id, pairs, rng)
        existing = {h["hit_key"]: h for h in self.created_hits(run)}
        missing = [h for h in batch["hits"] if h["hit_key"] not in existing]
        self._check_budget(run, len(missing), balance=True)  # the whole batch, before any HIT is created
        if not run.store.exists(batch_key):
            run.store.put_bytes(batch_key, json.dumps(batch).encode())
        for hit in missing:
            self._check_budget(run, 1)  # and again before each CreateHIT (another launch may have committed)
            existing[hit["hit_key"]] = self._create_hit(run, hit)
        return [existing[h["hit_key"]]["hit_id"] for h in batch["hits"]]

    def _check_budget(self, run: RunStore, n_hits: int, balance: bool = False) -> None:
        """Raise BudgetExceeded when ``n_hits`` more HITs would take the committed cost
        past the budget cap (or, with ``balance``, past the account's balance)."""
        if n_hits == 0:
            return
        cfg = self.config
        need = cfg.cost_per_hit * n_hits
        what = (f"{n_hits} HIT{'s' * (n_hits > 1)} of {cfg.assignments_per_hit} assignment"
                f"{'s' * (cfg.assignments_per_hit > 1)} cost{'s' * (n_hits == 1)} ${need:.2f} (${cfg.reward} reward + "
                f"${cfg.fee_per_assignment:.2f} MTurk fee an assignment: "
                f"{fee_terms(cfg.assignments_per_hit, cfg.use_masters)})")
        if cfg.budget_usd is not None:
            committed = self.committed(run)
            cap = Decimal(str(cfg.budget_usd))
            if committed + need > cap:
                raise BudgetExceeded(f"{what}; with ${committed:.2f} committed already that passes the budget cap "
                                     f"of ${cap:.2f} (GEAR_MTURK_BUDGET_USD)")
        if balance:
            held = Decimal(self.client.get_account_balance()["AvailableBalance"])
            if held < need:
                raise BudgetExceeded(f"{what} but the MTurk account ({cfg.marketplace}) holds ${held:.2f}")

    # ---- the HIT's size ----
    def _page_options(self) -> dict:
        return {"submit_url": SUBMIT_URLS[self.config.marketplace], "panel_px": self.config.image_size,
                "gap_px": panel_gap(self.config.image_size),
                "legend": getattr(self.env, "label_legend", None) or (("Robot", "the robot"), ("Goal", "the goal"))}

    def questions_that_fit(self, run: RunStore) -> int:
        """How many questions a HIT can hold with this store's image URLs: the configured
        ``questions_per_hit``, or fewer when each presigned URL is long (temporary
        credentials put their session token in every URL). Measured on a URL of the real
        length (same store, same key length, same expiry), with 2% of the limit to spare.
        Raises ValueError when not even one target beside the controls fits."""
        cfg = self.config
        probe = self.image_store.presigned_url(comparison_key(run.run_id, [0.0], [0.0], [0.0], cfg.image_size),
                                               expires_s=cfg.url_expiry_s)
        room = int(QUESTION_XML_LIMIT * 0.98)
        size = lambda n: question_xml_bytes(n, probe, cfg.title, **self._page_options())  # noqa: E731
        n = cfg.questions_per_hit
        while n > cfg.controls_per_hit and size(n) > room:
            n -= 1
        if n <= cfg.controls_per_hit:
            raise ValueError(
                f"a presigned image URL of this store is {len(probe)} characters, so a HIT with "
                f"{cfg.controls_per_hit} control questions and one target would pass MTurk's {QUESTION_XML_LIMIT}-byte "
                "Question limit: use credentials with a shorter session token (or long-term keys) for the image "
                "store, or lower controls_per_hit")
        if n < cfg.questions_per_hit:
            log.warning("presigned image URLs are %d characters long (a session token in each): HITs hold %d "
                        "questions (%d targets) instead of %d, so the Question stays under %d bytes",
                        len(probe), n, n - cfg.controls_per_hit, cfg.questions_per_hit, QUESTION_XML_LIMIT)
        return n

    def _plan_batch(self, run: RunStore, request_id: str, pairs: pd.DataFrame, rng: np.random.Generator) -> dict:
        cfg = self.config
        n_t = self.questions_that_fit(run) - cfg.controls_per_hit
        pool = np.concatenate([np.stack(pairs[c].map(np.asarray).to_list()) for c in ("s_i", "s_j", "goal")]) \
            if len(pairs) else np.zeros((0, self.env.spec_.state_dim))
        hits = []
        for k, start in enumerate(range(0, len(pairs), n_t)):
            chunk = pairs.iloc[start:start + n_t]
            questions = make_control_pairs(self.env, pool, cfg.controls_per_hit, cfg.control_margin,
                                           cfg.control_ratio, rng)
            for row in chunk.itertuples(index=False):
                left = "i" if rng.random() < 0.5 else "j"
                s_i, s_j = list(map(float, row.s_i)), list(map(float, row.s_j))
                questions.append({"kind": "target", "pair_id": str(row.pair_id), "s_i": s_i, "s_j": s_j,
                                  "goal": list(map(float, row.goal)), "left": left,
                                  "left_state": s_i if left == "i" else s_j,
                                  "right_state": s_j if left == "i" else s_i})
            order = rng.permutation(len(questions))
            questions = [dict(questions[o], qid=f"q{n:02d}") for n, o in enumerate(order)]
            hit_key = hashlib.sha1(f"{run.store.url}|{run.run_id}|{request_id}|{k}".encode()).hexdigest()[:32]
            hits.append({"hit_key": hit_key, "request_id": request_id, "index": k, "questions": questions})
        return {"request_id": request_id, "run_id": run.run_id, "hits": hits}

    def _create_hit(self, run: RunStore, hit: dict) -> dict:
        cfg = self.config
        url = lambda key: self.image_store.presigned_url(key, expires_s=cfg.url_expiry_s)  # noqa: E731
        images = store_comparison_images(self.image_store, run.run_id, self.env,
                                         [(q["goal"], q["left_state"], q["right_state"]) for q in hit["questions"]],
                                         cfg.image_size)
        views = [QuestionView(q["qid"], url(key)) for q, key in zip(hit["questions"], images)]
        title = cfg.title.replace("{n}", str(len(views)))
        # checked here, before CreateHIT: a Question over MTurk's limit raises ValueError
        question = wrap_html_question(build_question_html(views, title, **self._page_options()))
        params = dict(MaxAssignments=cfg.assignments_per_hit, AutoApprovalDelayInSeconds=cfg.auto_approval_delay_s,
                      LifetimeInSeconds=cfg.lifetime_s, AssignmentDurationInSeconds=cfg.assignment_duration_s,
                      Reward=cfg.reward, Title=title, Keywords=cfg.keywords, Description=cfg.description,
                      Question=question, RequesterAnnotation=hit["hit_key"], UniqueRequestToken=hit["hit_key"],
                      QualificationRequirements=cfg.qualifications())
        try:
            hit_id = self.client.create_hit(**params)["HIT"]["HITId"]
        except self.client.exceptions.RequestError as exc:
            hit_id = self._find_hit(hit["hit_key"])
            if hit_id is None:
                raise
            log.info("HIT %s existed already (created before a crash); recorded it", hit_id)
        record = {"hit_key": hit["hit_key"], "hit_id": hit_id, "request_id": hit["request_id"],
                  "reward": cfg.reward, "max_assignments": cfg.assignments_per_hit, "masters": cfg.use_masters,
                  "cost_usd": f"{cfg.cost_per_hit:.2f}"}
        run.store.put_bytes(self._key(run, "hits", f"{hit['hit_key']}.json"), json.dumps(record).encode())
        log.info("created HIT %s (%d questions) for request %s", hit_id, len(hit["questions"]), hit["request_id"])
        return record

    def _pages(self, operation: str, **params):
        """Every page of a listing operation, by boto3's paginator (MaxResults = 100,
        MTurk's largest page; NextToken carried from page to page)."""
        return self.client.get_paginator(operation).paginate(**params, PaginationConfig={"PageSize": PAGE_SIZE})

    def _find_hit(self, hit_key: str) -> str | None:
        for page in self._pages("list_hits"):
            for h in page.get("HITs", []):
                if h.get("RequesterAnnotation") == hit_key:
                    return h["HITId"]
        return None

    # ---- harvest ----
    def harvest(self, run: RunStore) -> HarvestReport:
        """Bring in what has arrived; see the module docstring. Never blocks on workers.

        Three phases, so that a crash at any point loses nothing: (1) list and review every
        new assignment of every open HIT; (2) store the accepted answers as one label shard,
        then the verdicts; (3) approve / reject on MTurk. A rerun after a crash in (3)
        finds the verdicts and the labels stored and only repeats the missing calls."""
        report = HarvestReport(source="mturk")
        manifests = {h["hit_key"]: h for b in self._read_json_dir(run, "batches") for h in b["hits"]}
        reviews = self.read_reviews(run)
        known = {r["assignment_id"]: r for r in reviews.to_dict("records")} if len(reviews) else {}
        done = {k.rsplit("/", 1)[1] for k in run.store.list(self._key(run, "done") + "/")}
        open_hits, fresh, labels = [], [], []
        for record in self.created_hits(run):
            if record["hit_id"] in done:
                continue
            manifest = manifests.get(record["hit_key"])
            if manifest is None:
                report.notes.append(f"HIT {record['hit_id']}: no batch manifest found; skipped")
                continue
            listed = self._review_hit(run, record, manifest, known, fresh, labels, report)
            if listed is not None:
                open_hits.append(listed)
        if labels:  # labels first: an approval is never made for an answer not yet stored
            run.write_labels(f"mturk-{uuid.uuid4().hex}", pd.DataFrame(labels))
            report.new_labels = len(labels)
        if fresh:
            run.store.put_bytes(self._key(run, "reviews", f"{uuid.uuid4().hex}.json"),
                                json.dumps({"reviews": fresh}).encode())
        for r in fresh:
            known[r["assignment_id"]] = r
            if r["problems"] or r["reason"]:
                report.notes.append(f"assignment {r['assignment_id']}: {r['reason']} {r['problems']}".strip())
        report.annotators = {r["worker_id"] for r in fresh if r["decision"] == "accept"}
        report.accepted_assignments = sum(r["decision"] == "accept" for r in fresh)
        report.rejected_assignments = sum(r["decision"] in ("reject", "duplicate") for r in fresh)
        for hit, assignments in open_hits:
            self._settle_hit(run, hit, assignments, known, report)
        self._block_repeat_offenders(run, report)
        self.write_worker_stats(run)
        report.spent_usd = self.costs(run)["spent_usd"]
        return report

    def _list_assignments(self, hit_id: str) -> list[dict]:
        out, seen = [], set()
        for page in self._pages("list_assignments_for_hit", HITId=hit_id):
            for a in page.get("Assignments", []):
                if a.get("AssignmentId") not in seen:  # a page boundary may repeat an item
                    seen.add(a.get("AssignmentId"))
                    out.append(a)
        return out

    def _review_hit(self, run: RunStore, record: dict, manifest: dict, known: dict, fresh: list, labels: list,
                    report: HarvestReport):
        """Review the HIT's new assignments into ``fresh`` / ``labels``; returns (HIT, assignments)."""
        from botocore.exceptions import BotoCoreError, ClientError

        hit_id = record["hit_id"]
        try:
            hit = self.client.get_hit(HITId=hit_id)["HIT"]
            assignments = self._list_assignments(hit_id)
        except (ClientError, BotoCoreError) as exc:
            report.notes.append(f"HIT {hit_id}: could not be listed ({clean_text(exc, 200)}); will retry next harvest")
            return None
        questions = manifest["questions"]
        qids = {q["qid"] for q in questions}
        seen_workers = {(r["hit_id"], r["worker_id"]) for r in known.values()}
        usable = []
        for a in assignments:
            if _valid_id(a.get("AssignmentId"), ASSIGNMENT_ID):
                usable.append(a)
            else:  # no id to record it under, approve or reject by: noted, left to MTurk's auto-approval
                report.notes.append(f"HIT {hit_id}: an assignment with the AssignmentId {_shown(a.get('AssignmentId'))} "
                                    "(not uppercase letters and digits, 64 at most) was skipped")
        for a in sorted(usable, key=lambda a: (_sort_time(a.get("SubmitTime")), a["AssignmentId"])):
            aid = a["AssignmentId"]
            if aid in known:
                continue
            if not _valid_id(a.get("WorkerId"), WORKER_ID):
                fresh.append(_skipped_review(a, hit_id, record["reward"], len(questions)))
                known[aid] = fresh[-1]
                continue
            worker = a["WorkerId"]
            parsed = parse_answers(a.get("Answer"), qids)
            review = review_assignment(parsed, questions, self.config.rules)
            decision = self._decide(review, a, (hit_id, worker) in seen_workers, parsed.readable)
            seen_workers.add((hit_id, worker))
            if decision == "accept":
                labels.extend(self._labels(run, manifest, a, parsed))
            feedback = review.feedback
            if decision == "duplicate":
                feedback = ("This HIT was already submitted by you in another assignment; "
                            "only the first submission counts.")
            elif not parsed.readable:
                feedback = unreadable_feedback(parsed.reason or "", paid=decision == "approve_discard")
            fresh.append({
                "assignment_id": aid, "hit_id": hit_id, "worker_id": worker,
                "decision": decision, "feedback": feedback, "reason": parsed.reason or "",
                "problems": list(parsed.problems) + _timing_problems(a, hit),
                "comment": parsed.free_text.get("comment", ""), "answered": review.answered,
                "missing": review.missing, "control_correct": review.control_correct,
                "control_wrong": review.control_wrong, "control_unknown": review.control_unknown,
                "control_total": sum(q["kind"] == "control" for q in questions), "reward": record["reward"],
                "status_seen": a.get("AssignmentStatus", ""),
            })
            known[aid] = fresh[-1]  # a repeat of this id later in the listing is skipped
        return hit, usable

    def _settle_hit(self, run: RunStore, hit: dict, assignments: list[dict], known: dict,
                    report: HarvestReport) -> None:
        from botocore.exceptions import ClientError

        all_settled = True
        for a in assignments:
            r = known[a.get("AssignmentId", "")]
            if a.get("AssignmentStatus") == "Submitted":
                all_settled &= self._act(r)
        if all_settled and hit.get("HITStatus") == "Reviewable":
            if self.config.delete_done_hits:
                try:
                    self.client.delete_hit(HITId=hit["HITId"])
                except ClientError as exc:
                    report.notes.append(f"HIT {hit['HITId']}: DeleteHIT failed ({clean_text(exc, 200)})")
            run.store.put_bytes(self._key(run, "done", hit["HITId"]), b"")

    def _decide(self, review: Review, assignment: dict, duplicate: bool, readable: bool = True) -> str:
        """accept | approve_discard | reject | duplicate. An answer that could not be read
        follows ``on_unreadable`` (default approve and discard); one that was read but
        fails the quality check follows ``on_fail``; MTurk's own approval stands."""
        if duplicate:
            return "duplicate"
        if review.accept:
            return "accept"
        rule = self.config.on_fail if readable else self.config.on_unreadable
        if assignment.get("AssignmentStatus") == "Approved" or rule == "approve":
            return "approve_discard"
        return "reject"

    def _labels(self, run: RunStore, manifest: dict, assignment: dict, parsed: ParsedAnswers) -> list[dict]:
        submitted = assignment.get("SubmitTime")
        created = pd.Timestamp(submitted).tz_convert("UTC") if submitted is not None else pd.Timestamp.now(tz="UTC")
        out = []
        for q in manifest["questions"]:
            if q["kind"] != "target":
                continue
            given = parsed.answers[q["qid"]]
            other = "j" if q["left"] == "i" else "i"
            answer = {"left": q["left"], "right": other, "unknown": "unknown"}[given]
            out.append({"label_id": f"{assignment['AssignmentId']}:{q['qid']}", "run_id": run.run_id,
                        "request_id": manifest["request_id"], "pair_id": q["pair_id"], "s_i": q["s_i"],
                        "s_j": q["s_j"], "goal": q["goal"], "answer": answer, "source": "mturk",
                        "annotator": clean_text(assignment.get("WorkerId", ""), 64), "hit_id": assignment["HITId"],
                        "assignment_id": assignment["AssignmentId"], "created_at": created})
        return out

    def _act(self, review: dict) -> bool:
        """Approve or reject a Submitted assignment; tolerant of one already settled."""
        from botocore.exceptions import BotoCoreError, ClientError

        aid = review["assignment_id"]
        if review["decision"] == "skipped":  # not ours to settle: MTurk approves it when its delay is up
            return True
        approve = review["decision"] in ("accept", "approve_discard")
        try:
            if approve:
                self.client.approve_assignment(AssignmentId=aid, RequesterFeedback=review["feedback"][:1024])
            else:
                self.client.reject_assignment(AssignmentId=aid, RequesterFeedback=review["feedback"][:1024])
            return True
        except ClientError as exc:
            try:
                status = self.client.get_assignment(AssignmentId=aid)["Assignment"]["AssignmentStatus"]
            except (ClientError, BotoCoreError):
                status = "unknown"
            if status in ("Approved", "Rejected"):
                return True
            log.warning("assignment %s: %s failed (%s); will retry next harvest", aid,
                        "approve" if approve else "reject", clean_text(exc, 200))
            return False
        except BotoCoreError as exc:
            log.warning("assignment %s: API unreachable (%s); will retry next harvest", aid, type(exc).__name__)
            return False

    # ---- workers ----
    def worker_stats(self, run: RunStore) -> pd.DataFrame:
        r = self.read_reviews(run)
        cols = ["worker_id", "assignments", "accepted", "rejected", "answers", "control_answers", "control_correct",
                "control_accuracy"]
        if not r.empty:  # skipped assignments (no valid WorkerId, or one stored by an older version) are nobody's
            r = r[(r["decision"] != "skipped") & r["worker_id"].map(lambda w: _valid_id(w, WORKER_ID))]
        if r.empty:
            return pd.DataFrame(columns=cols)
        g = r.assign(acc=r["decision"].eq("accept"), rej=r["decision"].isin(["reject", "duplicate"])).groupby("worker_id")
        out = pd.DataFrame({"assignments": g.size(), "accepted": g["acc"].sum(), "rejected": g["rej"].sum(),
                            "answers": g["answered"].sum(), "control_answers": g["control_total"].sum(),
                            "control_correct": g["control_correct"].sum()}).reset_index()
        out["control_accuracy"] = out["control_correct"] / out["control_answers"].clip(lower=1)
        return out[cols]

    def write_worker_stats(self, run: RunStore) -> None:
        from infra.shards import df_to_parquet_bytes

        run.store.put_bytes(self._key(run, "workers.parquet"), df_to_parquet_bytes(self.worker_stats(run)))

    def _block_repeat_offenders(self, run: RunStore, report: HarvestReport) -> None:
        n = self.config.block_after_rejections
        if n <= 0:
            return
        stats = self.worker_stats(run)
        offenders = stats[stats["rejected"] >= n]["worker_id"].tolist()
        if not offenders:
            return
        blocked = {b["WorkerId"] for page in self._pages("list_worker_blocks") for b in page.get("WorkerBlocks", [])}
        from botocore.exceptions import BotoCoreError, ClientError

        for worker in offenders:
            if worker not in blocked:
                try:
                    self.client.create_worker_block(
                        WorkerId=worker, Reason=f"{n} or more of your submissions failed the quality check questions.")
                except (ClientError, BotoCoreError) as exc:
                    report.notes.append(f"worker {_shown(worker)}: CreateWorkerBlock failed ({clean_text(exc, 200)}); "
                                        "will retry next harvest")
                    continue
                report.notes.append(f"worker {worker} blocked after repeated rejections")


def _encodable(value):
    """``value`` with every string that UTF-8 cannot encode (a lone surrogate) shown escaped."""
    if isinstance(value, list):
        return [_encodable(v) for v in value]
    if isinstance(value, str):
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            return _shown(value)
    return value


def _valid_id(value: object, pattern: re.Pattern) -> bool:
    return isinstance(value, str) and pattern.fullmatch(value) is not None


def _shown(value: object) -> str:
    """A value as safe text for a note or a record: ASCII, quoted, cut to 80 characters."""
    return clean_text(ascii(value), 80)


def _sort_time(value: object) -> float:
    try:
        return float(pd.Timestamp(value).timestamp()) if value is not None else 0.0
    except (TypeError, ValueError):
        return 0.0


def _skipped_review(assignment: dict, hit_id: str, reward: str, n_questions: int) -> dict:
    """The review record of an assignment whose WorkerId is not an MTurk WorkerId: not
    read, labelled, approved or rejected (MTurk approves it when its auto-approval delay
    is up), never counted for a worker."""
    return {
        "assignment_id": assignment["AssignmentId"], "hit_id": hit_id, "worker_id": "", "decision": "skipped",
        "feedback": "", "reason": f"WorkerId {_shown(assignment.get('WorkerId'))} is not an MTurk WorkerId "
                                  "('A' then uppercase letters and digits, 64 at most); assignment skipped",
        "problems": [], "comment": "", "answered": 0, "missing": n_questions, "control_correct": 0,
        "control_wrong": 0, "control_unknown": 0, "control_total": 0, "reward": reward,
        "status_seen": clean_text(assignment.get("AssignmentStatus", ""), 20),
    }


def _timing_problems(assignment: dict, hit: dict) -> list[str]:
    submit, expiry = assignment.get("SubmitTime"), hit.get("Expiration")
    if submit is not None and expiry is not None and submit > expiry:
        return ["submitted after the HIT had expired"]
    return []


class MTurkLabelSource:
    """The LabelSource for MTurk: ``request`` launches a batch, ``harvest`` harvests."""

    name = "mturk"

    def __init__(self, requester: MTurkRequester, rng: np.random.Generator) -> None:
        self.requester = requester
        self.rng = rng

    def request(self, run: RunStore, request_id: str, pairs: pd.DataFrame) -> None:
        """Launch the batch. Past the budget cap it raises BudgetExceeded (a
        RequestRefused: nothing launched); any other failure raises as it came. The
        caller (``tasks.labels.label_request``) records either and the run goes on."""
        if not len(pairs):
            return
        self.requester.launch_batch(run, request_id, pairs, self.rng)

    def harvest(self, run: RunStore) -> HarvestReport:
        return self.requester.harvest(run)


def make_mturk_source(run_store: RunStore, env, config: MTurkConfig, endpoint_url: str | None = None,
                      s3_store=None, client=None, rng: np.random.Generator | None = None,
                      seed: int = 0) -> MTurkLabelSource:
    """An MTurkLabelSource for a run. Images go to ``s3_store`` (or the run's own store when
    that is S3); ``endpoint_url`` overrides the config's endpoint; ``client`` a ready client;
    ``rng`` (or a Generator seeded with ``seed``) draws control pairs, sides and order."""
    if endpoint_url is not None:
        from dataclasses import replace

        config = replace(config, endpoint_url=endpoint_url)
    image_store = s3_store if s3_store is not None else run_store.store
    requester = MTurkRequester(client or make_boto_client(config), env, config, image_store)
    return MTurkLabelSource(requester, rng if rng is not None else np.random.default_rng(seed))


ENV_VARS = {
    "GEAR_MTURK_ENDPOINT": "requester endpoint URL (default: the sandbox)",
    "GEAR_MTURK_PRODUCTION": "1 to post paid HITs to the real marketplace (needs GEAR_MTURK_BUDGET_USD)",
    "GEAR_MTURK_BUDGET_USD": f"cap on dollars committed by the run: rewards + {fee_rule_text()}; "
                             "a finite number above 0, e.g. 6.00",
    "GEAR_MTURK_ASSIGNMENTS": "workers per HIT, 1 to 1000 (default 1; 10 or more: MTurk's 40% commission)",
    "GEAR_MTURK_REWARD": "dollars per assignment above 0 in whole cents, sent with two decimals (default 0.50)",
    "GEAR_MTURK_MASTERS": "0 to drop the Masters qualification and its 5% fee, 1 to keep it (default 1)",
    "GEAR_MTURK_UNREADABLE": "what an answer that cannot be read gets: approve (paid, answers discarded; "
                             "the default) or reject",
    "GEAR_MTURK_IMAGE_STORE": "s3://bucket/prefix for the HIT images when the run's store is not on S3",
    "GEAR_MTURK_S3_ENDPOINT": "S3 endpoint URL of that image store (MinIO, moto; default AWS)",
}


def mturk_config_from_environment(environ=None) -> MTurkConfig:
    """An MTurkConfig from the GEAR_MTURK_* variables (see ENV_VARS); credentials are not
    read here: boto3 takes them from its own chain (AWS_* variables, profile, role)."""
    import os

    env = os.environ if environ is None else environ
    kwargs: dict = {}
    if env.get("GEAR_MTURK_ENDPOINT"):
        kwargs["endpoint_url"] = env["GEAR_MTURK_ENDPOINT"]
    for var, key, cast in (("GEAR_MTURK_BUDGET_USD", "budget_usd", lambda v: float(parse_budget(v))),
                           ("GEAR_MTURK_ASSIGNMENTS", "assignments_per_hit", _assignments),
                           ("GEAR_MTURK_REWARD", "reward", parse_reward),
                           ("GEAR_MTURK_PRODUCTION", "production", _switch),
                           ("GEAR_MTURK_MASTERS", "use_masters", _switch),
                           ("GEAR_MTURK_UNREADABLE", "on_unreadable", _unreadable_rule)):
        if env.get(var, "") != "":
            try:
                kwargs[key] = cast(env[var])
            except ValueError:
                raise ValueError(f"{var}={env[var]!r} is not accepted: {ENV_VARS[var]}") from None
    try:
        return MTurkConfig(**kwargs)
    except ValueError as exc:
        if "production=True needs" in str(exc):
            raise ValueError(f"GEAR_MTURK_PRODUCTION=1 needs GEAR_MTURK_BUDGET_USD: {ENV_VARS['GEAR_MTURK_BUDGET_USD']} "
                             "(production=True needs a positive budget_usd cap)") from None
        raise


def _switch(text: str) -> bool:
    if text.strip() not in ("0", "1"):
        raise ValueError(text)
    return text.strip() == "1"


def _assignments(text: str) -> int:
    value = int(text.strip())
    if not 1 <= value <= 1000:
        raise ValueError(text)
    return value


def _unreadable_rule(text: str) -> str:
    if text.strip() not in ("approve", "reject"):
        raise ValueError(text)
    return text.strip()


def mturk_source_from_environment(run_store: RunStore, env, run_config=None, environ=None) -> MTurkLabelSource:
    """The source the flow builds for ``--labeler mturk``: config from GEAR_MTURK_*, the
    images on the run's own store when it is S3, else on GEAR_MTURK_IMAGE_STORE; the
    generator seeded from the run's seed."""
    import os

    from infra.blob_store import open_store

    variables = os.environ if environ is None else environ
    config = mturk_config_from_environment(variables)
    image_store = None
    if variables.get("GEAR_MTURK_IMAGE_STORE"):
        image_store = open_store(variables["GEAR_MTURK_IMAGE_STORE"],
                                 endpoint_url=variables.get("GEAR_MTURK_S3_ENDPOINT") or None)
    elif not hasattr(run_store.store, "presigned_url"):
        raise ValueError("MTurk workers fetch the images by URL: keep the run's data on S3 (--data-dir s3://...) "
                         "or set GEAR_MTURK_IMAGE_STORE=s3://bucket/prefix")
    seed = int(getattr(run_config, "seed", 0) or 0)
    return make_mturk_source(run_store, env, config, s3_store=image_store, seed=seed)
