"""The behavioural experiment's rules: grouping, catch trials, exclusion, assignment, validation, and the
answer store on a real SQLite file (including a real crash of a writing process)."""
import csv
import json
import re
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from conf import config_from_argv
from tasks.human_design import Design
from tasks.human_export import export_responses, summary_path
from tasks.responses import read_responses
from tasks.human_protocol import (ClosedError, DuplicateError, ProtocolError, SessionError, catch_plan, catch_tower,
                                  count_responses, exclusion_reason, is_clear_catch, make_groups, pick_group,
                                  trial_order, validate_answer, validate_participant_id, validate_position,
                                  validate_rt)
from tasks.human_store import ResponseStore
from helpers import IDS, correct, passing_answer, serving, session_order, toy_design

# ------------------------------------------------------------------ grouping and catch trials

def test_groups_cover_every_image_once_seeded_and_order_free():
    g = make_groups(IDS, 10, seed=1)
    assert [len(x) for x in g] == [10, 10, 5]  # the remainder is one smaller group
    assert sorted(s for grp in g for s in grp) == IDS
    assert make_groups(IDS[::-1], 10, seed=1) == g  # input order does not matter
    assert make_groups(IDS, 10, seed=2) != g
    assert g[0] != sorted(g[0]) or g[1] != sorted(g[1])  # shuffled, not cut in order
    with pytest.raises(ProtocolError, match="unique"):
        make_groups(IDS + IDS[:1], 10, 1)


def test_catch_towers_are_clearly_stable_or_clearly_unstable():
    plan = catch_plan(30, 2)
    assert len(plan) == 120 and sum(s for *_, s in plan) == 60
    for cid, g, k, stable in plan:
        bx, by, _ = catch_tower(2016, g, k, stable)
        assert is_clear_catch(bx, by, stable), cid
        assert len(bx) == 4 and bx[0] == 0 and by[0] == 0
    a = catch_tower(2016, 3, 2, False)
    b = catch_tower(2016, 3, 2, False)
    assert np.array_equal(a[0], b[0])  # seeded: the same trial every time
    assert not np.array_equal(a[0], catch_tower(2016, 4, 2, False)[0])  # a group's own towers


def test_an_unstable_catch_is_seen_side_on_from_a_stimulus_azimuth():
    """Its overhang is perpendicular to an azimuth of the stimuli's range, so its restricted camera is one
    the stimuli use: its background is theirs (a third of them had other walls behind them before). The
    camera is the one render_catches draws the image from."""
    from ipe.camera import AZIMUTH_RANGE, restricted_azimuths
    from ipe.world import support_offsets
    from tasks.human_design import catch_camera
    cfg = config_from_argv(["data_root=/tmp/unused"])
    lo_r, hi_r = AZIMUTH_RANGE
    for g in range(60):
        for k, stable in ((0, True), (1, True), (2, False), (3, False)):
            bx, by, direction = catch_tower(cfg.seed, g, k, stable)
            cam = catch_camera(cfg, g, k, stable, bx, by, direction)
            if stable:  # the stimuli's camera
                assert lo_r <= cam.theta <= hi_r
                continue
            v = support_offsets(bx, by)
            longest = v[np.argmax(np.linalg.norm(v, axis=1))]
            assert np.isclose(np.cos(np.arctan2(longest[1], longest[0]) - direction), 1.0, atol=0.02)  # the overhang's
            lo, hi = restricted_azimuths(direction)
            assert lo_r <= lo < hi <= hi_r, (g, k, direction, lo, hi)
            # side-on: the line of sight within the restricted band, perpendicular to the overhang +-15 deg
            assert lo <= cam.theta <= hi, (g, k, cam.theta, lo, hi)
            assert abs(np.cos(cam.theta - direction)) <= np.sin(np.radians(15)) + 1e-9


def test_trial_order_is_a_permutation_of_the_group_per_session():
    d = toy_design()
    o1, o2 = trial_order(d.groups[0], d.catches[0], 1), trial_order(d.groups[0], d.catches[0], 2)
    assert sorted(o1) == sorted(d.trials(0)) and len(o1) == 14
    assert o1 != o2 and o1 == trial_order(d.groups[0], d.catches[0], 1)


# ------------------------------------------------------------------ validation and exclusion

@pytest.mark.parametrize("bad", ["", " ", "a" * 65, "x;DROP TABLE", "../etc", "a b", "é", None, 5, ["A1"]])
def test_bad_participant_ids_are_refused(bad):
    with pytest.raises(ProtocolError, match="participant id"):
        validate_participant_id(bad)


def test_answers_positions_and_times_are_validated():
    assert validate_participant_id(" A3X_9-k ") == "A3X_9-K"  # platforms' ids are case-insensitive
    assert validate_answer("fall") == "fall"
    for bad in ("FALL", "maybe", 1, None):
        with pytest.raises(ProtocolError, match="answer"):
            validate_answer(bad)
    assert validate_position(3, 3, 14) == 3
    with pytest.raises(DuplicateError, match="already answered"):
        validate_position(2, 3, 14)
    with pytest.raises(ProtocolError, match="not answered yet"):
        validate_position(5, 3, 14)
    for bad in (-1, 14, "3", 3.0, True):
        with pytest.raises(ProtocolError, match="position"):
            validate_position(bad, 3, 14)
    assert validate_rt(812.4) == 812 and validate_rt(None) is None
    with pytest.raises(ProtocolError, match="rt_ms"):
        validate_rt(-5)


def test_exclusion_needs_every_catch_trial_right_and_a_finished_group():
    d = toy_design()
    order = d.trials(0)
    good = {i: passing_answer(d, t) for i, t in enumerate(order)}
    assert exclusion_reason(order, good, d.catch_stable) is None
    one_wrong = dict(good)
    pos = order.index(d.catches[0][0])  # a stable catch answered "fall"
    one_wrong[pos] = "fall"
    assert exclusion_reason(order, one_wrong, d.catch_stable) == f"catch trials failed: 1 of 4 wrong ({order[pos]})"
    partial = {i: a for i, a in good.items() if i < 9}
    assert exclusion_reason(order, partial, d.catch_stable) == "unfinished: 9 of 14 trials answered"
    rows = count_responses(d.scene_ids, [(order, good, None), (order, one_wrong, "x"), (order, partial, "y")])
    by = {s: (n, k) for s, n, k in rows}
    assert all(by[s] == (1, 1) for s in d.groups[0]) and all(by[s] == (0, 0) for s in d.groups[1])


def test_pick_group_fills_the_least_complete_group_first():
    assert pick_group([3, 1, 2], [0, 0, 0], 80) == 1
    assert pick_group([3, 1, 2], [0, 2, 0], 80) == 2  # sessions under way count
    assert pick_group([3, 1, 1], [0, 0, 0], 80) == 1  # ties: lowest index
    assert pick_group([3, 1, 2], [0, 0, 0], 80, taken={1}) == 2
    assert pick_group([80, 80], [0, 0], 80) is None  # all full
    assert pick_group([80, 5], [0, 0], 80, taken={1}) is None


# ------------------------------------------------------------------ the store on a real SQLite file

def run_group(rs, design, pid, wanted=3, wrong_catch=False, fall=lambda t: True, another=False):
    token, st = rs.start(pid, wanted, another=another)
    order = session_order(rs, token)
    for pos, t in enumerate(order):
        if t in design.catch_stable:
            a = correct(design, t)
            if wrong_catch and design.catch_stable[t]:
                a = "fall"
        else:
            a = "fall" if fall(t) else "stand"
        r = rs.answer(token, pos, a, 500)
    return token, st["group"], r


def test_store_balances_groups_and_refuses_duplicates(tmp_path):
    d = toy_design()
    rs = ResponseStore(tmp_path / "r.sqlite", d, seed=7)
    groups = [run_group(rs, d, f"W{i}")[1] for i in range(6)]
    assert sorted(groups) == [0, 0, 1, 1, 2, 2]  # least-complete first: balanced counts
    token, g, r = run_group(rs, d, "W6")
    assert r["done"] and r["completion_code"].startswith("PHYS-") and r["next"] == 14
    with pytest.raises(DuplicateError, match="finished"):
        rs.answer(token, 13, "fall")
    # the same participant never gets a group twice, and is turned away once all are done
    seen = {g} | {run_group(rs, d, "W6", another=True)[1], run_group(rs, d, "W6", another=True)[1]}
    assert seen == {0, 1, 2}
    token, st = rs.start("W6", 3)  # the link again, without asking for another group: the codes
    assert token is None and sorted(f["group"] for f in st["finished"]) == [0, 1, 2]
    assert all(f["completion_code"].startswith("PHYS-") for f in st["finished"])
    with pytest.raises(DuplicateError, match="no group left"):
        rs.start("W6", 3, another=True)


def test_answers_are_bound_to_the_session_token(tmp_path):
    d = toy_design()
    rs = ResponseStore(tmp_path / "r.sqlite", d, seed=7)
    ta, _ = rs.start("alice", 80)
    tb, _ = rs.start("bob", 80)
    rs.answer(ta, 0, "fall")
    with pytest.raises(DuplicateError, match="already answered"):
        rs.answer(ta, 0, "stand")  # the same trial twice
    with pytest.raises(ProtocolError, match="not answered yet"):
        rs.answer(ta, 5, "stand")
    with pytest.raises(SessionError):
        rs.answer("x" * 43, 0, "fall")  # a made-up token
    with pytest.raises(SessionError):
        rs.answer(None, 0, "fall")
    rs.answer(tb, 0, "stand")  # bob's token answers bob's trial 0 only
    assert rs.state(ta)["next"] == 1 and rs.state(tb)["next"] == 1
    row = rs.db.execute("SELECT token_hash FROM sessions WHERE participant_id='ALICE'").fetchone()
    assert ta not in row[0]  # only a hash is stored


def test_exclusions_and_export(tmp_path):
    d = toy_design()
    rs = ResponseStore(tmp_path / "r.sqlite", d, seed=7)
    _, g_good, r_good = run_group(rs, d, "good", fall=lambda t: int(t[-1]) % 2 == 0)
    _, g_bad, r_bad = run_group(rs, d, "bad", wrong_catch=True)
    rs.start("quitter", 80)
    s = export_responses(rs, d, tmp_path / "out" / "human.csv", wanted=80, codes=tmp_path / "r.codes.csv")
    # the operator's list: every finished session's id and the code its page showed, and whether it counts
    with open(tmp_path / "r.codes.csv", newline="") as f:
        codes = list(csv.DictReader(f))
    assert [(c["participant_id"], c["completion_code"], int(c["group"])) for c in codes] == \
        [("GOOD", r_good["completion_code"], g_good), ("BAD", r_bad["completion_code"], g_bad)]
    assert codes[0]["status"] == "valid" and codes[1]["status"].startswith("excluded: catch trials failed")
    assert all(re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", c["finished_utc"]) for c in codes)
    assert (s["n_sessions"], s["n_valid"], s["n_excluded"]) == (3, 1, 2)
    assert s["excluded_by_kind"] == {"catch trials failed": 1, "unfinished": 1}
    # platform ids (stored upper case) stay in the database and the codes file, out of the summary
    shown = json.dumps({k: v for k, v in s.items() if k != "responses_file"})  # the path holds the test's name
    assert not re.search(r"\b(good|bad|quitter)\b", shown, re.IGNORECASE), shown
    rows = read_responses(tmp_path / "out" / "human.csv")
    assert [r[0] for r in rows] == list(d.scene_ids) and summary_path(tmp_path / "out" / "human.csv").exists()
    g = rs.sessions()[0]["group"]
    for sid, n, k in rows:
        assert (n, k) == ((1, int(int(sid[-1]) % 2 == 0)) if sid in d.groups[g] else (0, 0))


def test_the_export_reads_one_moment_of_a_store_the_server_is_writing(tmp_path):
    """`export` runs in a process of its own beside `serve`. A session that finished between the export's
    read of the sessions and its read of their answers was read unfinished with every answer: counted
    valid in the response file, with no completion code in the operator's codes file. Here the server's
    own store commits the last answer at that moment (the export's connection traces its statements)."""
    d = toy_design(ids=IDS[:10])  # one group of 14 trials
    server = ResponseStore(tmp_path / "r.sqlite", d, seed=7)
    token, _ = server.start("late", 80)
    order = session_order(server, token)
    for pos, t in enumerate(order[:-1]):
        server.answer(token, pos, passing_answer(d, t))
    exporter = ResponseStore(tmp_path / "r.sqlite", d, seed=7)
    fired = []

    def between(sql):
        if "FROM answers" in sql and not fired:
            fired.append(server.answer(token, len(order) - 1, passing_answer(d, order[-1])))
    exporter.db.set_trace_callback(between)
    (s,) = exporter.sessions()
    assert fired and fired[0]["done"]  # the server committed the session's last answer mid-read
    assert not s["finished"] and len(s["answers"]) == len(order) - 1  # the moment before it, whole
    exporter.db.set_trace_callback(None)
    (s,) = exporter.sessions()
    assert s["finished"] and len(s["answers"]) == len(order)
    assert [g["valid"] for g in exporter.progress(80)] == [1]


def test_an_export_killed_between_its_writes_leaves_a_file_the_analyses_refuse(tmp_path, monkeypatch):
    """The summary (with the CSV's sha256) is written before the CSV: killed in between, a first export
    leaves no CSV, and a re-export an old CSV that its new summary does not describe."""
    from conf import ConfigError
    from tasks import human_export
    from tasks.responses import _check_same_towers
    d = toy_design()
    rs = ResponseStore(tmp_path / "r.sqlite", d, seed=7)
    run_group(rs, d, "good", fall=lambda t: int(t[-1]) % 2 == 0)
    out = tmp_path / "human.csv"
    real = human_export.store.write_text

    def killed(text, path):
        raise KeyboardInterrupt
    monkeypatch.setattr(human_export.store, "write_text", killed)
    with pytest.raises(KeyboardInterrupt):
        export_responses(rs, d, out, wanted=80)
    assert summary_path(out).exists() and not out.exists()
    monkeypatch.setattr(human_export.store, "write_text", real)
    export_responses(rs, d, out, wanted=80)
    cfg = config_from_argv([f"data_root={tmp_path}", f"human.responses={out}"])
    _check_same_towers(cfg, out)  # a whole export is taken
    run_group(rs, d, "later", fall=lambda t: True)
    monkeypatch.setattr(human_export.store, "write_text", killed)
    with pytest.raises(KeyboardInterrupt):
        export_responses(rs, d, out, wanted=80)
    with pytest.raises(ConfigError, match="describes another version of human.csv"):
        _check_same_towers(cfg, out)


def test_another_design_is_refused(tmp_path):
    from conf import ConfigError
    ResponseStore(tmp_path / "r.sqlite", toy_design(), seed=7).close()
    other = toy_design(seed=8)
    other = Design(other.scene_ids, other.groups, other.catches, other.catch_stable, "other")
    with pytest.raises(ConfigError, match="another design"):
        ResponseStore(tmp_path / "r.sqlite", other, seed=7)


def test_no_group_collects_more_than_it_wants(tmp_path):
    """Sessions under way hold their group's places; one idle past the timeout gives its place up, and may
    finish only while its group still has room."""
    d = toy_design(ids=IDS[:10])  # one group
    rs = ResponseStore(tmp_path / "r.sqlite", d, seed=7, timeout_s=60)
    tokens = [rs.start(f"P{i}", 3, now=0)[0] for i in range(3)]
    with pytest.raises(DuplicateError, match="being judged by others"):
        rs.start("P3", 3, now=10)
    assert [r["in_progress"] for r in rs.progress(3, now=10)] == [3]
    # two minutes later all three are idle: newcomers take the places, finish, and the idle ones are refused
    late = [rs.start(f"Q{i}", 3, now=120)[0] for i in range(3)]
    assert rs.progress(3, now=120)[0]["idle"] == 3
    for t in late:
        for pos in range(14):
            rs.answer(t, pos, _right_or_fall(rs, d, t, pos), wanted=3, now=130)
    with pytest.raises(ClosedError, match="places have since been taken by others"):
        rs.answer(tokens[0], 0, "fall", wanted=3, now=140)
    s = export_responses(rs, d, tmp_path / "h.csv", wanted=3)
    assert s["groups"] == [{"group": 0, "valid": 3, "wanted": 3}]
    assert {n for _, n, _ in read_responses(tmp_path / "h.csv")} == {3}
    with pytest.raises(DuplicateError, match="all the responses it needs"):
        rs.start("R", 3, now=150)


def test_a_session_that_never_answers_lets_its_place_go_soon(tmp_path):
    """Starting needs no answer: sessions started under made-up ids (a script) hold their places for
    START_HOLD_S only, not the hour an answering participant keeps."""
    from tasks.human_store import START_HOLD_S
    d = toy_design(ids=IDS[:10])  # one group
    rs = ResponseStore(tmp_path / "r.sqlite", d, seed=7, timeout_s=3600)
    t0 = rs.start("P0", 3, now=0)[0]
    rs.answer(t0, 0, "fall", wanted=3, now=0)
    t1 = rs.start("P1", 3, now=0)[0]
    rs.start("P2", 3, now=0)
    with pytest.raises(DuplicateError, match="being judged by others"):
        rs.start("P3", 3, now=START_HOLD_S - 1)
    later = START_HOLD_S + 1
    rs.start("P3", 3, now=later), rs.start("P4", 3, now=later)  # P1 and P2's places, given up
    with pytest.raises(DuplicateError, match="being judged by others"):
        rs.start("P5", 3, now=later)  # P0 answered: its place holds for the hour
    assert [(r["in_progress"], r["idle"]) for r in rs.progress(3, now=later)] == [(3, 2)]
    with pytest.raises(ClosedError, match="before its first answer"):
        rs.answer(t1, 0, "fall", wanted=3, now=later)


def test_an_idle_session_may_finish_while_its_group_has_room(tmp_path):
    d = toy_design(ids=IDS[:10])
    rs = ResponseStore(tmp_path / "r.sqlite", d, seed=7, timeout_s=60)
    token, _ = rs.start("slow", 3, now=0)
    assert rs.answer(token, 0, "fall", wanted=3, now=1000)["next"] == 1  # nobody took its place


def _right_or_fall(rs, d, token, pos):
    t = session_order(rs, token)[pos]
    return passing_answer(d, t)


def test_ids_stored_before_they_were_upper_cased_are_the_same_participant(tmp_path):
    """Databases made before 2026-12-15 hold ids as given (Prolific's are lower-case hex)."""
    d = toy_design(ids=IDS[:10])  # one group
    rs = ResponseStore(tmp_path / "r.sqlite", d, seed=7)
    rs.start("abc", 80)
    rs.db.execute("UPDATE sessions SET participant_id='abc'")  # as the older code stored it
    t, st = rs.start("abc", 80)
    assert st["group"] == 0 and len(rs.sessions()) == 1  # resumed, not a second session
    for pos in range(14):
        rs.answer(t, pos, _right_or_fall(rs, d, t, pos))
    with pytest.raises(DuplicateError, match="no group left"):
        rs.start("ABC", 80, another=True)


def test_a_participant_comes_back_to_their_own_session(tmp_path):
    """A closed tab or another browser: the id resumes the unfinished session (new token; the old one
    stops working). Ids are case-insensitive, so another spelling is the same participant."""
    d = toy_design()
    rs = ResponseStore(tmp_path / "r.sqlite", d, seed=7)
    t1, st = rs.start("w1a", 80)
    rs.answer(t1, 0, "fall")
    rs.answer(t1, 1, "stand")
    t2, st2 = rs.start("W1A", 80)
    assert t2 != t1 and (st2["group"], st2["next"], st2["images"]) == (st["group"], 2, st["images"])
    with pytest.raises(SessionError):
        rs.state(t1)
    for pos in range(2, 14):
        rs.answer(t2, pos, _right_or_fall(rs, d, t2, pos))
    assert rs.state(t2)["done"]  # a reload after the end shows the code again
    code = rs.state(t2)["completion_code"]
    # the link again in a new tab (no token): no new group behind their back, their code instead
    assert rs.start("w1A", 80) == (None, {"finished": [{"group": st["group"], "completion_code": code}]})
    assert len(rs.sessions()) == 1
    t3, st3 = rs.start("w1A", 80, another=True)  # asked for another: a new session on another group
    assert st3["group"] != st["group"] and st3["next"] == 0
    assert len(rs.sessions()) == 2


def test_a_locked_database_fails_one_request_not_the_server(tmp_path):
    """BEGIN IMMEDIATE fails while another process holds the write lock; the store's own lock must be
    released, or every later request would hang."""
    import sqlite3
    d = toy_design()
    rs = ResponseStore(tmp_path / "r.sqlite", d, seed=7)
    rs.db.execute("PRAGMA busy_timeout=50")
    token, _ = rs.start("lock", 80)
    other = sqlite3.connect(tmp_path / "r.sqlite", isolation_level=None)
    other.execute("BEGIN IMMEDIATE")
    with pytest.raises(sqlite3.OperationalError, match="locked"):
        rs.answer(token, 0, "fall")
    other.execute("ROLLBACK")
    assert rs._lock.acquire(timeout=1)
    rs._lock.release()
    assert rs.answer(token, 0, "fall")["next"] == 1


def test_a_store_made_before_the_shard_free_digest_is_taken(tmp_path):
    """Databases bound to the design's older digest (which had the stimuli's shard size) still open."""
    old = toy_design()
    old = Design(old.scene_ids, old.groups, old.catches, old.catch_stable, "old-digest")
    ResponseStore(tmp_path / "r.sqlite", old, seed=7).close()
    new = Design(old.scene_ids, old.groups, old.catches, old.catch_stable, "new-digest", legacy_digest="old-digest")
    ResponseStore(tmp_path / "r.sqlite", new, seed=7).close()
    ResponseStore(tmp_path / "r.sqlite", Design(old.scene_ids, old.groups, old.catches, old.catch_stable,
                                                "new-digest"), seed=7)  # migrated to the new digest


def test_an_acknowledged_answer_survives_a_crash(tmp_path):
    """A real process answers, then dies without closing anything; the answer is there afterwards. (This
    is the server process's crash; a machine's crash is SQLite's synchronous=FULL, not tested here.)"""
    code = textwrap.dedent(f"""
        import os, sys
        sys.path.insert(0, {str(tmp_path)!r})
        from tasks.human_store import ResponseStore
        sys.path.insert(0, {str(__file__.rsplit('/', 1)[0])!r})
        from test_human_protocol import toy_design
        rs = ResponseStore({str(tmp_path / 'r.sqlite')!r}, toy_design(), seed=7)
        token, _ = rs.start("crashy", 80)
        rs.answer(token, 0, "stand", 100)
        print(token, flush=True)
        os._exit(9)
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 9, p.stderr
    token = p.stdout.strip()
    rs = ResponseStore(tmp_path / "r.sqlite", toy_design(), seed=7)
    assert rs.state(token)["next"] == 1
    assert rs.sessions()[0]["answers"] == {0: "stand"}


@pytest.mark.parametrize("args, old", [
    ([], "b78f8609525c22be"),
    (["seed=5", "stimuli.n_test=10", "stimuli.chunk_size=10", "human.group_size=7"], "a6918c6b35733604")])
def test_the_legacy_design_digest_is_the_one_older_databases_hold(args, old):
    """The values computed by the code of 7f11deb (before the digest followed the images): a database it
    made is recognised, not refused as another design."""
    from conf import config_from_argv
    from tasks.human_design import design_digests
    cfg = config_from_argv(["data_root=/tmp/unused", "human.datasets=[test]", *args])
    digest, legacy = design_digests(cfg)
    assert legacy == old and digest != old


def test_an_idle_session_whose_place_was_taken_is_told_it_is_closed(tmp_path):
    """HTTP 410, which the page answers by going back to the start (a 409 would make it resume the
    session, which would be refused again at every answer)."""
    from tasks.human_app import make_app
    d = toy_design(ids=IDS[:10])
    rs = ResponseStore(tmp_path / "r.sqlite", d, seed=7, timeout_s=0.05)
    with serving(make_app(rs, {}, 1, "admin-token-xyz")) as post:
        status, a = post("/api/start", {"participant_id": "IDLE"})
        assert status == 200
        time.sleep(0.1)  # idle past the timeout: its place is free
        status, b = post("/api/start", {"participant_id": "BUSY"})
        assert status == 200 and b["group"] == a["group"]
        for pos in range(14):  # BUSY finishes: the group has its one valid response
            t = session_order(rs, b["token"])[pos]
            assert post("/api/answer", {"token": b["token"], "position": pos,
                                        "answer": passing_answer(d, t)})[0] == 200
        status, err = post("/api/answer", {"token": a["token"], "position": 0, "answer": "fall"})
    assert status == 410 and "places have since been taken" in err["error"]


def test_a_media_type_in_other_case_is_json_too(tmp_path):
    """Media types are case-insensitive (RFC 9110): Application/JSON is JSON; a form post is not."""
    from tasks.human_app import make_app
    d = toy_design(ids=IDS[:10])
    with serving(make_app(ResponseStore(tmp_path / "r.sqlite", d, seed=7), {}, 1, "admin-token-xyz")) as post:
        status, _ = post("/api/start", {"participant_id": "CASE"}, "Application/JSON; charset=UTF-8")
        assert status == 200
        status, err = post("/api/start", {"participant_id": "FORM"}, "application/x-www-form-urlencoded")
    assert status == 400 and "send JSON" in err["error"], (status, err)


def test_a_locked_database_is_named_as_locked_not_as_someone_elses(tmp_path):
    """The command line's design check reads human.db: a database another process holds locked is
    reported as unreadable with SQLite's reason, not as another program's database."""
    import sqlite3
    from conf import ConfigError
    from tasks.human_design import check_database
    path = tmp_path / "r.sqlite"
    holder = sqlite3.connect(path, isolation_level=None)
    holder.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
    holder.execute("BEGIN EXCLUSIVE")  # a rollback-journal database: readers wait, then give up
    try:
        with pytest.raises(ConfigError, match=r"human.db: cannot read .*r.sqlite \(database is locked\)"):
            check_database(config_from_argv([f"data_root={tmp_path}", f"human.db={path}"]))
    finally:
        holder.execute("ROLLBACK")
        holder.close()


def test_the_catch_images_are_named_by_what_they_read():
    """Catch towers are built, not drawn, and seen in the stimulus image alone: world.density and the fixed
    views' keys render no catch anew; the image's rendering and the design (here the test set's
    world.offset_sd4, which its towers read) do; the defaults' file keeps the name b0c2b4f gave it."""
    from tasks.human_design import catch_file, design_digests

    def name(*args):
        cfg = config_from_argv(["data_root=/tmp/unused", "human.datasets=[test]", *args])
        return catch_file(cfg, Design((), (), (), {}, design_digests(cfg)[0])).name

    assert name() == "catch-8619b79c9de47dce.parquet" and name("profile=paper") == "catch-9af477f8864dc367.parquet"
    assert name("world.density=800") == name("render.view_size=64") == name("render.view_step_deg=30") == name()
    assert len({name(), name("render.image_size=128"), name("render.walls=false"), name("world.offset_sd4=0.2"),
                name("seed=3")}) == 5
