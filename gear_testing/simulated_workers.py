"""Simulated MTurk workers for the local server (gear_testing.mturk_server).

A worker reads a HIT the way a browser would: it parses the HIT's HTML question for the
question ids and image URLs, "looks" at each image, and submits QuestionFormAnswers XML
through the server's worker-side API. Looking at an image is the one side channel: the
image key sits in the URL's path (``.../runs/<run>/images/<hash>.png``) and the store
keeps beside each PNG the states it shows (see infra.label_images: a question's one
composed image, goal | left | right, keeps the three by panel), so a careful worker
sees exactly the states a person would see, with no access to the HIT's answer key.

Kinds of worker (``WorkerProfile.kind``):

* ``careful``: the env's oracle, wrong with probability ``error_rate``;
* ``noisy``: the same with a large error rate (0.35 unless set);
* ``spammer_random``: a uniformly random answer to every question;
* ``spammer_left``: always "left";
* ``quitter``: answers carefully but only the first ``answer_fraction`` of the questions.
"""

from __future__ import annotations

import contextlib
import threading
import urllib.parse
import urllib.request
from dataclasses import dataclass
from typing import Callable

import numpy as np

from infra.label_images import read_sidecar
from infra.mturk_protocol import QuestionView, answers_xml, parse_question_html
from gear_testing.mturk_server import MTurkBackend, MTurkError

KINDS = ("careful", "noisy", "spammer_random", "spammer_left", "quitter")


@dataclass(frozen=True)
class WorkerProfile:
    """How one simulated worker answers.

    kind: one of KINDS.
    error_rate: probability of picking the farther state (careful and quitter workers).
    unknown_margin: answer "I don't know" when the two distances differ by less.
    answer_fraction: share of the questions a quitter answers before giving up.
    comment: free text put in the comment field (may be hostile, for tests).
    """

    kind: str = "careful"
    error_rate: float = 0.03
    unknown_margin: float = 0.0
    answer_fraction: float = 0.5
    comment: str = ""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"worker kind {self.kind!r} is not accepted; accepted: {', '.join(KINDS)}")
        if not 0 <= self.error_rate <= 1 or not 0 <= self.answer_fraction < 1:
            raise ValueError(f"error_rate must be in [0, 1] and answer_fraction in [0, 1), got "
                             f"{self.error_rate}, {self.answer_fraction}")


def image_key_from_url(url: str) -> str:
    """The store key of an image from its (presigned or app) URL."""
    path = urllib.parse.unquote(urllib.parse.urlparse(url).path)
    at = path.find("/runs/")
    if at < 0:
        raise ValueError(f"image URL path {path[:120]!r} holds no runs/<run>/images/ key")
    return path[at + 1:]


class StoreEyes:
    """What a worker sees in an image: the states recorded beside it in the image store,
    by panel (``{"goal": ..., "left": ..., "right": ...}`` for a composed comparison,
    ``{"state": ...}`` for a single image). With ``fetch=True`` the image itself is
    downloaded as well (checks the URL works)."""

    def __init__(self, store, fetch: bool = False) -> None:
        self.store = store
        self.fetch = fetch
        self.fetched = 0
        self._seen: dict[str, np.ndarray] = {}

    def __call__(self, url: str) -> dict[str, np.ndarray]:
        if self.fetch:
            with urllib.request.urlopen(url, timeout=10) as resp:  # noqa: S310 - local test URLs
                if not resp.read(8).startswith(b"\x89PNG"):
                    raise ValueError(f"image at {url[:80]} is not a PNG")
            self.fetched += 1
        key = image_key_from_url(url)
        if key not in self._seen:  # keys are content hashes: what they show never changes
            side = read_sidecar(self.store, key)
            panels = side.get("panels") or ["state"]
            self._seen[key] = {p: np.asarray(side[p], dtype=np.float64) for p in panels}
        return self._seen[key]


class SimulatedWorker:
    def __init__(self, worker_id: str, profile: WorkerProfile, env, eyes: Callable[[str], dict[str, np.ndarray]],
                 rng: np.random.Generator) -> None:
        self.worker_id = worker_id
        self.profile = profile
        self.env = env
        self.eyes = eyes
        self.rng = rng

    def answer(self, questions: list[QuestionView]) -> dict[str, str]:
        """Form fields for a HIT's questions (a quitter leaves some out)."""
        p = self.profile
        if p.kind == "spammer_left":
            fields = {q.qid: "left" for q in questions}
        elif p.kind == "spammer_random":
            fields = {q.qid: str(self.rng.choice(["left", "right", "unknown"])) for q in questions}
        else:
            error = 0.35 if p.kind == "noisy" and p.error_rate < 0.35 else p.error_rate
            fields = {q.qid: self._judge(q, error) for q in questions}
            if p.kind == "quitter":
                keep = int(len(questions) * p.answer_fraction)
                fields = {q.qid: fields[q.qid] for q in questions[:keep]}
        if p.comment:
            fields["comment"] = p.comment
        return fields

    def _judge(self, q: QuestionView, error: float) -> str:
        seen = self.eyes(q.image_url)
        goal, left, right = seen["goal"], seen["left"], seen["right"]
        d = self.env.oracle_distance(np.stack([left, right]), np.stack([goal, goal]))
        if abs(d[0] - d[1]) < self.profile.unknown_margin:
            return "unknown"
        nearer = "left" if d[0] < d[1] else "right"
        if self.rng.random() < error:
            return "right" if nearer == "left" else "left"
        return nearer

    def work(self, backend: MTurkBackend, hit_id: str) -> str | None:
        """Accept one assignment of ``hit_id`` and submit; None when the HIT can't be taken."""
        try:
            assignment_id = backend.accept(hit_id, self.worker_id)
        except MTurkError:
            return None
        questions = parse_question_html(backend.question(hit_id))
        backend.submit(assignment_id, answers_xml(self.answer(questions)))
        return assignment_id


def make_workforce(env, eyes, mix: dict[str, int], rng: np.random.Generator,
                   profiles: dict[str, WorkerProfile] | None = None) -> list[SimulatedWorker]:
    """Workers by kind, e.g. ``{"careful": 8, "spammer_left": 1, "quitter": 1}``; each gets
    its own Generator spawned from ``rng``; ids are ``A<KIND><nnn>`` (``ACAREFUL000``),
    shaped as MTurk's WorkerIds are: "A" then uppercase letters and digits."""
    profiles = profiles or {}
    workers = []
    for kind, count in mix.items():
        profile = profiles.get(kind, WorkerProfile(kind=kind))
        for n in range(count):
            workers.append(SimulatedWorker(f"A{kind.upper().replace('_', '')}{n:03d}", profile, env, eyes,
                                           np.random.default_rng(rng.integers(2**63))))
    return workers


def work_all(backend: MTurkBackend, workers: list[SimulatedWorker], rng: np.random.Generator) -> list[tuple[str, str]]:
    """Workers, in random order per HIT, take every open assignment. Returns
    (worker id, assignment id) for each submission."""
    done = []
    for hit in backend.assignable_hits():
        for k in rng.permutation(len(workers)):
            if backend.get_status(hit["HITId"]) != "Assignable":
                break
            aid = workers[k].work(backend, hit["HITId"])
            if aid:
                done.append((workers[k].worker_id, aid))
    return done


@contextlib.contextmanager
def answering(backend: MTurkBackend, workers: list[SimulatedWorker], rng: np.random.Generator, every_s: float = 0.2):
    """While the block runs, the workers take every open assignment, ``every_s`` apart,
    in a background thread (a crowd that answers whenever HITs appear)."""
    stop = threading.Event()

    def answer_forever():
        while not stop.is_set():
            work_all(backend, workers, rng)
            stop.wait(every_s)

    thread = threading.Thread(target=answer_forever, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=10)
