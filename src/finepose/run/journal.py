"""The run journal: one SQLite file per run, written so that a kill at any instant loses nothing.

Durability: WAL mode with ``synchronous=FULL`` (every commit is fsynced before it returns), one
transaction per record, and the order *journal first, then act*: a robot command is committed
as ``sent`` before the robot is told, an instrument count is committed as ``running`` before it
starts. After a kill, whatever is in the file is true; at most the outcome of the very last
action is missing, and :meth:`Journal.recover` marks it ``interrupted`` / ``partial``.

Tables (schema version :data:`SCHEMA_VERSION`, kept in ``PRAGMA user_version``; older files are
brought forward by :data:`MIGRATIONS`, newer ones are refused):

``meta``        key/value: run id, created, finepose version.
``inputs``      name, sha256, content (JSON): plan, scene, run configuration, calibration, software.
``sessions``    one row per process that ran the plan: start, end, how it ended.
``points``      the per-point state: status (pending/done/skipped/failed), attempts,
                completed measurements, reason, result (JSON).
``commands``    every robot command: target, phase, state (sent/done/failed/interrupted).
``instrument``  every instrument measurement: id, state (running/complete/failed/rejected/partial).
``events``      everything else, append-only: pose measurements, servo steps and decisions,
                transitions, gauge checks, errors (kind + JSON).

A second process on the same journal is refused by an exclusive ``flock`` on ``RUN.db.lock``
(released by the kernel when the holder dies, so a killed run never leaves a stale lock).
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import socket
import sqlite3
import time
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import JournalError

__all__ = ["Journal", "SCHEMA_VERSION", "MIGRATIONS", "POINT_STATES", "check_journal", "dumps"]

SCHEMA_VERSION = 1
POINT_STATES = ("pending", "done", "skipped", "failed")
COMMAND_STATES = ("sent", "done", "failed", "interrupted", "cancelled")
INSTRUMENT_STATES = ("running", "complete", "failed", "rejected", "partial")

_SCHEMA_1 = f"""
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE inputs (name TEXT PRIMARY KEY, sha256 TEXT NOT NULL, content TEXT NOT NULL);
CREATE TABLE sessions (
    id INTEGER PRIMARY KEY, started_wall REAL NOT NULL, ended_wall REAL, end_state TEXT,
    pid INTEGER, host TEXT, argv TEXT, version TEXT, message TEXT);
CREATE TABLE points (
    idx INTEGER PRIMARY KEY, plan_order INTEGER NOT NULL,
    status TEXT NOT NULL CHECK (status IN ({",".join(repr(s) for s in POINT_STATES)})),
    attempts INTEGER NOT NULL DEFAULT 0, completed_measurements INTEGER NOT NULL DEFAULT 0,
    reason TEXT, result TEXT, updated_wall REAL);
CREATE TABLE commands (
    id INTEGER PRIMARY KEY, session INTEGER NOT NULL, point INTEGER, attempt INTEGER, phase TEXT,
    kind TEXT NOT NULL, target TEXT NOT NULL, sent_wall REAL NOT NULL, sent_world REAL,
    state TEXT NOT NULL CHECK (state IN ({",".join(repr(s) for s in COMMAND_STATES)})),
    result TEXT, done_wall REAL);
CREATE TABLE instrument (
    id INTEGER PRIMARY KEY, measurement_id TEXT NOT NULL UNIQUE, session INTEGER NOT NULL,
    point INTEGER NOT NULL, attempt INTEGER, duration_s REAL, started_wall REAL NOT NULL, started_world REAL,
    state TEXT NOT NULL CHECK (state IN ({",".join(repr(s) for s in INSTRUMENT_STATES)})),
    result TEXT, ended_wall REAL);
CREATE TABLE events (
    seq INTEGER PRIMARY KEY, session INTEGER, wall REAL NOT NULL, world REAL, point INTEGER,
    attempt INTEGER, kind TEXT NOT NULL, data TEXT);
CREATE INDEX events_point ON events (point, kind);
CREATE INDEX commands_state ON commands (state);
"""

# MIGRATIONS[v] brings a journal from schema v-1 to v (v = 1 creates it).
MIGRATIONS = {1: _SCHEMA_1}


def _default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def dumps(obj) -> str:
    """Compact JSON with NumPy arrays as lists (NaN written as null)."""
    def clean(x):
        if isinstance(x, float) and not np.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        if isinstance(x, np.ndarray):
            return clean(x.tolist())
        if isinstance(x, (np.floating, np.integer, np.bool_)):
            return clean(x.item())
        return x
    return json.dumps(clean(obj), separators=(",", ":"), default=_default)


def sha256_of(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


class Journal:
    """An open run journal. Use :meth:`create` for a new run, :meth:`open` to continue one and
    :meth:`read` for a read-only look (``finepose runs show``).

    Every write is its own committed transaction; a write that fails (disk full, read-only file,
    I/O error) raises :class:`JournalError` with one line, and the caller must not act further.
    """

    def __init__(self, conn: sqlite3.Connection, path: str, *, lock_fd=None, writable: bool = True):
        self.conn = conn
        self.path = path
        self._lock_fd = lock_fd
        self.writable = writable
        self.session: int | None = None
        self.world_time = lambda: None  # set by the run: the world's clock (twin time), s
        self.writes = 0
        self.commit_seconds = 0.0  # wall time spent in commits (benchmarks/run_journal.py)
        self._points_dirty = False
        self._pending: list = []  # (sql, args) committed with the next write, before the next action
        self._kill_at = int(os.environ.get("FINEPOSE_TEST_KILL_AT_WRITE", "0") or 0)

    # ------------------------------------------------------------------ opening
    @staticmethod
    def _lock(path: str):
        if path == ":memory:":
            return None
        lock_path = path + ".lock"
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise JournalError(f"journal {path}: cannot create its lock file ({exc.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            try:
                other = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            except OSError:
                other = "?"
            os.close(fd)
            raise JournalError(f"journal {path} is in use by another run (pid {other}); refusing to start a "
                               "second one on it") from None
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except OSError:
            pass
        return fd

    @staticmethod
    def _connect(path: str) -> sqlite3.Connection:
        conn = sqlite3.connect(path, isolation_level=None, timeout=10.0, check_same_thread=False)
        if path != ":memory:":
            mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if mode.lower() != "wal":
                raise JournalError(f"journal {path}: SQLite refused WAL mode (got {mode})")
        conn.execute("PRAGMA synchronous=FULL")
        conn.execute("PRAGMA foreign_keys=ON")
        return conn

    @classmethod
    def create(cls, path, inputs: dict) -> "Journal":
        """Create a new journal with the run's ``inputs`` ({name: JSON-able}); refuses an existing file."""
        path = str(path)
        if path != ":memory:":
            if Path(path).exists():
                raise JournalError(f"journal {path} already exists; continue it with `finepose run --resume {path}` "
                                   "or choose a new file")
            parent = Path(path).parent
            if not parent.is_dir():
                raise JournalError(f"journal {path}: folder {parent} does not exist")
        fd = cls._lock(path)
        try:
            conn = cls._connect(path)
            j = cls(conn, path, lock_fd=fd)
            with j._txn("create the journal"):
                j._migrate_from(0)
                now = time.time()
                run_id = sha256_of(f"{now}:{os.getpid()}:{path}")[:16]
                conn.executemany("INSERT INTO meta VALUES (?, ?)", [
                    ("run_id", run_id), ("created_wall", repr(now)), ("finepose_version", __version__)])
                for name, content in inputs.items():
                    text = content if isinstance(content, str) else dumps(content)
                    conn.execute("INSERT INTO inputs VALUES (?, ?, ?)", (name, sha256_of(text), text))
        except sqlite3.Error as exc:
            if fd is not None:
                os.close(fd)
            raise JournalError(f"journal {path}: cannot create it ({exc})") from None
        return j

    @classmethod
    def open(cls, path) -> "Journal":
        """Open an existing journal to continue the run (takes the lock, migrates the schema)."""
        path = str(path)
        if not Path(path).is_file():
            raise JournalError(f"journal {path}: no such file")
        fd = cls._lock(path)
        try:
            conn = cls._connect(path)
            j = cls(conn, path, lock_fd=fd)
            j._check_version(migrate=True)
        except sqlite3.DatabaseError as exc:
            os.close(fd)
            raise JournalError(f"journal {path}: not a readable finepose journal ({exc})") from None
        except BaseException:
            os.close(fd)
            raise
        return j

    @classmethod
    def read(cls, path) -> "Journal":
        """Open read-only (no lock: a running journal can be looked at)."""
        path = str(path)
        if not Path(path).is_file():
            raise JournalError(f"journal {path}: no such file")
        try:
            conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, isolation_level=None, timeout=10.0)
            j = cls(conn, path, writable=False)
            j._check_version(migrate=False)
        except sqlite3.DatabaseError as exc:
            raise JournalError(f"journal {path}: not a readable finepose journal ({exc})") from None
        return j

    def _check_version(self, *, migrate: bool) -> None:
        v = self.conn.execute("PRAGMA user_version").fetchone()[0]
        if v == 0 and not self.conn.execute("SELECT 1 FROM sqlite_master WHERE name='meta'").fetchone():
            raise JournalError(f"journal {self.path}: not a finepose journal (no meta table)")
        if v > SCHEMA_VERSION:
            raise JournalError(f"journal {self.path}: written by a newer finepose (schema {v} > {SCHEMA_VERSION}); "
                               "upgrade finepose to continue it")
        if v < SCHEMA_VERSION:
            if not migrate:
                return  # read old files as they are
            with self._txn("migrate the schema"):
                self._migrate_from(v)

    def _migrate_from(self, v: int) -> None:
        for k in range(v + 1, SCHEMA_VERSION + 1):
            for stmt in MIGRATIONS[k].split(";"):
                if stmt.strip():
                    self.conn.execute(stmt)
        self.conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")

    def close(self) -> None:
        try:
            if self.writable and self._pending:
                try:
                    self.flush()
                except JournalError:
                    pass
            self.conn.close()
        finally:
            if self._lock_fd is not None:
                os.close(self._lock_fd)
                self._lock_fd = None

    # ------------------------------------------------------------------ writing
    class _Txn:
        def __init__(self, j, what):
            self.j, self.what = j, what

        def __enter__(self):
            j = self.j
            self.t0 = time.perf_counter()
            try:
                j.conn.execute("BEGIN IMMEDIATE")
                for sql, args in j._pending:  # records waiting for the next commit (see _defer)
                    j.conn.execute(sql, args)
            except sqlite3.Error as exc:
                try:
                    j.conn.execute("ROLLBACK")
                except sqlite3.Error:
                    pass
                raise j._fail(self.what, exc) from None
            return j.conn

        def __exit__(self, et, ev, tb):
            j = self.j
            if et is not None:
                try:
                    j.conn.execute("ROLLBACK")
                except sqlite3.Error:
                    pass
                if isinstance(ev, sqlite3.Error):
                    raise j._fail(self.what, ev) from None
                return False
            j.writes += 1
            if j._kill_at and j.writes == j._kill_at:  # fault injection for the crash test: die mid-write
                import signal
                os.kill(os.getpid(), signal.SIGKILL)
            try:
                j.conn.execute("COMMIT")
                j._pending.clear()
                j._points_dirty = False
                j.commit_seconds += time.perf_counter() - self.t0
            except sqlite3.Error as exc:
                try:
                    j.conn.execute("ROLLBACK")
                except sqlite3.Error:
                    pass
                raise j._fail(self.what, exc) from None
            return False

    def _txn(self, what: str):
        if not self.writable:
            raise JournalError(f"journal {self.path}: opened read-only")
        return Journal._Txn(self, what)

    def _fail(self, what, exc) -> JournalError:
        return JournalError(f"journal {self.path}: cannot write ({exc}) while trying to {what}; stopped before the "
                            f"next motion, everything recorded so far is kept; fix it and run "
                            f"`finepose run --resume {self.path}`")

    def _now(self):
        return time.time(), self.world_time()

    def _defer(self, sql: str, args) -> None:
        """Queue a record for the next commit. Every physical action (a robot command, an
        instrument start) and every point outcome commits, so a queued record is durable before
        anything acts on it; a kill loses at most records no action has followed yet."""
        if not self.writable:
            raise JournalError(f"journal {self.path}: opened read-only")
        self._pending.append((sql, args))

    def flush(self) -> None:
        """Commit the queued records now."""
        if self._pending:
            with self._txn("record the last measurements"):
                pass

    def event(self, kind: str, *, point=None, attempt=None, commit: bool = False, **data) -> None:
        """Append an event: queued for the next commit (before the next physical action), or
        committed now with ``commit=True``."""
        wall, world = self._now()
        self._defer("INSERT INTO events (session, wall, world, point, attempt, kind, data) VALUES (?,?,?,?,?,?,?)",
                    (self.session, wall, world, point, attempt, kind, dumps(data)))
        if commit:
            self.flush()

    def events(self, kind=None, point=None) -> list[dict]:
        q, args = "SELECT seq, session, wall, world, point, attempt, kind, data FROM events", []
        cond = []
        if kind is not None:
            cond.append("kind = ?")
            args.append(kind)
        if point is not None:
            cond.append("point = ?")
            args.append(point)
        if cond:
            q += " WHERE " + " AND ".join(cond)
        rows = self.conn.execute(q + " ORDER BY seq", args).fetchall()
        return [{"seq": r[0], "session": r[1], "wall": r[2], "world": r[3], "point": r[4], "attempt": r[5],
                 "kind": r[6], "data": json.loads(r[7]) if r[7] else {}} for r in rows]

    # sessions
    def begin_session(self, argv=None) -> int:
        wall = time.time()
        with self._txn("start a session") as c:
            cur = c.execute("INSERT INTO sessions (started_wall, pid, host, argv, version) VALUES (?,?,?,?,?)",
                            (wall, os.getpid(), socket.gethostname(), dumps(list(argv or [])), __version__))
        self.session = int(cur.lastrowid)
        return self.session

    def end_session(self, state: str, message: str = "") -> None:
        with self._txn("end the session") as c:
            c.execute("UPDATE sessions SET ended_wall = ?, end_state = ?, message = ? WHERE id = ?",
                      (time.time(), state, message, self.session))

    def recover(self) -> dict:
        """After a kill: close earlier sessions that never ended, mark their commands
        ``interrupted`` and running instrument measurements ``partial``; returns the counts."""
        with self._txn("recover after an interrupted session") as c:
            s = c.execute("UPDATE sessions SET ended_wall = started_wall, end_state = 'killed' "
                          "WHERE ended_wall IS NULL AND id != ?", (self.session or -1,)).rowcount
            k = c.execute("UPDATE commands SET state = 'interrupted', done_wall = ? WHERE state = 'sent'",
                          (time.time(),)).rowcount
            m = c.execute("UPDATE instrument SET state = 'partial', ended_wall = ? WHERE state = 'running'",
                          (time.time(),)).rowcount
            c.execute("INSERT INTO events (session, wall, world, kind, data) VALUES (?,?,?,?,?)",
                      (self.session, time.time(), None, "recover",
                       dumps({"sessions_killed": s, "commands_interrupted": k, "measurements_partial": m})))
        return {"sessions_killed": s, "commands_interrupted": k, "measurements_partial": m}

    # inputs
    def inputs(self) -> dict:
        return {r[0]: {"sha256": r[1], "content": r[2]} for r in self.conn.execute("SELECT * FROM inputs")}

    def input(self, name: str):
        row = self.conn.execute("SELECT content FROM inputs WHERE name = ?", (name,)).fetchone()
        return None if row is None else json.loads(row[0])

    def set_input(self, name: str, content) -> None:
        text = content if isinstance(content, str) else dumps(content)
        with self._txn(f"record the input {name}") as c:
            c.execute("INSERT OR REPLACE INTO inputs VALUES (?, ?, ?)", (name, sha256_of(text), text))

    def meta(self) -> dict:
        return dict(self.conn.execute("SELECT key, value FROM meta").fetchall())

    # commands
    def command_sent(self, kind: str, target, *, point=None, attempt=None, phase=None) -> int:
        """Record a robot command *before* it is sent; returns its id."""
        return self.commands_sent(kind, [target], point=point, attempt=attempt, phase=phase)[0]

    def commands_sent(self, kind: str, targets, *, point=None, attempt=None, phase=None) -> list[int]:
        """Record a sequence of commands that will be sent one after the other (a route, an
        approach and its target) in one commit, before the first is sent; returns their ids.
        Commands of the sequence that end up not being sent are marked ``cancelled``. ``phase`` is
        one phase for all, or a list with one per target."""
        wall, world = self._now()
        targets = list(targets)
        phases = list(phase) if isinstance(phase, (list, tuple)) else [phase] * len(targets)
        ids = []
        with self._txn(f"record the robot command {kind}") as c:
            for target, ph in zip(targets, phases):
                cur = c.execute("INSERT INTO commands (session, point, attempt, phase, kind, target, sent_wall, "
                                "sent_world, state) VALUES (?,?,?,?,?,?,?,?, 'sent')",
                                (self.session, point, attempt, ph, kind, dumps(target), wall, world))
                ids.append(int(cur.lastrowid))
        return ids

    def command_done(self, cid: int, state: str, result=None) -> None:
        """A command's outcome: queued, committed with the next write (a kill before that leaves
        the command ``sent``, which the next session marks ``interrupted``)."""
        self._defer("UPDATE commands SET state = ?, result = ?, done_wall = ? WHERE id = ?",
                    (state, dumps(result), time.time(), cid))

    # points
    def init_points(self, rows) -> None:
        """rows: (index, plan_order, status, reason) for every plan point."""
        with self._txn("record the plan's points") as c:
            c.executemany("INSERT INTO points (idx, plan_order, status, reason, updated_wall) VALUES (?,?,?,?,?)",
                          [(i, o, s, r, time.time()) for i, o, s, r in rows])

    def points(self) -> list[dict]:
        if self._points_dirty:
            self.flush()
        rows = self.conn.execute("SELECT idx, plan_order, status, attempts, completed_measurements, reason, result "
                                 "FROM points ORDER BY plan_order").fetchall()
        return [{"index": r[0], "plan_order": r[1], "status": r[2], "attempts": r[3], "completed_measurements": r[4],
                 "reason": r[5], "result": json.loads(r[6]) if r[6] else None} for r in rows]

    def point_row(self, index: int) -> dict:
        for p in self.points():
            if p["index"] == index:
                return p
        raise JournalError(f"journal {self.path}: no point {index}")

    def begin_attempt(self, index: int) -> int:
        """Count a new positioning attempt at ``index`` (queued: committed with the attempt's
        first robot command); returns the attempt number."""
        n = self.point_row(index)["attempts"] + 1
        wall, world = self._now()
        self._defer("UPDATE points SET attempts = ?, updated_wall = ? WHERE idx = ?", (n, wall, index))
        self._defer("INSERT INTO events (session, wall, world, point, attempt, kind, data) VALUES (?,?,?,?,?,?,?)",
                    (self.session, wall, world, index, n, "attempt", "{}"))
        self._points_dirty = True
        return n

    def finish_point(self, index: int, status: str, *, reason=None, result=None, measurement_id=None,
                     attempt=None) -> None:
        """Record a point's outcome; for ``done`` the instrument measurement is marked complete in
        the same transaction (so a point is either done with exactly one complete measurement, or not)."""
        if status not in POINT_STATES:
            raise JournalError(f"unknown point status {status!r}")
        wall, world = self._now()
        with self._txn(f"record the outcome of point {index}") as c:
            if measurement_id is not None:
                c.execute("UPDATE instrument SET state = 'complete', ended_wall = ? WHERE measurement_id = ?",
                          (wall, measurement_id))
            done = 1 if status == "done" else 0
            c.execute("UPDATE points SET status = ?, reason = ?, result = ?, completed_measurements = "
                      "completed_measurements + ?, updated_wall = ? WHERE idx = ?",
                      (status, reason, dumps(result) if result is not None else None, done, wall, index))
            c.execute("INSERT INTO events (session, wall, world, point, attempt, kind, data) VALUES (?,?,?,?,?,?,?)",
                      (self.session, wall, world, index, attempt, "point_" + status, dumps({"reason": reason})))

    def revise_results(self, results: dict) -> None:
        """Replace done points' results (``{index: result}``, one transaction): a re-evaluation of
        their budget (:meth:`finepose.run.runner._Run.revise_results`); status and counts unchanged."""
        wall, _ = self._now()
        with self._txn("record the revised results") as c:
            c.executemany("UPDATE points SET result = ?, updated_wall = ? WHERE idx = ? AND status = 'done'",
                          [(dumps(r), wall, i) for i, r in results.items()])

    # instrument
    def instrument_started(self, measurement_id: str, *, point: int, attempt: int, duration_s: float) -> None:
        wall, world = self._now()
        with self._txn(f"record the start of measurement {measurement_id}") as c:
            c.execute("INSERT INTO instrument (measurement_id, session, point, attempt, duration_s, started_wall, "
                      "started_world, state) VALUES (?,?,?,?,?,?,?, 'running')",
                      (measurement_id, self.session, point, attempt, duration_s, wall, world))

    def instrument_ended(self, measurement_id: str, state: str, result=None) -> None:
        """End of an instrument measurement (queued like :meth:`command_done`)."""
        self._defer("UPDATE instrument SET state = ?, result = ?, ended_wall = ? WHERE measurement_id = ?",
                    (state, dumps(result), time.time(), measurement_id))

    def instrument_rows(self, point=None) -> list[dict]:
        q = "SELECT measurement_id, session, point, attempt, duration_s, state, result FROM instrument"
        rows = self.conn.execute(q + (" WHERE point = ?" if point is not None else "") + " ORDER BY id",
                                 (point,) if point is not None else ()).fetchall()
        return [{"measurement_id": r[0], "session": r[1], "point": r[2], "attempt": r[3], "duration_s": r[4],
                 "state": r[5], "result": json.loads(r[6]) if r[6] else None} for r in rows]

    def sessions(self) -> list[dict]:
        rows = self.conn.execute("SELECT id, started_wall, ended_wall, end_state, pid, message FROM sessions "
                                 "ORDER BY id").fetchall()
        return [{"id": r[0], "started_wall": r[1], "ended_wall": r[2], "end_state": r[3], "pid": r[4],
                 "message": r[5]} for r in rows]


_MOVE_DECISIONS = ("correct", "restart")


def _check_steps(c) -> list[str]:
    """The servo-step part of :func:`check_journal` (see there)."""
    problems = []
    attempts = {(r[0], r[1], r[2]) for r in c.execute(
        "SELECT session, point, attempt FROM events WHERE kind = 'attempt'")}
    runs: dict = {}
    for seq, sess, wall, point, attempt, data in c.execute(
            "SELECT seq, session, wall, point, attempt, data FROM events WHERE kind = 'servo_step' ORDER BY seq"):
        d = json.loads(data) if data else {}
        runs.setdefault((sess, point, attempt), []).append((seq, wall, d.get("index"), str(d.get("decision", ""))))
    for key, steps in runs.items():
        sess, point, attempt = key
        if key not in attempts:
            problems.append(f"servo steps of point {point} attempt {attempt} (session {sess}) belong to no "
                            "recorded attempt")
        # one attempt may hold several servo runs (a re-measurement after lost tracking): each starts at 0
        expect = 0
        for _, _, index, _ in steps:
            if index == 0:
                expect = 0
            if index != expect:
                problems.append(f"servo steps of point {point} attempt {attempt} (session {sess}): step {index} "
                                f"where {expect} was expected (a step is missing)")
                break
            expect += 1
    # corrective moves: commands of phase servo, grouped by the commit that journaled them
    groups: dict = {}
    for cid, sess, point, attempt, wall in c.execute(
            "SELECT id, session, point, attempt, sent_wall FROM commands WHERE phase = 'servo' AND state != 'cancelled' "
            "ORDER BY id"):
        g = groups.setdefault((sess, point, attempt), [])
        if not g or g[-1] != wall:
            g.append(wall)
    for key, walls in groups.items():
        decided = [w for _, w, _, dec in runs.get(key, []) if dec.startswith(_MOVE_DECISIONS)]
        for k, sent in enumerate(walls[1:], start=1):
            n = sum(1 for w in decided if w <= sent)
            if n < k:
                problems.append(f"point {key[1]} attempt {key[2]} (session {key[0]}): servo move {k} was sent with "
                                f"only {n} corrective decision(s) journaled before it")
                break
    return problems


def check_journal(path) -> list[str]:
    """The project's consistency check of a journal; returns the problems found (empty: consistent).

    * SQLite's ``PRAGMA integrity_check`` is ``ok``;
    * every robot command has its outcome, or is marked interrupted (a ``sent`` command is allowed
      only in the last session, if that session never ended: a run killed and not yet resumed);
    * every instrument measurement ended, or is marked partial (same exception);
    * a ``done`` point has exactly one complete measurement and ``completed_measurements == 1``;
      no other point has a complete measurement; attempts ≥ 1 for done and failed points;
    * every event, command and measurement belongs to a recorded session;
    * servo steps: the steps of one servo run (session, point, attempt) are numbered 0, 1, 2, …
      without gaps and belong to an attempt the journal recorded; every corrective servo move that
      was sent is preceded in the journal by the step whose decision ordered it (the k-th move after
      the servo's first has at least k ``correct``/``restart`` decisions journaled before it).
    """
    j = Journal.read(path)
    try:
        c = j.conn
        problems = []
        ic = [r[0] for r in c.execute("PRAGMA integrity_check").fetchall()]
        if ic != ["ok"]:
            problems.append("integrity_check: " + "; ".join(ic[:3]))
        sessions = j.sessions()
        last = sessions[-1] if sessions else None
        open_last = last is not None and last["ended_wall"] is None
        for cid, sess in c.execute("SELECT id, session FROM commands WHERE state = 'sent'"):
            if not (open_last and sess == last["id"]):
                problems.append(f"command {cid} (session {sess}) has no outcome and is not marked interrupted")
        for mid, sess in c.execute("SELECT measurement_id, session FROM instrument WHERE state = 'running'"):
            if not (open_last and sess == last["id"]):
                problems.append(f"measurement {mid} (session {sess}) never ended and is not marked partial")
        complete = {}
        for (p,) in c.execute("SELECT point FROM instrument WHERE state = 'complete'"):
            complete[p] = complete.get(p, 0) + 1
        for p in j.points():
            n = complete.get(p["index"], 0)
            if p["status"] == "done":
                if n != 1 or p["completed_measurements"] != 1:
                    problems.append(f"point {p['index']} is done with {n} complete measurement(s), "
                                    f"completed_measurements {p['completed_measurements']}")
                if p["result"] is None:
                    problems.append(f"point {p['index']} is done without a result")
            elif n or p["completed_measurements"]:
                problems.append(f"point {p['index']} is {p['status']} but has {n} complete measurement(s)")
            if p["status"] in ("done", "failed") and p["attempts"] < 1:
                problems.append(f"point {p['index']} is {p['status']} after {p['attempts']} attempts")
        problems += _check_steps(c)
        ids = {s["id"] for s in sessions}
        for table in ("events", "commands", "instrument"):
            bad = [r[0] for r in c.execute(f"SELECT DISTINCT session FROM {table}") if r[0] is not None and r[0] not in ids]
            if bad:
                problems.append(f"{table} refer to unknown session(s) {bad}")
        return problems
    finally:
        j.close()
