"""Every session and answer of the behavioural experiment, in one SQLite file.

Durability: WAL journal with synchronous=FULL, and each answer's transaction is committed before the
server acknowledges it, so an acknowledged answer survives a crash of the server or the machine.
All SQL is parameterised. Session tokens are stored only as SHA-256 hashes: a copy of the database
does not let anyone answer as a participant. One lock serialises the (tiny) transactions, which also
makes group assignment race-free.
"""
from __future__ import annotations

import hashlib
import hmac
import json
import secrets
import sqlite3
import threading
import time
from contextlib import contextmanager
from pathlib import Path

from conf import ConfigError
from ipe.seeding import derive_seed
from tasks.human_design import Design, another_design
from tasks.human_protocol import (ClosedError, DuplicateError, ProtocolError, SessionError, exclusion_reason,
                                  pick_group, trial_order, validate_answer, validate_participant_id,
                                  validate_position, validate_rt)

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS sessions (
    id INTEGER PRIMARY KEY,
    participant_id TEXT NOT NULL,
    token_hash TEXT NOT NULL UNIQUE,
    group_index INTEGER NOT NULL,
    trial_order TEXT NOT NULL,
    started REAL NOT NULL,
    last_seen REAL NOT NULL,
    finished REAL,
    completion_code TEXT UNIQUE,
    exclusion TEXT,
    UNIQUE (participant_id, group_index)
);
CREATE TABLE IF NOT EXISTS answers (
    session_id INTEGER NOT NULL REFERENCES sessions(id),
    position INTEGER NOT NULL,
    trial_id TEXT NOT NULL,
    answer TEXT NOT NULL CHECK (answer IN ('fall', 'stand')),
    rt_ms INTEGER,
    answered REAL NOT NULL,
    PRIMARY KEY (session_id, position)
);
"""


START_HOLD_S = 600.0  # s: how long a session with no answer yet holds its place (then human.session_timeout_min)


def _hash(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


class ResponseStore:
    def __init__(self, path: Path, design: Design, seed: int, timeout_s: float = 3600.0):
        self.path, self.design, self.seed, self.timeout_s = Path(path), design, seed, timeout_s
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        # isolation_level=None: transactions are explicit (BEGIN IMMEDIATE ... COMMIT) below.
        self.db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=FULL")
        self.db.execute("PRAGMA foreign_keys=ON")
        self.db.executescript(SCHEMA)
        with self._tx():
            found = self.db.execute("SELECT value FROM meta WHERE key='design'").fetchone()
            if found is None:
                self.db.execute("INSERT INTO meta VALUES ('design', ?)", (design.digest,))
                self.db.execute("INSERT INTO meta VALUES ('image_secret', ?)", (secrets.token_hex(16),))
            elif found[0] == design.legacy_digest and design.legacy_digest:  # the same design, digested as before
                self.db.execute("UPDATE meta SET value=? WHERE key='design'", (design.digest,))
            elif found[0] != design.digest:
                raise ConfigError(another_design(self.path, found[0], design.digest))
        self.image_secret = self.db.execute("SELECT value FROM meta WHERE key='image_secret'").fetchone()[0]

    def close(self):
        self.db.close()

    def _tx(self):
        store = self

        class Tx:  # one lock, one immediate transaction: committed on success, rolled back on error
            def __enter__(self):
                store._lock.acquire()
                try:  # BEGIN fails when another process holds the write lock past the busy timeout
                    store.db.execute("BEGIN IMMEDIATE")
                except BaseException:
                    store._lock.release()  # else every later request would wait for this lock forever
                    raise

            def __exit__(self, exc_type, *_):
                try:
                    if exc_type:
                        if store.db.in_transaction:  # SQLite may have rolled back itself (disk full, I/O)
                            store.db.execute("ROLLBACK")
                    else:
                        try:
                            store.db.execute("COMMIT")
                        except BaseException:  # e.g. the disk is full: nothing of it is acknowledged
                            if store.db.in_transaction:
                                store.db.execute("ROLLBACK")
                            raise
                finally:
                    store._lock.release()
        return Tx()

    @contextmanager
    def _snapshot(self):
        """Reads of several statements that see one state of the file: `export` runs in a process of its
        own beside `serve`, whose answers would otherwise land between the reads of the sessions and of
        their answers (a session read unfinished, and all its answers)."""
        with self._lock:
            self.db.execute("BEGIN")  # deferred: WAL fixes the snapshot at the first read, writers go on
            try:
                yield
            finally:
                if self.db.in_transaction:  # an error may have ended it already
                    self.db.execute("COMMIT")

    def image_key(self, trial_id: str) -> str:
        """An opaque image name: a participant cannot tell a catch trial or a scene id from its URL."""
        return hmac.new(self.image_secret.encode(), trial_id.encode(), "sha256").hexdigest()[:24]

    # -------------------------------------------------------------- participants

    def _live(self, now: float) -> tuple[str, tuple]:
        """SQL condition (and its parameters) for a session under way that holds a place in its group:
        unfinished and seen within the timeout, or, before its first answer, within START_HOLD_S of it.
        Starting costs nothing and needs no answer, so a session that never answers lets its place go
        soon: else a script starting sessions under made-up ids could hold every group for the timeout."""
        return ("finished IS NULL AND last_seen > CASE WHEN EXISTS (SELECT 1 FROM answers "
                "WHERE answers.session_id = sessions.id) THEN ? ELSE ? END",
                (now - self.timeout_s, now - min(self.timeout_s, START_HOLD_S)))

    def _loads(self, now: float, but: int | None = None) -> tuple[list[int], list[int]]:
        """(valid finished, live unfinished) sessions per group (live: _live). `but`: a session not to
        count as live (the one asking)."""
        n = len(self.design.groups)
        done, busy = [0] * n, [0] * n
        for g, c in self.db.execute("SELECT group_index, COUNT(*) FROM sessions WHERE finished IS NOT NULL "
                                    "AND exclusion IS NULL GROUP BY group_index"):
            done[g] = c
        live, args = self._live(now)
        for g, c in self.db.execute(f"SELECT group_index, COUNT(*) FROM sessions WHERE {live} AND id IS NOT ? "
                                    "GROUP BY group_index", (*args, but)):
            busy[g] = c
        return done, busy

    def _has_room(self, sid: int, g: int, wanted: int, now: float) -> bool:
        """A live session keeps its place; a timed-out one gave it up, and may go on only while its group
        is still short of `wanted` counting the others under way (so no group collects more)."""
        live, args = self._live(now)
        if self.db.execute(f"SELECT 1 FROM sessions WHERE id=? AND {live}", (sid, *args)).fetchone():
            return True
        done, busy = self._loads(now, but=sid)
        return done[g] + busy[g] < wanted

    def start(self, participant_id, wanted: int, now: float | None = None,
              another: bool = False) -> tuple[str | None, dict]:
        """(token, state): this participant's own unfinished session if it may go on (a closed tab, another
        browser: the id is all they have), else a new one on the least-complete open group they have not
        done. Resuming issues a new token, so an older tab of that session stops answering.

        A participant who has finished a group and has none under way gets (None, {"finished": [{group,
        completion_code}, ...]}) and no new session unless `another`: one who opens the link again (a new
        tab, a lost code) sees their code instead of silently starting another group."""
        pid = validate_participant_id(participant_id)
        now = time.time() if now is None else now
        token = secrets.token_urlsafe(32)
        with self._tx():
            # upper(): ids stored before they were upper-cased (2026-12-15) are the same participant
            mine = self.db.execute("SELECT id, group_index FROM sessions WHERE upper(participant_id)=? "
                                   "AND finished IS NULL ORDER BY id DESC LIMIT 1", (pid,)).fetchone()
            if mine is not None and self._has_room(*mine, wanted, now):
                self.db.execute("UPDATE sessions SET token_hash=?, last_seen=? WHERE id=?", (_hash(token), now, mine[0]))
                return token, self._state(token)
            finished = self.db.execute("SELECT group_index, completion_code FROM sessions WHERE "
                                       "upper(participant_id)=? AND finished IS NOT NULL ORDER BY id", (pid,)).fetchall()
            if finished and not another:
                return None, {"finished": [{"group": g, "completion_code": c} for g, c in finished]}
            taken = {g for (g,) in self.db.execute("SELECT group_index FROM sessions WHERE upper(participant_id)=?",
                                                   (pid,))}
            done, busy = self._loads(now)
            g = pick_group(done, busy, wanted, taken)
            if g is None:
                if any(d < wanted for i, d in enumerate(done) if i not in taken):
                    raise DuplicateError("every group still open is being judged by others right now: "
                                         "please try again later")
                raise DuplicateError("there is no group left for this participant id: thank you, you are done"
                                     if taken else "the experiment has all the responses it needs: thank you")
            order = trial_order(self.design.groups[g], self.design.catches[g],
                                derive_seed(self.seed, "human", "order", pid, g))
            self.db.execute("INSERT INTO sessions (participant_id, token_hash, group_index, trial_order, started, "
                            "last_seen) VALUES (?, ?, ?, ?, ?, ?)", (pid, _hash(token), g, json.dumps(order), now, now))
            return token, self._state(token)

    def _session(self, token):
        if not isinstance(token, str) or not 20 <= len(token) <= 100:
            raise SessionError("no such session: start again from the experiment's link")
        row = self.db.execute("SELECT id, group_index, trial_order, finished, completion_code, last_seen "
                              "FROM sessions WHERE token_hash=?", (_hash(token),)).fetchone()
        if row is None:
            raise SessionError("no such session: start again from the experiment's link")
        sid, g, order, finished, code, last_seen = row
        n_answered = self.db.execute("SELECT COUNT(*) FROM answers WHERE session_id=?", (sid,)).fetchone()[0]
        return sid, g, json.loads(order), finished, code, n_answered, last_seen

    def _state(self, token) -> dict:
        _, g, order, finished, code, n_answered, _ = self._session(token)
        return {"group": g, "n_trials": len(order), "next": n_answered,
                "images": [f"/img/{self.image_key(t)}.png" for t in order],
                "done": finished is not None, "completion_code": code}

    def state(self, token) -> dict:
        """What the page needs to show the session, also after a reload or a server restart."""
        with self._lock:
            return self._state(token)

    def answer(self, token, position, answer, rt_ms=None, wanted: int | None = None,
               now: float | None = None) -> dict:
        """Record one answer (committed when this returns); the last one finishes the session. `wanted`:
        valid responses per group; given, a session that timed out may go on only while its group has
        room (None: it always may)."""
        answer, rt_ms = validate_answer(answer), validate_rt(rt_ms)
        now = time.time() if now is None else now
        with self._tx():
            sid, g, order, finished, code, n_answered, last_seen = self._session(token)
            if finished is not None:
                raise DuplicateError("this group is already finished; answers cannot be changed")
            if wanted is not None and not self._has_room(sid, g, wanted, now):
                raise ClosedError(f"this session was idle for more than {self.timeout_s / 60:g} minutes (or "
                                  f"{min(self.timeout_s, START_HOLD_S) / 60:g} before its first answer) and its "
                                  "group's places have since been taken by others: thank you for your time")
            position = validate_position(position, n_answered, len(order))
            self.db.execute("INSERT INTO answers VALUES (?, ?, ?, ?, ?, ?)",
                            (sid, position, order[position], answer, rt_ms, now))
            self.db.execute("UPDATE sessions SET last_seen=? WHERE id=?", (now, sid))
            if position == len(order) - 1:
                answers = self._answers(sid)
                reason = exclusion_reason(order, answers, self.design.catch_stable)
                code = "PHYS-" + secrets.token_hex(5).upper()
                self.db.execute("UPDATE sessions SET finished=?, completion_code=?, exclusion=? WHERE id=?",
                                (now, code, reason, sid))
        return {"next": position + 1, "done": code is not None, "completion_code": code}

    def _answers(self, sid: int) -> dict[int, str]:
        return dict(self.db.execute("SELECT position, answer FROM answers WHERE session_id=?", (sid,)))

    # -------------------------------------------------------------- the operator's views

    def progress(self, wanted: int, now: float | None = None) -> list[dict]:
        """Per group: valid (finished, catch trials right), excluded (finished, a catch trial wrong),
        in progress (unfinished, seen within the timeout) and idle (unfinished, timed out) sessions."""
        now = time.time() if now is None else now
        with self._snapshot():
            done, busy = self._loads(now)
            excluded, idle = [0] * len(done), [0] * len(done)
            for g, c in self.db.execute("SELECT group_index, COUNT(*) FROM sessions WHERE exclusion IS NOT NULL "
                                        "GROUP BY group_index"):
                excluded[g] = c
            live, args = self._live(now)
            for g, c in self.db.execute(f"SELECT group_index, COUNT(*) FROM sessions WHERE finished IS NULL "
                                        f"AND NOT ({live}) GROUP BY group_index", args):
                idle[g] = c
        return [{"group": g, "valid": done[g], "excluded": excluded[g], "in_progress": busy[g], "idle": idle[g],
                 "wanted": wanted} for g in range(len(done))]

    def sessions(self) -> list[dict]:
        """Every session with its answers by position (for the export), as of one moment."""
        with self._snapshot():
            rows = self.db.execute("SELECT id, participant_id, group_index, trial_order, finished, completion_code "
                                   "FROM sessions ORDER BY id").fetchall()
            return [{"session": sid, "participant_id": pid, "group": g, "order": json.loads(order),
                     "finished": fin is not None, "finished_at": fin, "completion_code": code,
                     "answers": self._answers(sid)} for sid, pid, g, order, fin, code in rows]


__all__ = ["ResponseStore", "ProtocolError", "SessionError", "DuplicateError"]
