"""The HIT a worker gets: its Question under MTurk's 65,535 bytes whatever the credentials
(session tokens of 1,100 and 2,000 characters and longer, through the unchanged boto3
client, the local MTurk server and moto's S3 server), and the page itself in a real
browser (Debian's chromium through Playwright) at 1280x800: every image loads, every
answer is required, progress, legend, two questions a row, keyboard answers."""

from __future__ import annotations

import base64
import os
import urllib.parse
from http.server import BaseHTTPRequestHandler

import numpy as np
import pandas as pd
import pytest

from envs import make_env
from gear_testing.background_http import BackgroundHTTPServer
from gear_testing.mturk_server import LocalMTurkServer, mturk_client
from gear_testing.simulated_workers import StoreEyes, make_workforce, work_all
from infra.blob_store import S3BlobStore, make_s3_client
from infra.label_images import panel_gap
from infra.mturk_client import MTurkConfig, MTurkRequester
from infra.mturk_protocol import (QUESTION_XML_LIMIT, QuestionView, build_question_html, parse_answers,
                                  parse_question_html, parse_xml, question_xml_bytes)
from infra.shards import RunStore
from tests.test_label_web import _launch_chromium

ENV = make_env("four_rooms")
SHOTS = os.environ.get("GEAR_SCREENSHOT_DIR")  # where the screenshots are kept (else the test's tmp dir)


@pytest.fixture()
def mturk():
    with LocalMTurkServer() as server:
        yield server


def session_token(n_chars: int, seed: int = 0) -> str:
    """A token shaped like STS's: base64 text (with '/', '+' and '=', which a URL carries
    percent-encoded, 3 characters each)."""
    raw = np.random.default_rng(seed).bytes(n_chars)
    return ("IQoJb3JpZ2luX2Vj" + base64.b64encode(raw).decode())[:n_chars]


def token_store(s3_endpoint: str, token: str | None) -> S3BlobStore:
    """A fresh bucket on moto's server whose client signs with temporary credentials."""
    creds = {"aws_session_token": token} if token else {}
    client = make_s3_client(s3_endpoint, region_name="us-east-1", aws_access_key_id="ASIATEMPORARYKEY0001",
                            aws_secret_access_key="temporary-secret", **creds)
    bucket = f"gear-token-{np.random.default_rng().integers(1 << 30):x}"
    client.create_bucket(Bucket=bucket)
    return S3BlobStore(bucket, "gear", client=client)


def make_pairs(n: int, seed: int = 0, request_id: str = "req-0") -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    st = rng.uniform(-0.6, 0.6, size=(n, 3, 2))
    st[0, 0] = (0.6, -0.6)  # states on the arena's edge and corner: drawn whole
    st[1, 1] = (-0.6, 0.3)
    return pd.DataFrame({"pair_id": [f"{request_id}-p{k:03d}" for k in range(n)], "s_i": st[:, 0].tolist(),
                         "s_j": st[:, 1].tolist(), "goal": st[:, 2].tolist(), "request_id": request_id})


def requester_for(s3_endpoint, mturk, token, **config):
    store = token_store(s3_endpoint, token)
    config = MTurkConfig(**({"assignments_per_hit": 1, "budget_usd": 100.0} | config))
    return store, RunStore(store, "token-run"), MTurkRequester(mturk_client(mturk.url), ENV, config, store)


# ---- the Question's size ------------------------------------------------------------------
def test_the_old_page_of_three_urls_a_question_passed_the_limit_with_a_1100_character_token(s3_endpoint):
    """The failure this guards against, measured: 36 URLs a HIT with a 1,100-character
    token are over 65,535 bytes; the composed image's 12 are well under."""
    store = token_store(s3_endpoint, session_token(1100))
    url = store.presigned_url("runs/r/images/" + "0" * 40 + ".png")
    assert "X-Amz-Security-Token=" in url and len(url) > 1500
    three_a_question = len(build_question_html([QuestionView(f"q{k:02d}", url) for k in range(36)], "t").encode())
    assert three_a_question > QUESTION_XML_LIMIT
    assert question_xml_bytes(12, url, "t") < QUESTION_XML_LIMIT / 2


@pytest.mark.parametrize("token_chars", [1100, 2000])
def test_a_long_session_token_keeps_twelve_questions_a_hit_under_the_limit(s3_endpoint, mturk, token_chars):
    store, run, requester = requester_for(s3_endpoint, mturk, session_token(token_chars))
    assert requester.questions_that_fit(run) == 12
    hit_ids = requester.launch_batch(run, "req-0", make_pairs(16), np.random.default_rng(0))
    assert len(hit_ids) == 2
    client = mturk_client(mturk.url)
    for hit_id in hit_ids:
        hit = client.get_hit(HITId=hit_id)["HIT"]
        size = len(hit["Question"].encode())
        assert size < QUESTION_XML_LIMIT, size
        views = parse_question_html(hit["Question"])
        assert len(views) == 12 and all("X-Amz-Security-Token=" in v.image_url for v in views)
        assert hit["Title"] == "Which robot position is closer to the goal? (12 quick image comparisons)"
    # the URLs work (moto serves the composed PNGs) and workers answer through them
    eyes = StoreEyes(store, fetch=True)
    rng = np.random.default_rng(1)
    work_all(mturk.backend, make_workforce(ENV, eyes, {"careful": 1}, rng), rng)
    assert eyes.fetched == 24
    report = requester.harvest(run)
    assert report.new_labels == 16 and report.accepted_assignments == 2


def test_a_token_too_long_for_twelve_splits_the_batch_into_more_smaller_hits(s3_endpoint, mturk):
    """A 5,000-character token: each URL is over 6,000 characters, 12 of them pass the
    limit; HITs hold fewer targets (the 4 controls kept), every pair is still asked once."""
    store, run, requester = requester_for(s3_endpoint, mturk, session_token(5000))
    fit = requester.questions_that_fit(run)
    assert 4 < fit < 12
    hit_ids = requester.launch_batch(run, "req-0", make_pairs(16), np.random.default_rng(0))
    targets = fit - 4
    assert len(hit_ids) == -(-16 // targets)
    client = mturk_client(mturk.url)
    asked = []
    for hit_id in hit_ids:
        hit = client.get_hit(HITId=hit_id)["HIT"]
        assert len(hit["Question"].encode()) < QUESTION_XML_LIMIT
        n = len(parse_question_html(hit["Question"]))
        assert n <= fit and f"({n} quick image comparisons)" in hit["Title"]
    for h in requester._read_json_dir(run, "batches")[0]["hits"]:
        assert sum(q["kind"] == "control" for q in h["questions"]) == 4
        asked += [q["pair_id"] for q in h["questions"] if q["kind"] == "target"]
    assert sorted(asked) == [f"req-0-p{k:03d}" for k in range(16)]
    rng = np.random.default_rng(2)
    work_all(mturk.backend, make_workforce(ENV, StoreEyes(store), {"careful": 1}, rng), rng)
    assert requester.harvest(run).new_labels == 16


def test_a_token_with_no_room_for_one_target_is_refused_before_any_hit(s3_endpoint, mturk):
    store, run, requester = requester_for(s3_endpoint, mturk, session_token(16000))
    with pytest.raises(ValueError, match=r"presigned image URL of this store is \d+ characters.*65535-byte"):
        requester.launch_batch(run, "req-0", make_pairs(8), np.random.default_rng(0))
    assert mturk.backend.hits == {} and requester.created_hits(run) == []


# ---- the page in a browser ------------------------------------------------------------
class WorkerFrame(BackgroundHTTPServer):
    """What MTurk does around an HTMLQuestion: serves its HTML at /hit and takes the
    form's POST to /mturk/externalSubmit (recorded in ``posts``)."""

    thread_name = "worker-frame"

    def __init__(self, page: str) -> None:
        super().__init__("127.0.0.1", 0)
        self.page = page.encode()
        self.posts: list[dict[str, str]] = []
        frame = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):  # quiet
                pass

            def do_GET(self):
                body = frame.page if self.path.startswith("/hit") else b"not found"
                self.send_response(200 if self.path.startswith("/hit") else 404)
                self.send_header("Content-Type", "text/html; charset=utf-8")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def do_POST(self):
                data = self.rfile.read(int(self.headers.get("Content-Length", 0))).decode()
                frame.posts.append(dict(urllib.parse.parse_qsl(data, keep_blank_values=True)))
                body = b"<p>submitted</p>"
                self.send_response(200)
                self.send_header("Content-Type", "text/html")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

        self.handler = Handler


def _hit_page(s3_endpoint, mturk) -> tuple[str, list[QuestionView]]:
    """The HTML of a real HIT: created through boto3 on the local server, its images on
    moto's S3 by presigned URLs carrying a 1,100-character session token."""
    _, run, requester = requester_for(s3_endpoint, mturk, session_token(1100))
    (hit_id,) = requester.launch_batch(run, "req-0", make_pairs(8), np.random.default_rng(0))
    question = mturk_client(mturk.url).get_hit(HITId=hit_id)["HIT"]["Question"]
    content = next(el.text for el in parse_xml(question).iter() if el.tag.endswith("HTMLContent"))
    return content, parse_question_html(question)


def _shot(page, tmp_path, name: str) -> str:
    folder = SHOTS or str(tmp_path)
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, name)
    page.screenshot(path=path)
    return path


def test_hit_page_in_chromium_at_1280x800(s3_endpoint, mturk, tmp_path):
    from playwright.sync_api import sync_playwright

    html_page, views = _hit_page(s3_endpoint, mturk)
    qids = [v.qid for v in views]
    assert len(qids) == 12
    with WorkerFrame(html_page) as frame, sync_playwright() as p:
        browser = _launch_chromium(p)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            query = urllib.parse.urlencode({"assignmentId": "A1", "hitId": "H1", "workerId": "W1",
                                            "turkSubmitTo": frame.url})
            assert page.goto(f"{frame.url}/hit?{query}").status == 200
            page.wait_for_function("Array.from(document.images).every(i => i.complete)", timeout=45000)
            widths = page.evaluate("Array.from(document.images).map(i => i.naturalWidth)")
            assert widths == [3 * 128 + 2 * panel_gap(128)] * 12  # every composed image loaded
            assert page.title() == "Which robot position is closer to the goal? (12 quick image comparisons)"
            assert page.inner_text("#progress") == "0 of 12 answered"
            assert "Robot: blue dot" in page.inner_text("#bar") and "Goal: green ring" in page.inner_text("#bar")
            # two questions a row, nothing wider than the screen
            boxes = [page.locator(f"fieldset[data-qid='{q}']").bounding_box() for q in qids]
            assert abs(boxes[0]["y"] - boxes[1]["y"]) < 1 and boxes[1]["x"] > boxes[0]["x"] + boxes[0]["width"]
            assert boxes[2]["y"] > boxes[0]["y"] + boxes[0]["height"]
            assert all(b["x"] >= 0 and b["x"] + b["width"] <= 1280 for b in boxes)
            assert page.evaluate("document.documentElement.scrollWidth") <= 1280
            shot = _shot(page, tmp_path, "hit_page_1280x800.png")
            # keyboard: the first question has the focus; each key answers it and moves on
            keys = ["ArrowLeft", "ArrowRight", " "] * 4
            expected = {"ArrowLeft": "left", "ArrowRight": "right", " ": "unknown"}
            for k, key in enumerate(keys[:11]):
                assert page.evaluate("document.activeElement.dataset.qid") == qids[k]
                page.keyboard.press(key)
                assert page.inner_text("#progress") == f"{k + 1} of 12 answered"
                if k == 2:
                    _shot(page, tmp_path, "hit_page_1280x800_answering.png")
            # one left unanswered: submitting is blocked, nothing is posted, it is marked
            page.click("#submitButton")
            page.wait_for_timeout(300)
            assert frame.posts == [] and page.url.startswith(f"{frame.url}/hit")
            assert page.evaluate("document.getElementById('mturk_form').checkValidity()") is False
            assert page.evaluate(f"document.querySelector(\"fieldset[data-qid='{qids[11]}']\")"
                                 ".classList.contains('missing')")
            # the last by mouse, then the form goes to MTurk's externalSubmit
            page.click(f"fieldset[data-qid='{qids[11]}'] input[value='right']")
            assert page.inner_text("#progress") == "12 of 12 answered"
            with page.expect_navigation():
                page.click("#submitButton")
        finally:
            browser.close()
    assert os.path.getsize(shot) > 10_000
    (post,) = frame.posts
    assert post["assignmentId"] == "A1"
    answers = {q: expected[key] for q, key in zip(qids[:11], keys)} | {qids[11]: "right"}
    assert {q: post[q] for q in qids} == answers
    from infra.mturk_protocol import answers_xml

    parsed = parse_answers(answers_xml({k: v for k, v in post.items() if k != "assignmentId"}), set(qids))
    assert parsed.answers == answers and not parsed.problems


def test_page_title_counts_the_questions_and_shows_the_env_legend():
    views = [QuestionView(f"q{k:02d}", f"https://h/{k}.png") for k in range(5)]
    page = build_question_html(views, "Compare ({n} questions)", legend=make_env("pusher").label_legend)
    assert "<title>Compare (5 questions)</title>" in page and "of 5 answered" in page
    assert "blue finger pushing the red puck" in page
    assert page.count('required>') == 15  # every option of every question is required


# ---- the images ---------------------------------------------------------------------
def _blue(img: np.ndarray) -> np.ndarray:
    return (img[..., 2] > 150) & (img[..., 0] < 120) & (img[..., 1] < 140)


def test_four_rooms_goal_image_draws_no_robot_and_states_on_the_edge_are_drawn_whole():
    goal = np.array([0.25, 0.25])
    assert not _blue(ENV.render_goal(goal, 128)).any()
    ring = lambda img: (img[..., 1] > 140) & (img[..., 0] < 80) & (img[..., 2] < 80)  # noqa: E731
    assert ring(ENV.render_goal(goal, 128)).sum() == ring(ENV.render_state(np.array([-0.4, 0.4]), goal, 128)).sum()
    centre = _blue(ENV.render_state(np.array([0.3, 0.3]), None, 128)).sum()
    for corner in [(0.6, -0.6), (-0.6, 0.6), (0.6, 0.0), (-0.6, -0.3)]:
        img = ENV.render_state(np.array(corner), None, 128)
        blue = _blue(img)
        assert blue.sum() == centre, corner  # the whole dot, none of it cut by the image's edge
        assert not (blue[0].any() or blue[-1].any() or blue[:, 0].any() or blue[:, -1].any())
        g = ring(ENV.render_state(np.array([0.0, -0.3]), np.array(corner), 128))  # a goal ring there: whole too
        assert g.sum() >= 0.85 * ring(ENV.render_goal(goal, 128)).sum()  # (less only where a wall crosses it)
        assert not (g[0].any() or g[-1].any() or g[:, 0].any() or g[:, -1].any())


@pytest.mark.parametrize("name", ["locobot", "pusher"])
def test_mujoco_goal_images_leave_the_robot_out(name):
    env = make_env(name)
    goal = np.asarray(env.spec_.forward_goal)
    bare = env.render_goal(goal, 64).astype(int)
    with_robot = env.render_state(goal, goal, 64).astype(int)
    assert np.abs(bare - with_robot).sum() > 64 * 3  # the robot is gone from the goal image
    assert np.abs(bare - env.render_state(goal, None, 64).astype(int)).sum() > 64 * 3  # the goal's marks show
    env.reset(options={"state": np.asarray(env.spec_.backward_goal)})
    env.render_goal(goal, 32)
    np.testing.assert_allclose(env.state, np.asarray(env.spec_.backward_goal), atol=1e-9)  # state untouched
