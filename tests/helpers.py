"""Small pieces several test modules share."""
import http.client
import json
import socket
import threading
import time
import urllib.request
from contextlib import contextmanager
from pathlib import Path

import pytest

# Debian's chromium, driven by Playwright (never `playwright install`, which downloads a browser)
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


@contextmanager
def chromium():
    """A real headless browser; a missing chromium or Playwright fails the test, never skips it."""
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: install Debian's chromium (apt-get install -y chromium); "
                    "this test needs a real browser")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail(f"playwright is missing: pip install -e '.[test]' (never `playwright install`: we use {CHROMIUM})")
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()


@contextmanager
def serving(app):
    """The web experiment's app on the real uvicorn server (tasks.human_app.make_server, as `serve` runs
    it), in a thread, on a socket bound here. Yields post(path, body, content_type) -> (status, JSON body)
    over real HTTP; post.base is the server's URL."""
    from tasks.human_app import make_server
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = make_server(app, "127.0.0.1", port)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.time() + 30
    while not server.started:
        assert thread.is_alive() and time.time() < deadline, "the server did not start"
        time.sleep(0.01)

    def post(path: str, body: dict, content_type: str = "application/json"):
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        try:
            conn.request("POST", path, json.dumps(body), {"Content-Type": content_type})
            resp = conn.getresponse()
            return resp.status, json.loads(resp.read())
        finally:
            conn.close()
    post.base = f"http://127.0.0.1:{port}"
    try:
        yield post
    finally:
        server.should_exit = True
        thread.join(30)
        sock.close()


# A toy design of the web experiment: 25 test ids in groups of 10 (a remainder of 5), 2 + 2 catch trials
IDS = [f"test-{i:06d}" for i in range(25)]


def toy_design(ids=IDS, group_size=10, per_kind=2, seed=7):
    from tasks.human_design import Design
    from tasks.human_protocol import catch_plan, make_groups
    groups = make_groups(ids, group_size, seed)
    plan = catch_plan(len(groups), per_kind)
    catches = tuple(tuple(c for c, g, _, _ in plan if g == gi) for gi in range(len(groups)))
    return Design(tuple(ids), tuple(tuple(g) for g in groups), catches, {c: s for c, _, _, s in plan}, "toy")


def correct(design, trial):
    """The right answer to a catch trial."""
    return "stand" if design.catch_stable[trial] else "fall"


def passing_answer(design, trial):
    """A participant who counts: every catch trial right, and 'fall' for every test image."""
    return correct(design, trial) if trial in design.catch_stable else "fall"


def session_order(rs, token):
    """The trial order of a session of the store `rs`."""
    with rs._lock:
        return rs._session(token)[2]


# A grid sweep small enough for a test (6 scenes, a 2 x 2 grid, 3 runs, 300 MH steps) that still runs
# every stage: stimuli, vision, both IPEs under both force readings.
TINY_GRID = ["stimuli.n_test=6", "stimuli.datasets=[test]", "render.image_size=64", "render.view_size=64",
             "grid.sigma=[0,0.1]", "grid.phi=[0,40]", "physics.n_runs=3", "physics.force_scale=350",
             "physics.scenes_per_task=2", "vision.steps=300", "vision.burn_in=150", "vision.anneal_steps=100",
             "vision.thin=10", "vision.scenes_per_task=3"]


def free_port() -> int:
    return free_ports(1)[0]


def free_ports(n: int) -> list[int]:
    """n distinct free ports: every socket is held until all are bound, since ports taken one at a time can
    repeat (the OS handed the Ray head's dashboard and metrics ports the same number, and the head refused)."""
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def wait_for_http(url: str, proc, log: Path, what: str, timeout: float = 120):
    """Until `url` answers: a server started as the subprocess `proc`, writing to `log`. A server that
    exits or does not answer in time fails the test with its exit status and its log's tail."""
    deadline = time.time() + timeout
    while True:
        try:
            urllib.request.urlopen(url, timeout=2)
            return
        except OSError:
            assert time.time() < deadline and proc.poll() is None, \
                f"{what} did not start (exit {proc.poll()}):\n" + log.read_text()[-3000:]
            time.sleep(0.5)
