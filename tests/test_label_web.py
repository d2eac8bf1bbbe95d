"""The local labelling page: token protection, leases across annotators, labels written at
once, and a real browser (Debian's chromium through Playwright) clicking and pressing keys."""

from __future__ import annotations

import json
import os
import urllib.error
import urllib.request

import numpy as np
import pandas as pd
import pytest

from envs import make_env
from infra.blob_store import LocalBlobStore
from infra.label_web import LabelQueue, WebLabelSource, serve
from infra.shards import RunStore

CHROMIUM = "/usr/bin/chromium"
TOKEN = "s3cret-token-for-tests"


def _pairs(n: int, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    st = rng.uniform(-0.55, 0.55, size=(n, 3, 2))
    return pd.DataFrame({"pair_id": [f"p{k:03d}" for k in range(n)], "s_i": st[:, 0].tolist(),
                         "s_j": st[:, 1].tolist(), "goal": st[:, 2].tolist(), "request_id": "r0"})


@pytest.fixture()
def run(tmp_path):
    run = RunStore(LocalBlobStore(tmp_path / "data"), "web-run")
    WebLabelSource(make_env("four_rooms")).request(run, "r0", _pairs(6))
    return run


def _get(url: str) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=5) as resp:
            return resp.status, resp.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


def _post(url: str, payload: dict) -> tuple[int, dict]:
    req = urllib.request.Request(url, data=json.dumps(payload).encode(), method="POST",
                                 headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=5) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as exc:
        body = exc.read()
        return exc.code, json.loads(body) if body.startswith(b"{") else {}


def test_wrong_or_missing_token_is_403_and_records_nothing(run):
    with serve(run, TOKEN) as app:
        assert app.url.startswith("http://127.0.0.1:")
        assert _get(f"{app.url}/")[0] == 403
        assert _get(f"{app.url}/?token=wrong")[0] == 403
        assert _get(f"{app.url}/api/next?token=wrong")[0] == 403
        status, _ = _post(f"{app.url}/api/answer?token=wrong", {"lease_id": "x", "answer": "left"})
        assert status == 403
        # a real lease answered with a wrong token is still refused
        _, body = _get(f"{app.url}/api/next?token={TOKEN}&annotator=a")
        lease = json.loads(body)["lease_id"]
        assert _post(f"{app.url}/api/answer?token={TOKEN[:-1]}", {"lease_id": lease, "answer": "left"})[0] == 403
    assert run.read_labels().empty


def test_leases_never_hand_the_same_pair_to_two_annotators(run):
    clock = [0.0]
    queue = LabelQueue(run, lease_s=30, rng=np.random.default_rng(1), clock=lambda: clock[0])
    leases = [queue.next(f"ann{k}") for k in range(6)]
    keys = {(lz["left_key"], lz["right_key"]) for lz in leases}
    assert len(keys) == 6 and queue.next("ann7") is None  # all 6 pairs out, none twice
    assert queue.waiting() == 6
    assert queue.answer(leases[0]["lease_id"], "left", "ann0") == "ok"
    assert queue.answer(leases[0]["lease_id"], "right", "ann0") != "ok"  # a lease answers once
    assert queue.answer(leases[1]["lease_id"], "sideways", "ann1") != "ok"
    clock[0] = 31.0  # leases expire: the 5 unanswered pairs come back
    again = [queue.next("late") for _ in range(6)]
    assert sum(a is not None for a in again) == 5
    labels = run.read_labels()
    assert len(labels) == 1 and labels["annotator"].iloc[0] == "ann0" and labels["source"].iloc[0] == "web"
    assert queue.waiting() == 5


def test_answers_map_sides_back_to_i_and_j(run):
    queue = LabelQueue(run, rng=np.random.default_rng(3))
    pairs = _pairs(6)
    for k in range(6):
        lease = queue.next("a")
        assert queue.answer(lease["lease_id"], "left", "a") == "ok"
        # the label says "i" exactly when s_i was shown on the left
        left_state = json.loads(run.store.get_bytes(lease["left_key"][:-4] + ".json"))["state"]
        label = run.read_labels().set_index("pair_id")
        pid = label.index[[np.allclose(s, left_state) or np.allclose(t, left_state)
                           for s, t in zip(label["s_i"], label["s_j"])]][0]
        row = pairs.set_index("pair_id").loc[pid]
        expected = "i" if np.allclose(row["s_i"], left_state) else "j"
        assert label.loc[pid, "answer"] == expected
    report = WebLabelSource(make_env("four_rooms")).harvest(run)
    assert report.new_labels == 6 and report.annotators == {"a"}
    assert WebLabelSource(make_env("four_rooms")).harvest(run).new_labels == 0


def _launch_chromium(p):
    if not os.path.exists(CHROMIUM):
        pytest.fail(f"{CHROMIUM} is missing: run `make system-deps` (installs Debian's chromium) and rerun")
    return p.chromium.launch(executable_path=CHROMIUM, headless=True, args=[
        "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", "--disable-quic"])


def test_browser_click_and_keys_record_labels(run):
    from playwright.sync_api import sync_playwright

    with serve(run, TOKEN) as app, sync_playwright() as p:
        browser = _launch_chromium(p)
        try:
            page = browser.new_page()
            assert page.goto(f"{app.url}/?token=wrong").status == 403
            assert page.goto(f"{app.url}/").status == 403
            assert run.read_labels().empty
            assert page.goto(f"{app.page_url}&annotator=alice").status == 200

            def images_loaded() -> None:
                page.wait_for_function("document.body.dataset.ready === '1'", timeout=45000)
                page.wait_for_function("['goal','left','right'].every(id => { const i = document.getElementById(id);"
                                       " return i.complete && i.naturalWidth > 0; })", timeout=45000)
            images_loaded()
            widths = page.evaluate("['goal','left','right'].map(id => document.getElementById(id).naturalWidth)")
            assert widths == [128, 128, 128]
            assert page.inner_text("#waiting") == "6"

            page.click("#btn-left")
            page.wait_for_function("document.getElementById('done').textContent === '1'", timeout=45000)
            assert len(run.read_labels()) == 1
            images_loaded()
            page.keyboard.press("ArrowRight")
            page.wait_for_function("document.getElementById('done').textContent === '2'", timeout=45000)
            images_loaded()
            page.keyboard.press(" ")
            page.wait_for_function("document.getElementById('done').textContent === '3'", timeout=45000)
            page.wait_for_function("document.getElementById('waiting').textContent === '3'", timeout=45000)
        finally:
            browser.close()
    labels = run.read_labels()
    assert len(labels) == 3 and set(labels["annotator"]) == {"alice"}
    assert (labels["answer"] == "unknown").sum() == 1  # the space bar
    assert labels["pair_id"].is_unique
