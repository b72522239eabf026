"""The web experiment end to end: the real flow serves it, a real headless chromium (Debian's, driven by
Playwright) completes a group as a participant would, then the export's counts are checked; the
server's refusals are checked over real HTTP. CI needs `apt-get install -y chromium`."""
import http.client
import json
import os
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from conf import config_from_argv
from tasks.human_design import build_design, codes_path, db_path
from tasks.responses import responses_path
from tasks.human_export import summary_path
from tasks.responses import tower_digests
from tasks.responses import read_responses
from tasks.human_store import ResponseStore
from tasks.stimuli import ensure_datasets, read_dataset
from helpers import IDS, chromium, free_port, passing_answer, serving, session_order, toy_design

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "flows"))
import human_experiment  # noqa: E402

ADMIN = "test-admin-token-123"
SMALL = ["stimuli.datasets=[test]", "human.datasets=[test]", "stimuli.n_test=10", "stimuli.chunk_size=10",
         "render.image_size=64", "render.view_size=32", f"human.admin_token={ADMIN}"]


@pytest.fixture(scope="module")
def served(tmp_path_factory, ray_session):
    root = tmp_path_factory.mktemp("human")
    port = free_port()
    args = [f"data_root={root}", *SMALL, f"human.port={port}"]
    cfg = config_from_argv(args)
    ensure_datasets(cfg, ["test"], progress=False)
    proc = subprocess.Popen([sys.executable, str(ROOT / "flows" / "human_experiment.py"), "serve", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    lines, deadline = [], time.time() + 60
    while time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if line.startswith("admin:"):
            break
    base = f"http://127.0.0.1:{port}"
    for _ in range(100):  # the line is printed just before uvicorn binds
        try:
            urllib.request.urlopen(base + "/", timeout=2)
            break
        except OSError:
            time.sleep(0.1)
    else:
        proc.kill()
        pytest.fail("the experiment server did not start:\n" + "".join(lines))
    yield cfg, base, "".join(lines)
    proc.terminate()
    proc.wait(timeout=20)


def truth(cfg):
    """What the test participant knows: each image's id by its URL, and every right answer."""
    design = build_design(cfg)
    rs = ResponseStore(db_path(cfg), design, cfg.seed)
    by_key = {rs.image_key(t): t for g in range(len(design.groups)) for t in design.trials(g)}
    rs.close()
    t = read_dataset(cfg, "test", ["scene_id", "stable"]).to_pylist()
    right = {r["scene_id"]: ("stand" if r["stable"] else "fall") for r in t}
    right.update({c: ("stand" if s else "fall") for c, s in design.catch_stable.items()})
    return design, by_key, right


def post(base, path, body, content_type="application/json"):
    req = urllib.request.Request(base + path, data=json.dumps(body).encode(), method="POST",
                                 headers={"Content-Type": content_type})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"{}")


def get_status(url):
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def test_startup_prints_where_to_go(served):
    cfg, base, out = served
    assert "1 groups of 10 images + 4 catch trials" in out
    assert f"admin:        http://127.0.0.1:{cfg.human.port}/admin?token={ADMIN}" in out


def test_a_participant_completes_a_group_in_chromium_and_is_exported(served):
    cfg, base, _ = served
    design, by_key, right = truth(cfg)
    seen = []
    with chromium() as browser:
        page = browser.new_page(viewport={"width": 1000, "height": 800})
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(base + "/?workerId=BROWSER1")
        intro = page.inner_text("#intro")
        assert "Will it fall?" in intro and "You will see 14 pictures" in intro
        assert "Press F" in intro and "Press J" in intro
        assert page.input_value("#participant-id") == "BROWSER1"  # taken from the platform's link
        page.click("#start")
        used = None  # the button answered with by keyboard focus on the first picture
        for i in range(14):
            page.wait_for_selector("body[data-ready='1']", timeout=10_000)
            assert page.inner_text("#progress") == f"Picture {i + 1} of 14"
            src = page.get_attribute("#stimulus", "src")
            trial = by_key[src.rsplit("/", 1)[1].removesuffix(".png")]
            seen.append(trial)
            a = right[trial]
            button = "btn-fall" if a == "fall" else "btn-stand"
            if i == 1:  # a keyboard user's button keeps the focus from one picture to the next
                assert page.evaluate("document.activeElement.id") == used
            if i == 0:  # Tab to a button and Enter, as with the keyboard alone
                page.focus(f"#{button}")
                page.keyboard.press("Enter")
                used = button
            elif i == 2:  # the server out of reach: told so, nothing recorded; then the same answer again
                page.route("**/api/answer", lambda route: route.abort())
                page.keyboard.press("F" if a == "fall" else "J")
                page.wait_for_selector("#message:not([hidden])", timeout=10_000)
                assert "cannot be reached" in page.inner_text("#message")
                page.unroute("**/api/answer")
                page.keyboard.press("F" if a == "fall" else "J")
            elif i == 3:  # a Cyrillic layout: F's key types 'а' and J's 'о'
                page.evaluate("([k, c]) => document.dispatchEvent(new KeyboardEvent('keydown', {key: k, code: c}))",
                              ["а", "KeyF"] if a == "fall" else ["о", "KeyJ"])
            elif i % 2:  # both ways of answering: keys and buttons
                page.keyboard.press("F" if a == "fall" else "J")
            else:
                page.click(f"#{button}")
        page.wait_for_selector("#done:not([hidden])", timeout=10_000)
        code = page.inner_text("#completion-code").strip()
        page.screenshot(path=str(Path(cfg.data_root) / "done.png"))
    assert not errors, errors
    assert sorted(seen) == sorted(design.trials(0))  # every trial once
    assert code.startswith("PHYS-") and len(code) == 15

    rs = ResponseStore(db_path(cfg), design, cfg.seed)
    (row,) = rs.db.execute("SELECT completion_code, exclusion FROM sessions WHERE participant_id='BROWSER1'")
    assert row == (code, None)
    # the retried answer's time included the wait for the server: not recorded; every other one is
    rts = dict(rs.db.execute("SELECT position, rt_ms FROM answers JOIN sessions ON session_id = id "
                             "WHERE participant_id='BROWSER1'"))
    assert rts[2] is None and all(isinstance(rts[p], int) for p in range(14) if p != 2), rts
    rs.close()
    human_experiment.main(["export", f"data_root={cfg.data_root}", *SMALL])
    rows = read_responses(responses_path(cfg))
    assert [r[0] for r in rows] == list(design.scene_ids)
    for sid, n, k in rows:
        assert (n, k) == (1, int(right[sid] == "fall")), sid
    summary = json.loads(summary_path(responses_path(cfg)).read_text())
    assert summary["n_valid"] >= 1
    assert summary["towers"] == tower_digests(cfg, cfg.human.datasets) != {}  # what the analyses check
    # the code the page showed, in the operator's list beside the database, against this id
    assert f"BROWSER1,{code},0," in codes_path(cfg).read_text()

    # the link again in a new tab (a lost code): the code, and no other group unless asked for
    with chromium() as browser:
        page = browser.new_page()
        page.goto(base + "/?workerId=BROWSER1")
        page.click("#start")
        page.wait_for_selector("#again:not([hidden])", timeout=10_000)
        assert page.inner_text("#earlier-codes").strip() == code
        page.click("#another")  # this small design has one group, done already
        page.wait_for_selector("#message:not([hidden])", timeout=10_000)
        assert "no group left for this participant id" in page.inner_text("#message")
    rs = ResponseStore(db_path(cfg), design, cfg.seed)
    assert rs.db.execute("SELECT COUNT(*) FROM sessions WHERE participant_id='BROWSER1'").fetchone() == (1,)
    rs.close()


def test_the_server_refuses_what_it_must(served):
    cfg, base, _ = served
    design, by_key, right = truth(cfg)
    s, a = post(base, "/api/start", {"participant_id": "API-1"})
    s2, b = post(base, "/api/start", {"participant_id": "API-2"})
    assert s == s2 == 200 and a["n_trials"] == 14 and a["next"] == 0
    # the same id again (a closed tab, another browser): its own unfinished session, under a new token
    s3, a2 = post(base, "/api/start", {"participant_id": "api-1"})  # ids are case-insensitive
    assert s3 == 200 and a2["group"] == a["group"] and a2["images"] == a["images"] and a2["token"] != a["token"]
    assert post(base, "/api/state", {"token": a["token"]})[0] == 403  # the older tab stops answering
    a = a2
    status, err = post(base, "/api/start", {"participant_id": "bad id; --"})
    assert status == 400 and "participant id" in err["error"]
    assert post(base, "/api/answer", {"token": a["token"], "position": 0, "answer": "fall"})[0] == 200
    assert post(base, "/api/answer", {"token": a["token"], "position": 0, "answer": "stand"})[0] == 409
    assert post(base, "/api/answer", {"token": "f" * 43, "position": 1, "answer": "fall"})[0] == 403
    assert post(base, "/api/answer", {"token": a["token"], "position": 1, "answer": "maybe"})[0] == 400
    assert post(base, "/api/answer", {"token": a["token"], "position": 1, "answer": "fall"},
                content_type="application/x-www-form-urlencoded")[0] == 400  # no cross-site forms
    # API-2 answers everything "fall", so fails the stable catch trials: kept, but excluded
    for pos in range(14):
        status, r = post(base, "/api/answer", {"token": b["token"], "position": pos, "answer": "fall"})
        assert status == 200
    assert r["done"] and r["completion_code"]
    # a body sent in chunks has no Content-Length: refused as soon as it passes the limit, while the
    # client is still sending (the body never ends here: a server that read it whole would never answer)
    conn = http.client.HTTPConnection("127.0.0.1", int(base.rsplit(":", 1)[1]), timeout=10)
    conn.putrequest("POST", "/api/start")
    conn.putheader("Content-Type", "application/json")
    conn.putheader("Transfer-Encoding", "chunked")
    conn.endheaders()
    for _ in range(8):
        conn.send(b"400\r\n" + b" " * 0x400 + b"\r\n")
    resp = conn.getresponse()
    assert resp.status == 400 and b"too large" in resp.read()
    conn.close()
    deep = urllib.request.Request(base + "/api/start", data=b"[" * 3000, method="POST",
                                  headers={"Content-Type": "application/json"})
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(deep, timeout=10)
    assert e.value.code == 400 and b"not valid JSON" in e.value.read()
    assert get_status(base + "/img/" + "0" * 24 + ".png")[0] == 404
    assert get_status(base + "/img/..%2F..%2Fetc%2Fpasswd.png")[0] == 404
    assert get_status(base + "/static/..%2Fhuman_app.py")[0] == 404
    assert get_status(base + a["images"][0])[1][:8] == b"\x89PNG\r\n\x1a\n"
    assert get_status(base + "/admin")[0] == 403
    assert get_status(base + "/admin?token=wrong")[0] == 403
    status, page = get_status(base + f"/admin?token={ADMIN}")
    assert status == 200 and b"Progress" in page
    status, prog = get_status(base + f"/admin/progress.json?token={ADMIN}")
    g0 = json.loads(prog)["groups"][0]
    assert g0["excluded"] >= 1 and g0["in_progress"] >= 1
    human_experiment.main(["export", f"data_root={cfg.data_root}", *SMALL])
    summary = json.loads(summary_path(responses_path(cfg)).read_text())
    reasons = [e["reason"] for e in summary["excluded"]]
    assert any(r.startswith("catch trials failed: 2 of 4 wrong") for r in reasons)
    assert any(r.startswith("unfinished: 1 of 14") for r in reasons)



def test_ctrl_c_stops_the_server_without_a_traceback(served):
    """Ctrl-C (SIGINT) is how a person stops serve: uvicorn shuts down and re-raised it, a traceback."""
    import signal
    cfg, _, _ = served
    port = free_port()
    proc = subprocess.Popen([sys.executable, str(ROOT / "flows" / "human_experiment.py"), "serve",
                             f"data_root={cfg.data_root}", *SMALL, f"human.port={port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    for _ in range(200):  # listening once the page answers
        try:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2)
            break
        except OSError:
            time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    out = proc.communicate(timeout=30)[0]
    assert proc.returncode == 0 and "Traceback" not in out, out
    assert f"stopped; the answers are in {db_path(cfg)}" in out


def test_a_session_whose_place_was_taken_goes_back_to_the_start_in_chromium(tmp_path):
    """A participant idle past the timeout, whose group another has since completed, is told so at their
    next answer (HTTP 410) and the page goes back to the start, forgetting the session: resuming it
    would be refused at every answer."""
    import numpy as np

    from ipe.render import encode_png
    from tasks.human_app import make_app
    design = toy_design(ids=IDS[:10])  # one group of 14 trials
    png = encode_png(np.full((8, 8, 3), 128, np.uint8))
    rs = ResponseStore(tmp_path / "r.sqlite", design, seed=7, timeout_s=1.0)
    with serving(make_app(rs, {t: png for t in design.trials(0)}, 1, ADMIN)) as post, chromium() as browser:
        page = browser.new_page()
        page.goto(post.base + "/?workerId=IDLE")
        page.click("#start")
        page.wait_for_selector("body[data-ready='1']", timeout=10_000)
        page.keyboard.press("F")  # one answer: the session holds its place for the timeout (1 s here)
        # A selector, not wait_for_function: the page's CSP forbids eval, which that polls with once its
        # first try finds the answer not yet shown (the test failed that way under load)
        page.wait_for_selector("#progress:text-is('Picture 2 of 14')", timeout=10_000)
        time.sleep(1.5)  # idle past it; another participant takes the place and completes the group
        status, busy = post("/api/start", {"participant_id": "BUSY"})
        assert status == 200
        for pos, t in enumerate(session_order(rs, busy["token"])):
            answer = passing_answer(design, t)
            assert post("/api/answer", {"token": busy["token"], "position": pos, "answer": answer})[0] == 200
        page.keyboard.press("J")
        page.wait_for_selector("#intro:not([hidden])", timeout=10_000)
        assert page.is_hidden("#trial")
        assert "places have since been taken" in page.inner_text("#message")
        assert page.evaluate("sessionStorage.getItem('token')") is None
    rs.close()
