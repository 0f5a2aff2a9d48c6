"""The durable store-and-forward outbox: one SQLite file in the state directory.

Two lanes, each delivered in order of arrival: ``event`` (MQTT publishes) and ``upload`` (files
to the object store). An item leaves only when its delivery was acknowledged (PUBACK; the
object verified in the store), so a broker or store outage, a reboot or a kill -9 loses nothing:
the next start sends what is left, oldest first. A kill between the acknowledgement and the
delete sends that item once more; every item carries its ``seq``, never reused, so consumers
recognise the duplicate.

Writes are one short transaction (WAL, synchronous=FULL: an item the daemon was told is queued
survives a power cut). Bounded by count and by payload bytes: past ``NEAR_CAP_FRACTION`` the
journal says so (once per crossing) and ``acr status`` shows it; a full outbox refuses the new
item (counted in ``dropped``, logged at error) rather than block or grow without end. Any SQLite
failure is logged and answered as a refusal: the outbox never raises into the daemon's jobs.
"""
from __future__ import annotations

import enum
import logging
import sqlite3
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Final

log = logging.getLogger(__name__)

FILE_NAME: Final = "fleet-outbox.sqlite3"
NEAR_CAP_FRACTION: Final = 0.8     # the journal warns from here ...
REARM_FRACTION: Final = 0.7        # ... and again after it fell below this
BUSY_TIMEOUT_S: Final = 5.0

SCHEMA: Final = """
CREATE TABLE IF NOT EXISTS items (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    lane TEXT NOT NULL,
    topic TEXT NOT NULL,
    payload BLOB NOT NULL,
    retain INTEGER NOT NULL DEFAULT 0,
    created REAL NOT NULL,
    attempts INTEGER NOT NULL DEFAULT 0,
    last_error TEXT NOT NULL DEFAULT ''
);
CREATE INDEX IF NOT EXISTS items_by_lane ON items (lane, seq);
CREATE TABLE IF NOT EXISTS meta (name TEXT PRIMARY KEY, value INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS notes (name TEXT PRIMARY KEY, value TEXT NOT NULL);
"""


class Lane(enum.Enum):
    EVENT = "event"        # topic = MQTT topic, payload = JSON
    UPLOAD = "upload"      # topic = object key, payload = JSON {path, metadata, ...}


class Level(enum.Enum):
    OK = "ok"
    NEAR_CAP = "near_cap"
    FULL = "full"


@dataclass(frozen=True)
class Item:
    seq: int
    lane: Lane
    topic: str
    payload: bytes
    retain: bool
    created: float
    attempts: int


@dataclass(frozen=True)
class OutboxStats:
    events: int
    uploads: int
    bytes: int
    max_items: int
    max_bytes: int
    dropped: int
    oldest_age_s: float | None
    level: Level

    def to_json(self) -> dict:
        return {"events": self.events, "uploads": self.uploads, "bytes": self.bytes, "max_items": self.max_items,
                "max_bytes": self.max_bytes, "dropped": self.dropped, "oldest_age_s": self.oldest_age_s,
                "level": self.level.value}


class Outbox:
    """Thread-safe: the daemon's owner thread puts, the publisher and the uploader take."""

    def __init__(self, path: Path, *, max_items: int, max_bytes: int) -> None:
        self.path = Path(path)
        self.max_items = max_items
        self.max_bytes = max_bytes
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._warned = False
        self._db = self._open()
        # counters kept in memory, so that stats() (read by the control socket's `status`) never
        # waits for a write's fsync
        self._count, self._bytes = self._db.execute("SELECT COUNT(*), COALESCE(SUM(LENGTH(payload)), 0) FROM items").fetchone()
        lanes = dict(self._db.execute("SELECT lane, COUNT(*) FROM items GROUP BY lane").fetchall())
        self._lanes = {lane: int(lanes.get(lane.value, 0)) for lane in Lane}
        row = self._db.execute("SELECT value FROM meta WHERE name = 'dropped'").fetchone()
        self._dropped = 0 if row is None else int(row[0])
        self._oldest_created: float | None = self._db.execute("SELECT MIN(created) FROM items").fetchone()[0]

    def _open(self) -> sqlite3.Connection:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            return self._connect()
        except sqlite3.DatabaseError as exc:      # not a database (a torn copy, a stray file): keep it aside
            aside = self.path.with_name(f"{self.path.name}.corrupt-{int(time.time())}")
            log.error("fleet outbox %s unreadable (%s): moved to %s, starting an empty one", self.path, exc, aside)
            self.path.rename(aside)
            return self._connect()

    def _connect(self) -> sqlite3.Connection:
        db = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_S, isolation_level=None, check_same_thread=False)
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=FULL")
        db.executescript(SCHEMA)
        db.execute("SELECT COUNT(*) FROM items").fetchone()     # a corrupt file fails here, not later
        return db

    # ------------------------------------------------------------------ producers
    def put(self, lane: Lane, topic: str, payload: bytes, *, retain: bool = False) -> int | None:
        """Queue one item; its seq, or None when refused (full, or the disk failed)."""
        seqs = self.put_many([(lane, topic, payload, retain)])
        return seqs[0] if seqs else None

    def put_many(self, items: list[tuple[Lane, str, bytes, bool]], *, forget: str | None = None) -> list[int]:
        """Queue items (lane, topic, payload, retain) in one transaction (one fsync); the seqs of
        those queued, in order: an item past the cap is refused and the rest still queued.
        ``forget``: a note (put_numbered) removed in the same transaction."""
        with self._lock:
            accepted = []
            for item in items:
                if self._count + len(accepted) >= self.max_items or \
                        self._bytes + sum(len(a[2]) for a in accepted) + len(item[2]) > self.max_bytes:
                    self._refuse(item)
                else:
                    accepted.append(item)
            if not accepted and forget is None:
                return []
            try:
                self._db.execute("BEGIN IMMEDIATE")
                if forget is not None:
                    self._db.execute("DELETE FROM notes WHERE name = ?", (forget,))
                return self._insert(accepted, begun=True)
            except sqlite3.Error as exc:
                self._rollback()
                log.error("fleet outbox: could not queue %d items: %s", len(accepted), exc)
                return []

    def put_numbered(self, lane: Lane, topic: str, payload_of: Callable[[int], bytes],
                     note: tuple[str, Callable[[int], str]] | None = None) -> tuple[int, int] | None:
        """Queue the payload made from a job number this rig never gave before (kept across
        restarts), number and item in one transaction; (number, seq), None when refused.
        ``note``: (name, text of the number) kept in the same transaction until put_many forgets it."""
        with self._lock:
            if self._count >= self.max_items:
                self._refuse((lane, topic, b"", False))
                return None
            try:
                self._db.execute("BEGIN IMMEDIATE")
                number = self._bump("job_number")
                if note is not None:
                    self._db.execute("INSERT OR REPLACE INTO notes (name, value) VALUES (?, ?)",
                                     (note[0], note[1](number)))
                seq = self._insert([(lane, topic, payload_of(number), False)], begun=True)[0]
                return number, seq
            except sqlite3.Error as exc:
                self._rollback()
                log.error("fleet outbox: could not queue %s: %s", topic, exc)
                return None

    def _insert(self, items: list[tuple[Lane, str, bytes, bool]], *, begun: bool = False) -> list[int]:
        """Insert and commit (under the lock)."""
        if not begun:
            self._db.execute("BEGIN IMMEDIATE")
        now = time.time()
        seqs = []
        for lane, topic, payload, retain in items:
            cur = self._db.execute("INSERT INTO items (lane, topic, payload, retain, created) VALUES (?, ?, ?, ?, ?)",
                                   (lane.value, topic, payload, int(retain), now))
            seqs.append(int(cur.lastrowid))
        self._db.execute("COMMIT")
        for lane, topic, payload, retain in items:      # counted once committed
            self._count += 1
            self._bytes += len(payload)
            self._lanes[lane] += 1
        if items and self._oldest_created is None:
            self._oldest_created = now
        self._check_level()
        self._changed.notify_all()
        return seqs

    def _rollback(self) -> None:
        try:
            self._db.execute("ROLLBACK")
        except sqlite3.Error:
            pass                            # no transaction was open

    def _refuse(self, item: tuple[Lane, str, bytes, bool]) -> None:
        self._dropped += 1
        try:
            self._bump("dropped")
        except sqlite3.Error:
            pass                            # the drop is logged below either way
        log.error("fleet outbox full (%d items, %.1f MiB): %s %s dropped", self._count, self._bytes / 2**20,
                  item[0].value, item[1])

    def note(self, name: str) -> str | None:
        """A note kept by put_numbered and not yet forgotten (what a killed process left)."""
        with self._lock:
            row = self._db.execute("SELECT value FROM notes WHERE name = ?", (name,)).fetchone()
            return None if row is None else str(row[0])

    def next_job_number(self) -> int:
        """A job number this rig never gave before (kept across restarts); 0 if the disk failed."""
        with self._lock:
            try:
                return self._bump("job_number")
            except sqlite3.Error as exc:
                log.error("fleet outbox: job number not stored: %s", exc)
                return 0

    def _bump(self, name: str) -> int:
        self._db.execute("INSERT INTO meta (name, value) VALUES (?, 1) ON CONFLICT(name) DO UPDATE SET value = value + 1",
                         (name,))
        return int(self._db.execute("SELECT value FROM meta WHERE name = ?", (name,)).fetchone()[0])

    def _fill(self) -> float:
        return max(self._count / self.max_items, self._bytes / self.max_bytes)

    def _check_level(self) -> None:
        fill = self._fill()
        if fill >= NEAR_CAP_FRACTION and not self._warned:
            self._warned = True
            log.warning("fleet outbox at %.0f %% of its cap (%d of %d items, %.1f of %.1f MiB): the link has "
                        "not delivered for a while; at the cap new events are dropped", 100 * fill, self._count,
                        self.max_items, self._bytes / 2**20, self.max_bytes / 2**20)
        elif fill < REARM_FRACTION and self._warned:
            self._warned = False
            log.info("fleet outbox back to %.0f %% of its cap", 100 * fill)

    # ------------------------------------------------------------------ consumers
    def oldest(self, lane: Lane) -> Item | None:
        with self._lock:
            return self._oldest(lane)

    def _oldest(self, lane: Lane) -> Item | None:
        row = self._db.execute("SELECT seq, topic, payload, retain, created, attempts FROM items WHERE lane = ? "
                               "ORDER BY seq LIMIT 1", (lane.value,)).fetchone()
        if row is None:
            return None
        return Item(seq=row[0], lane=lane, topic=row[1], payload=bytes(row[2]), retain=bool(row[3]),
                    created=row[4], attempts=row[5])

    def wait_oldest(self, lane: Lane, timeout: float) -> Item | None:
        """The lane's oldest item, waiting up to ``timeout`` s for one to arrive."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while True:
                item = self._oldest(lane)
                left = deadline - time.monotonic()
                if item is not None or left <= 0:
                    return item
                self._changed.wait(left)

    def done(self, seq: int) -> None:
        """The item was delivered: remove it."""
        with self._lock:
            row = self._db.execute("SELECT LENGTH(payload), lane FROM items WHERE seq = ?", (seq,)).fetchone()
            if row is None:
                return
            self._db.execute("DELETE FROM items WHERE seq = ?", (seq,))
            self._count -= 1
            self._bytes -= row[0]
            self._lanes[Lane(row[1])] -= 1
            row = self._db.execute("SELECT created FROM items ORDER BY seq LIMIT 1").fetchone()
            self._oldest_created = None if row is None else row[0]
            self._check_level()

    def failed(self, seq: int, error: str) -> None:
        with self._lock:
            self._db.execute("UPDATE items SET attempts = attempts + 1, last_error = ? WHERE seq = ?", (error[:300], seq))

    def wake(self) -> None:
        """Wake waiters (shutdown)."""
        with self._changed:
            self._changed.notify_all()

    # ------------------------------------------------------------------ reporting
    def stats(self) -> OutboxStats:
        """From the in-memory counters: takes no lock and touches no file."""
        fill = self._fill()
        oldest = self._oldest_created
        level = Level.FULL if fill >= 1.0 else Level.NEAR_CAP if fill >= NEAR_CAP_FRACTION else Level.OK
        return OutboxStats(events=self._lanes[Lane.EVENT], uploads=self._lanes[Lane.UPLOAD], bytes=self._bytes,
                           max_items=self.max_items, max_bytes=self.max_bytes, dropped=self._dropped,
                           oldest_age_s=None if oldest is None else round(time.time() - oldest, 1), level=level)

    def close(self) -> None:
        with self._lock:
            self._db.close()
