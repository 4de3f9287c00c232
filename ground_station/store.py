"""Persistence of the ground station: one SQLite database in WAL mode.

Tables: missions, detections (with their JPEG crops), persons, events (the audit log and the
bus's events) and tracks (down-sampled vehicle positions). Every write method commits before it
returns, so whatever the API acknowledged (it answers only after the commit) survives a killed
process; with synchronous=FULL it survives power loss too.

An unusable database (disk full, read-only, size cap `db_max_bytes` reached, path not
writable) never kills the service: the failing call raises StoreUnavailable with a message
saying what is wrong (the API turns it into 503), and an unopenable database is retried
every `db_retry_s` while the live relay keeps working.
"""
from __future__ import annotations

import json
import logging
import sqlite3
import threading
import time
from pathlib import Path

log = logging.getLogger("sar.ground_station.store")

SCHEMA = """
CREATE TABLE IF NOT EXISTS missions (
    id TEXT PRIMARY KEY, created REAL NOT NULL, created_by TEXT NOT NULL, name TEXT NOT NULL,
    definition TEXT NOT NULL, summary TEXT NOT NULL, state TEXT NOT NULL DEFAULT 'created');
CREATE TABLE IF NOT EXISTS detections (
    id INTEGER PRIMARY KEY AUTOINCREMENT, vehicle TEXT NOT NULL, frame_id INTEGER NOT NULL,
    stamp REAL NOT NULL, received REAL NOT NULL, label TEXT NOT NULL, score REAL NOT NULL,
    box TEXT NOT NULL, x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL, cov TEXT NOT NULL,
    crop BLOB, review TEXT NOT NULL DEFAULT 'unreviewed', reviewed_by TEXT, reviewed_at REAL,
    note TEXT);
CREATE INDEX IF NOT EXISTS detections_vehicle ON detections(vehicle, stamp);
CREATE TABLE IF NOT EXISTS persons (
    key TEXT PRIMARY KEY, person_id TEXT NOT NULL, vehicle TEXT NOT NULL, x REAL, y REAL,
    z REAL, cov TEXT, lat REAL, lon REAL, n_detections INTEGER, n_frames INTEGER, score REAL,
    first_seen REAL, received REAL NOT NULL, crop BLOB, verified INTEGER NOT NULL DEFAULT 0,
    review TEXT NOT NULL DEFAULT 'unreviewed', reviewed_by TEXT, reviewed_at REAL, note TEXT);
CREATE TABLE IF NOT EXISTS person_aliases (
    alias TEXT PRIMARY KEY, key TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY AUTOINCREMENT, wall REAL NOT NULL, stamp REAL NOT NULL,
    level TEXT NOT NULL, source TEXT NOT NULL, actor TEXT NOT NULL, action TEXT NOT NULL,
    vehicle TEXT NOT NULL, command_id TEXT NOT NULL, accepted INTEGER NOT NULL,
    text TEXT NOT NULL, detail TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS tracks (
    id INTEGER PRIMARY KEY AUTOINCREMENT, vehicle TEXT NOT NULL, stamp REAL NOT NULL,
    x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL);
CREATE INDEX IF NOT EXISTS tracks_vehicle ON tracks(vehicle, id);
CREATE TABLE IF NOT EXISTS mosaic_tiles (
    mission_id TEXT NOT NULL, z INTEGER NOT NULL, x INTEGER NOT NULL, y INTEGER NOT NULL,
    media TEXT NOT NULL, data BLOB NOT NULL, mask BLOB NOT NULL, updated REAL NOT NULL,
    PRIMARY KEY (mission_id, z, x, y));
"""

DETECTION_COLS = ("id", "vehicle", "frame_id", "stamp", "received", "label", "score", "box",
                  "x", "y", "z", "cov", "review", "reviewed_by", "reviewed_at", "note",
                  "mission_id")
EVENT_COLS = ("id", "wall", "stamp", "level", "source", "actor", "action", "vehicle",
              "command_id", "accepted", "text", "detail")
PERSON_COLS = ("person_id", "vehicle", "x", "y", "z", "cov", "lat", "lon", "n_detections",
               "n_frames", "score", "first_seen", "received", "verified", "review",
               "reviewed_by", "reviewed_at", "note", "mission_id")
# columns added after the first release: (name, declaration) for ALTER TABLE on old databases
PERSON_MIGRATIONS = (("verified", "INTEGER NOT NULL DEFAULT 0"),
                     ("review", "TEXT NOT NULL DEFAULT 'unreviewed'"), ("reviewed_by", "TEXT"),
                     ("reviewed_at", "REAL"), ("note", "TEXT"))
# the mission a row belongs to (per-mission picture of the page), and when a mission was last
# loaded or started: (table, column, declaration)
MISSION_MIGRATIONS = (("persons", "mission_id", "TEXT"), ("detections", "mission_id", "TEXT"),
                      ("tracks", "mission_id", "TEXT"), ("missions", "started", "REAL"))
# What arrives belongs to the mission loaded or started last, else (none ever was) to the one
# created last: one planner flies one mission at a time.
CURRENT_MISSION = ("(SELECT id FROM missions ORDER BY started IS NULL, started DESC, "
                   "created DESC LIMIT 1)")


class StoreUnavailable(RuntimeError):
    """The database cannot take this write (or read): the message says why."""


def _explain(exc: sqlite3.Error, path: str) -> str:
    text = str(exc)
    if "full" in text:
        return f"database {path} is full (disk full or ground_station.db_max_bytes reached): {text}"
    if "readonly" in text or "read-only" in text:
        return f"database {path} is read-only: {text}"
    return f"database {path} unusable: {text}"


class Store:
    def __init__(self, path: str, synchronous: str = "FULL", max_bytes: int = 0,
                 retry_s: float = 5.0):
        self.path, self.synchronous, self.max_bytes, self.retry_s = path, synchronous, max_bytes, retry_s
        self._lock = threading.RLock()
        self._db: sqlite3.Connection | None = None
        self.error: str = ""
        self._next_try = 0.0
        self.failures = 0
        self._open()

    # ------------------------------------------------------------------ connection
    def _open(self) -> bool:
        try:
            if self.path != ":memory:":
                Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            db = sqlite3.connect(self.path, check_same_thread=False, timeout=5.0,
                                 isolation_level=None)
            db.execute("PRAGMA journal_mode=WAL")
            db.execute(f"PRAGMA synchronous={self.synchronous}")
            if self.max_bytes:
                page = db.execute("PRAGMA page_size").fetchone()[0]
                db.execute(f"PRAGMA max_page_count={max(self.max_bytes // page, 16)}")
            db.executescript(SCHEMA)
            cols = {r[1] for r in db.execute("PRAGMA table_info(persons)")}
            for name, decl in PERSON_MIGRATIONS:   # a database from an earlier version
                if name not in cols:
                    db.execute(f"ALTER TABLE persons ADD COLUMN {name} {decl}")
            for table, name, decl in MISSION_MIGRATIONS:
                if name not in {r[1] for r in db.execute(f"PRAGMA table_info({table})")}:
                    db.execute(f"ALTER TABLE {table} ADD COLUMN {name} {decl}")
                    if table in ("persons", "detections"):
                        # an older database: a row is the mission's created last before it
                        db.execute(f"UPDATE {table} SET mission_id = (SELECT id FROM missions "
                                   f"WHERE created <= {table}.received ORDER BY created DESC "
                                   "LIMIT 1)")
            db.execute("CREATE INDEX IF NOT EXISTS detections_mission ON detections(mission_id)")
            db.execute("CREATE INDEX IF NOT EXISTS tracks_mission ON tracks(mission_id, id)")
        except (sqlite3.Error, OSError) as exc:
            self.error = (_explain(exc, self.path) if isinstance(exc, sqlite3.Error)
                          else f"database {self.path} cannot be created: {exc}")
            self._next_try = time.monotonic() + self.retry_s
            log.error("%s (retrying every %gs)", self.error, self.retry_s)
            return False
        self._db, self.error = db, ""
        return True

    @property
    def available(self) -> bool:
        return self._db is not None

    def _conn(self) -> sqlite3.Connection:
        if self._db is None:
            if time.monotonic() < self._next_try or not self._open():
                raise StoreUnavailable(self.error or f"database {self.path} not open")
        return self._db

    def _write(self, fn):
        """Run fn(conn) in one transaction; commit before returning its result."""
        with self._lock:
            db = self._conn()
            try:
                db.execute("BEGIN IMMEDIATE")
                out = fn(db)
                db.execute("COMMIT")
                return out
            except sqlite3.Error as exc:
                try:
                    db.execute("ROLLBACK")
                except sqlite3.Error:
                    pass
                self.failures += 1
                raise StoreUnavailable(_explain(exc, self.path)) from None

    def _read(self, sql: str, args=()) -> list[sqlite3.Row]:
        with self._lock:
            db = self._conn()
            try:
                cur = db.execute(sql, args)
                return cur.fetchall()
            except sqlite3.Error as exc:
                raise StoreUnavailable(_explain(exc, self.path)) from None

    def close(self) -> None:
        with self._lock:
            if self._db is not None:
                self._db.close()
                self._db = None

    # ------------------------------------------------------------------ missions
    def add_mission(self, mission_id: str, created_by: str, name: str, definition: dict,
                    summary: dict) -> dict:
        now = time.time()
        self._write(lambda db: db.execute(
            "INSERT INTO missions (id, created, created_by, name, definition, summary) "
            "VALUES (?, ?, ?, ?, ?, ?)",
            (mission_id, now, created_by, name, json.dumps(definition), json.dumps(summary))))
        return self.get_mission(mission_id)

    def set_mission_state(self, mission_id: str, state: str) -> None:
        """A mission loaded or started becomes the current one: what arrives from now on
        is its."""
        if state in ("loaded", "started"):
            self._write(lambda db: db.execute(
                "UPDATE missions SET state=?, started=? WHERE id=?",
                (state, time.time(), mission_id)))
        else:
            self._write(lambda db: db.execute("UPDATE missions SET state=? WHERE id=?",
                                              (state, mission_id)))

    def current_mission(self) -> str | None:
        """The mission what arrives now is filed under (None: no mission yet)."""
        rows = self._read("SELECT " + CURRENT_MISSION)
        return rows[0][0] if rows else None

    @staticmethod
    def _mission_row(r) -> dict:
        return {"id": r[0], "created": r[1], "created_by": r[2], "name": r[3],
                "definition": json.loads(r[4]), "summary": json.loads(r[5]), "state": r[6],
                "started": r[7]}

    def get_mission(self, mission_id: str) -> dict | None:
        rows = self._read("SELECT id, created, created_by, name, definition, summary, state, "
                          "started FROM missions WHERE id=?", (mission_id,))
        return self._mission_row(rows[0]) if rows else None

    def list_missions(self) -> list[dict]:
        rows = self._read("SELECT id, created, created_by, name, definition, summary, state, "
                          "started FROM missions ORDER BY created")
        return [self._mission_row(r) for r in rows]

    # ------------------------------------------------------------------ detections
    def add_detections(self, rows: list[tuple]) -> list[int]:
        """rows: (vehicle, frame_id, stamp, received, label, score, box, x, y, z, cov, crop)."""
        def go(db):
            ids = []
            for r in rows:
                cur = db.execute(
                    "INSERT INTO detections (vehicle, frame_id, stamp, received, label, score, "
                    "box, x, y, z, cov, crop, mission_id) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,"
                    f"{CURRENT_MISSION})", r)
                ids.append(cur.lastrowid)
            return ids
        return self._write(go)

    def list_detections(self, vehicle: str | None = None, min_score: float | None = None,
                        review: str | None = None, since: float | None = None,
                        until: float | None = None, after_id: int | None = None,
                        limit: int = 100, offset: int = 0,
                        mission_id: str | None = None) -> list[dict]:
        where, args = [], []
        for cond, val in (("vehicle = ?", vehicle), ("score >= ?", min_score),
                          ("review = ?", review), ("stamp >= ?", since), ("stamp <= ?", until),
                          ("id > ?", after_id), ("mission_id = ?", mission_id)):
            if val is not None:
                where.append(cond)
                args.append(val)
        sql = (f"SELECT {', '.join(DETECTION_COLS)}, crop IS NOT NULL FROM detections"
               + (" WHERE " + " AND ".join(where) if where else "")
               + " ORDER BY id DESC LIMIT ? OFFSET ?")
        return [self._detection_row(r) for r in self._read(sql, (*args, limit, offset))]

    @staticmethod
    def _detection_row(r) -> dict:
        d = dict(zip(DETECTION_COLS, r))
        d["box_xyxy_px"] = json.loads(d.pop("box"))
        d["cov_xy"] = json.loads(d.pop("cov"))
        d["world_pos"] = [d.pop("x"), d.pop("y"), d.pop("z")]
        d["has_crop"] = bool(r[len(DETECTION_COLS)])
        return d

    def get_detection(self, det_id: int) -> dict | None:
        rows = self._read(f"SELECT {', '.join(DETECTION_COLS)}, crop IS NOT NULL FROM detections"
                          " WHERE id=?", (det_id,))
        return self._detection_row(rows[0]) if rows else None

    def detection_crop(self, det_id: int) -> bytes | None:
        rows = self._read("SELECT crop FROM detections WHERE id=?", (det_id,))
        return rows[0][0] if rows and rows[0][0] else None

    def review_detection(self, det_id: int, verdict: str, who: str, note: str) -> bool:
        def go(db):
            return db.execute("UPDATE detections SET review=?, reviewed_by=?, reviewed_at=?, "
                              "note=? WHERE id=?",
                              (verdict, who, time.time(), note, det_id)).rowcount
        return bool(self._write(go))

    def count(self, table: str) -> int:
        if table not in ("missions", "detections", "persons", "events", "tracks", "mosaic_tiles"):
            raise ValueError(f"no table {table!r}")
        return self._read(f"SELECT COUNT(*) FROM {table}")[0][0]

    # ------------------------------------------------------------------ persons
    def upsert_person(self, vehicle: str, p, merge_radius_m: float = 3.0) -> str:
        """Store a confirmed person; returns the key of the row it went to. A report under a
        new id within merge_radius_m of a stored person (a restarted detector re-finding it,
        or a second vehicle confirming it from the next lane) is merged into that person
        (its key kept as an alias), not listed twice: the position and counts of whichever
        report has more detections, the best score and its crop."""
        key = f"{vehicle}/{p.person_id}"
        pos = [float(v) for v in p.world_pos[:3]]
        vals = (json.dumps(p.cov_xy), _finite(p.lat), _finite(p.lon), p.n_detections,
                p.n_frames, p.score, p.crop_jpeg or None)

        def go(db) -> str:
            row = db.execute("SELECT key FROM person_aliases WHERE alias=?", (key,)).fetchone()
            target = row[0] if row else None
            if target is None and not db.execute("SELECT 1 FROM persons WHERE key=?",
                                                 (key,)).fetchone():
                # merged with a person of the same mission only: another mission's find at
                # the same spot is that mission's
                near = db.execute(
                    "SELECT key, (x-?)*(x-?)+(y-?)*(y-?) AS d2 FROM persons WHERE mission_id "
                    f"IS {CURRENT_MISSION} ORDER BY d2 LIMIT 1",
                    (pos[0], pos[0], pos[1], pos[1])).fetchone()
                if near is not None and near[1] <= merge_radius_m ** 2:
                    target = near[0]
                    db.execute("INSERT INTO person_aliases (alias, key) VALUES (?, ?)",
                               (key, target))
            if target is not None:     # a merged report: take what it improves
                db.execute(
                    "UPDATE persons SET"
                    " x=CASE WHEN ?>=n_detections THEN ? ELSE x END,"
                    " y=CASE WHEN ?>=n_detections THEN ? ELSE y END,"
                    " z=CASE WHEN ?>=n_detections THEN ? ELSE z END,"
                    " cov=CASE WHEN ?>=n_detections THEN ? ELSE cov END,"
                    " lat=CASE WHEN ?>=n_detections THEN ? ELSE lat END,"
                    " lon=CASE WHEN ?>=n_detections THEN ? ELSE lon END,"
                    " n_frames=MAX(n_frames, ?),"
                    " crop=CASE WHEN ?>score AND ? IS NOT NULL THEN ? ELSE crop END,"
                    " score=MAX(score, ?), n_detections=MAX(n_detections, ?),"
                    " verified=MAX(verified, ?) WHERE key=?",
                    (vals[3], pos[0], vals[3], pos[1], vals[3], pos[2], vals[3], vals[0],
                     vals[3], vals[1], vals[3], vals[2], vals[4], vals[5], vals[6], vals[6],
                     vals[5], vals[3], int(bool(p.verified)), target))
                return target
            db.execute(
                "INSERT INTO persons (key, person_id, vehicle, x, y, z, cov, lat, lon,"
                " n_detections, n_frames, score, first_seen, received, crop, verified,"
                f" mission_id) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,{CURRENT_MISSION})"
                " ON CONFLICT(key) DO UPDATE SET x=excluded.x, y=excluded.y, z=excluded.z,"
                " cov=excluded.cov, lat=excluded.lat, lon=excluded.lon,"
                " n_detections=excluded.n_detections, n_frames=excluded.n_frames,"
                " score=excluded.score, crop=COALESCE(excluded.crop, persons.crop),"
                " verified=MAX(persons.verified, excluded.verified)",
                (key, p.person_id, vehicle, *pos, vals[0], vals[1], vals[2], vals[3], vals[4],
                 vals[5], p.first_seen, time.time(), vals[6], int(bool(p.verified))))
            return key
        return self._write(go)

    def list_persons(self, mission_id: str | None = None) -> list[dict]:
        """Every person (one row per person: reports merged into it are its aliases), or
        those of one mission."""
        rows = self._read(f"SELECT {', '.join(PERSON_COLS)}, crop IS NOT NULL FROM persons "
                          + ("WHERE mission_id = ? " if mission_id is not None else "")
                          + "ORDER BY received", (mission_id,) if mission_id is not None else ())
        aliases: dict[str, list[str]] = {}
        for alias, key in self._read("SELECT alias, key FROM person_aliases ORDER BY rowid"):
            aliases.setdefault(key, []).append(alias)
        out = []
        for r in rows:
            d = dict(zip(PERSON_COLS, r))
            d["world_pos"] = [d.pop("x"), d.pop("y"), d.pop("z")]
            d["cov_xy"] = json.loads(d.pop("cov") or "[]")
            d["has_crop"] = bool(r[len(PERSON_COLS)])
            d["verified"] = bool(d["verified"])
            d["merged"] = aliases.get(f"{d['vehicle']}/{d['person_id']}", [])
            out.append(d)
        return out

    def person_key(self, vehicle: str, person_id: str) -> str | None:
        """The stored row a person id (or an id merged into another) lives in."""
        key = f"{vehicle}/{person_id}"
        rows = self._read("SELECT key FROM persons WHERE key=COALESCE("
                          "(SELECT key FROM person_aliases WHERE alias=?), ?)", (key, key))
        return rows[0][0] if rows else None

    def review_person(self, key: str, verdict: str, who: str, note: str) -> bool:
        return self._write(lambda db: db.execute(
            "UPDATE persons SET review=?, reviewed_by=?, reviewed_at=?, note=? WHERE key=?",
            (verdict, who, time.time(), note, key)).rowcount > 0)

    def get_person(self, key: str) -> dict | None:
        return next((q for q in self.list_persons() if f"{q['vehicle']}/{q['person_id']}" == key),
                    None)

    def person_crop(self, vehicle: str, person_id: str) -> bytes | None:
        key = f"{vehicle}/{person_id}"
        rows = self._read("SELECT crop FROM persons WHERE key=COALESCE("
                          "(SELECT key FROM person_aliases WHERE alias=?), ?)", (key, key))
        return rows[0][0] if rows and rows[0][0] else None

    # ------------------------------------------------------------------ mosaic tiles
    def get_tile(self, mission_id: str, z: int, x: int, y: int):
        rows = self._read("SELECT media, data, mask FROM mosaic_tiles WHERE mission_id=? AND "
                          "z=? AND x=? AND y=?", (mission_id, z, x, y))
        return tuple(rows[0]) if rows else None

    def put_tiles(self, mission_id: str, rows: list[tuple]) -> None:
        now = time.time()
        self._write(lambda db: db.executemany(
            "INSERT OR REPLACE INTO mosaic_tiles (mission_id, z, x, y, media, data, mask, "
            "updated) VALUES (?,?,?,?,?,?,?,?)",
            [(mission_id, z, x, y, media, data, mask, now) for z, x, y, media, data, mask in rows]))

    def prune_mosaics(self, keep: int, current: str) -> int:
        """Delete the tiles of all but the `keep` newest mosaics (and `current`); returns the
        number of missions whose tiles went."""
        older = [m["mission_id"] for m in self.mosaic_missions() if m["mission_id"] != current]
        drop = older[max(keep - 1, 0):]
        if drop:
            self._write(lambda db: db.executemany(
                "DELETE FROM mosaic_tiles WHERE mission_id=?", [(m,) for m in drop]))
        return len(drop)

    def mosaic_missions(self) -> list[dict]:
        """Missions with mosaic tiles, newest first: id, zoom range, tiles, last update."""
        rows = self._read("SELECT mission_id, MIN(z), MAX(z), COUNT(*), MAX(updated) FROM "
                          "mosaic_tiles GROUP BY mission_id ORDER BY MAX(updated) DESC")
        return [{"mission_id": r[0], "min_zoom": r[1], "max_zoom": r[2], "tiles": r[3],
                 "updated": r[4]} for r in rows]

    # ------------------------------------------------------------------ events
    def add_event(self, *, level: str, source: str, actor: str, action: str, text: str,
                  vehicle: str = "", command_id: str = "", accepted: bool = True,
                  stamp: float = 0.0, detail: dict | None = None) -> dict:
        now = time.time()
        row = (now, stamp, level, source, actor, action, vehicle, command_id, int(accepted),
               text, json.dumps(detail or {}))
        eid = self._write(lambda db: db.execute(
            "INSERT INTO events (wall, stamp, level, source, actor, action, vehicle, command_id,"
            " accepted, text, detail) VALUES (?,?,?,?,?,?,?,?,?,?,?)", row).lastrowid)
        return self._event_row((eid, *row))

    @staticmethod
    def _event_row(r) -> dict:
        d = dict(zip(EVENT_COLS, r))
        d["accepted"] = bool(d["accepted"])
        d["detail"] = json.loads(d["detail"]) if isinstance(d["detail"], str) else d["detail"]
        return d

    def list_events(self, after_id: int | None = None, level: str | None = None,
                    actor: str | None = None, limit: int = 200) -> list[dict]:
        where, args = [], []
        for cond, val in (("id > ?", after_id), ("level = ?", level), ("actor = ?", actor)):
            if val is not None:
                where.append(cond)
                args.append(val)
        sql = (f"SELECT {', '.join(EVENT_COLS)} FROM events"
               + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY id DESC LIMIT ?")
        return [self._event_row(r) for r in self._read(sql, (*args, limit))]

    def events_of_command(self, command_id: str, limit: int = 50) -> list[dict]:
        """The events carrying one command's id, oldest first: the operator's command (audit)
        and its answers."""
        sql = (f"SELECT {', '.join(EVENT_COLS)} FROM events WHERE command_id = ? "
               "ORDER BY id LIMIT ?")
        return [self._event_row(r) for r in self._read(sql, (command_id, limit))]

    # ------------------------------------------------------------------ tracks
    def add_track_points(self, rows: list[tuple]) -> None:
        """rows: (vehicle, stamp, x, y, z)."""
        self._write(lambda db: db.executemany(
            "INSERT INTO tracks (vehicle, stamp, x, y, z, mission_id) VALUES (?,?,?,?,?,"
            f"{CURRENT_MISSION})", rows))

    def tracks(self, vehicle: str | None = None, limit: int = 20000,
               mission_id: str | None = None) -> dict[str, list]:
        where, args = [], []
        for cond, val in (("vehicle = ?", vehicle), ("mission_id = ?", mission_id)):
            if val is not None:
                where.append(cond)
                args.append(val)
        rows = self._read("SELECT vehicle, stamp, x, y, z FROM tracks"
                          + (" WHERE " + " AND ".join(where) if where else "")
                          + " ORDER BY id DESC LIMIT ?", (*args, limit))
        out: dict[str, list] = {}
        for v, t, x, y, z in reversed(rows):
            out.setdefault(v, []).append([t, x, y, z])
        return out


def _finite(v: float) -> float | None:
    return v if isinstance(v, float) and v == v and abs(v) != float("inf") else None
