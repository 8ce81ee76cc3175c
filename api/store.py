"""The service's metadata store: SQLite (one file, WAL), migrated by a schema version table.

What is kept here: campaigns (id, directory, created, status, sample count, a few fields of
campaign.json), sweeps (id, directory, created, state, finished, the reason it failed, its
counts of scans and poses kept and dropped, the request it was started with), calibrations (id, campaign, created, method and parameters, the full result
JSON with its uncertainty and validation, T_tool_lidar, whether it passed the trust check,
its drift against the calibration active when it was computed), the active calibration per
cell and the history of activations. The samples themselves stay in the campaign directories
(cellcal.campaign/1) and the sweeps' scans and poses in theirs (cellcal.sweep/1), which remain
the record: any campaign can be solved again offline, any sweep's cloud built again.

One connection is shared by every thread behind a lock: the service's writes are few and
small, and a single connection keeps each request's reads consistent with its own writes.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "StoreError",
    "NotFoundError",
    "ConflictError",
    "CampaignRecord",
    "SweepRecord",
    "CalibrationRecord",
    "ActivationRecord",
    "Store",
    "SCHEMA_VERSION",
    "new_id",
]


class StoreError(Exception):
    """Base of the store's errors."""


class NotFoundError(StoreError, LookupError):
    """No campaign / calibration with that id (or no active calibration)."""


class ConflictError(StoreError):
    """The request contradicts what is stored (a directory registered twice, ...)."""


# Each entry upgrades the schema by one version; never edit a released entry, append a new one.
_MIGRATIONS: tuple[str, ...] = (
    """
    CREATE TABLE campaigns (
        id           TEXT PRIMARY KEY,
        directory    TEXT NOT NULL UNIQUE,
        created_s    REAL NOT NULL,
        status       TEXT NOT NULL,
        sample_count INTEGER NOT NULL,
        meta_json    TEXT NOT NULL
    );
    CREATE TABLE calibrations (
        id               TEXT PRIMARY KEY,
        campaign_id      TEXT NOT NULL REFERENCES campaigns(id),
        created_s        REAL NOT NULL,
        method           TEXT NOT NULL,
        params_json      TEXT NOT NULL,
        trusted          INTEGER NOT NULL,
        untrusted_reason TEXT,
        T_tool_lidar     TEXT NOT NULL,
        result_json      TEXT NOT NULL,
        drift_json       TEXT
    );
    CREATE INDEX calibrations_by_campaign ON calibrations(campaign_id);
    CREATE TABLE active_calibration (
        cell           TEXT PRIMARY KEY,
        calibration_id TEXT NOT NULL REFERENCES calibrations(id),
        activated_s    REAL NOT NULL,
        activated_by   TEXT NOT NULL
    );
    CREATE TABLE activations (
        seq            INTEGER PRIMARY KEY AUTOINCREMENT,
        cell           TEXT NOT NULL,
        calibration_id TEXT NOT NULL REFERENCES calibrations(id),
        previous_id    TEXT,
        activated_s    REAL NOT NULL,
        activated_by   TEXT NOT NULL
    );
    """,
    """
    CREATE TABLE plans (
        id         TEXT PRIMARY KEY,
        created_s  REAL NOT NULL,
        source     TEXT NOT NULL,
        n_targets  INTEGER NOT NULL,
        plan_json  TEXT NOT NULL
    );
    """,
    """
    CREATE TABLE sweeps (
        id          TEXT PRIMARY KEY,
        directory   TEXT NOT NULL UNIQUE,
        created_s   REAL NOT NULL,
        state       TEXT NOT NULL,
        finished_s  REAL,
        reason      TEXT,
        counts_json TEXT NOT NULL,
        meta_json   TEXT NOT NULL
    );
    """,
)
SCHEMA_VERSION = len(_MIGRATIONS)


@dataclass(frozen=True)
class PlanRecord:
    id: str
    created_s: float
    source: str
    n_targets: int
    plan: dict | None


@dataclass(frozen=True)
class CampaignRecord:
    id: str
    directory: str
    created_s: float
    status: str
    sample_count: int
    meta: dict


@dataclass(frozen=True)
class SweepRecord:
    """A sweep (api/sweeps.py): ``state`` running, done or failed; ``reason`` why it failed (None
    otherwise); ``counts`` the figures of its recording ({"scans", "poses", "scans_dropped",
    "poses_dropped", "scans_missed", "passes_done"}); ``meta`` its sweep.json; ``finished_s``
    host time it ended, s (None while running)."""

    id: str
    directory: str
    created_s: float
    state: str
    finished_s: float | None
    reason: str | None
    counts: dict
    meta: dict


@dataclass(frozen=True, eq=False)
class CalibrationRecord:
    """T_tool_lidar: (4, 4) flange-to-lidar transform, mm. result: CalibrationResult.to_json()
    (non-finite numbers as None). drift: against the calibration active when this one was
    computed ({"against_id", "rot_deg", "trans_mm"}), or None if none was active."""

    id: str
    campaign_id: str
    created_s: float
    method: str
    params: dict
    trusted: bool
    untrusted_reason: str | None
    T_tool_lidar: np.ndarray
    result: dict
    drift: dict | None


@dataclass(frozen=True)
class ActivationRecord:
    seq: int
    cell: str
    calibration_id: str
    previous_id: str | None
    activated_s: float
    activated_by: str


def new_id(prefix: str) -> str:
    """A fresh record id, e.g. ``cmp-1f3a...`` (prefix, dash, 12 hex digits)."""
    return f"{prefix}-{uuid.uuid4().hex[:12]}"


def _dumps(obj) -> str:
    # allow_nan=False: a NaN that reached the store would come back as invalid JSON to clients.
    return json.dumps(obj, allow_nan=False)


class Store:
    """The metadata store at ``path`` (created with its parent directory if missing).

    clock: host time in seconds for the records' created/activated stamps (time.time).
    Thread-safe; close() when done (also a context manager).
    """

    def __init__(self, path: str | Path, clock: Callable[[], float] = time.time):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._clock = clock
        self._lock = threading.Lock()
        self._calibration_cache: dict[str, CalibrationRecord] = {}
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._db.execute("PRAGMA busy_timeout=5000")
        try:
            self._migrate()
        except BaseException:
            self._db.close()
            raise

    # -- lifecycle -------------------------------------------------------------------------
    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def schema_version(self) -> int:
        with self._lock:
            return int(self._db.execute("SELECT MAX(version) FROM schema_version").fetchone()[0] or 0)

    def ping(self) -> None:
        """Raises sqlite3.Error if the database cannot be read."""
        with self._lock:
            self._db.execute("SELECT COUNT(*) FROM campaigns").fetchone()

    def _migrate(self) -> None:
        with self._lock:
            self._db.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER PRIMARY KEY, applied_s REAL NOT NULL)")
            current = int(self._db.execute("SELECT MAX(version) FROM schema_version").fetchone()[0] or 0)
            if current > SCHEMA_VERSION:
                raise StoreError(
                    f"{self.path}: schema version {current} is newer than this cellcal ({SCHEMA_VERSION}); upgrade cellcal"
                )
            for version in range(current + 1, SCHEMA_VERSION + 1):
                # One transaction per step, so a failed migration leaves the previous version intact.
                self._db.execute("BEGIN")
                try:
                    for statement in _MIGRATIONS[version - 1].split(";"):
                        if statement.strip():
                            self._db.execute(statement)
                    self._db.execute("INSERT INTO schema_version VALUES (?, ?)", (version, self._clock()))
                    self._db.execute("COMMIT")
                except BaseException:
                    self._db.execute("ROLLBACK")
                    raise

    # -- plans -----------------------------------------------------------------------------
    def add_plan(self, plan: dict, source: str, n_targets: int) -> PlanRecord:
        """Store a pose plan (its JSON, see cellcal.plan.Plan.to_json); source: "generated" or
        "uploaded"."""
        rec = PlanRecord(new_id("pln"), self._clock(), source, int(n_targets), plan)
        with self._lock:
            self._db.execute("INSERT INTO plans VALUES (?, ?, ?, ?, ?)",
                             (rec.id, rec.created_s, rec.source, rec.n_targets, _dumps(plan)))
        return rec

    def plan(self, plan_id: str) -> PlanRecord:
        with self._lock:
            row = self._db.execute("SELECT * FROM plans WHERE id = ?", (plan_id,)).fetchone()
        if row is None:
            raise NotFoundError(f"no plan {plan_id!r}")
        return PlanRecord(row["id"], row["created_s"], row["source"], row["n_targets"], json.loads(row["plan_json"]))

    def plans(self) -> list[PlanRecord]:
        with self._lock:
            rows = self._db.execute("SELECT id, created_s, source, n_targets FROM plans ORDER BY created_s DESC").fetchall()
        return [PlanRecord(r["id"], r["created_s"], r["source"], r["n_targets"], None) for r in rows]

    # -- campaigns -------------------------------------------------------------------------
    def add_campaign(self, directory: str | Path, status: str, sample_count: int, meta: dict,
                     campaign_id: str | None = None) -> CampaignRecord:
        """Register a campaign directory (stored as an absolute path). ConflictError if that
        directory is already registered."""
        directory = str(Path(directory).resolve())
        rec = CampaignRecord(campaign_id or new_id("cmp"), directory, self._clock(), status, int(sample_count), meta)
        with self._lock:
            existing = self._db.execute("SELECT id FROM campaigns WHERE directory = ?", (directory,)).fetchone()
            if existing is not None:
                raise ConflictError(f"campaign directory {directory} is already registered as {existing['id']}")
            self._db.execute(
                "INSERT INTO campaigns VALUES (?, ?, ?, ?, ?, ?)",
                (rec.id, rec.directory, rec.created_s, rec.status, rec.sample_count, _dumps(rec.meta)),
            )
        return rec

    def update_campaign(self, campaign_id: str, *, status: str | None = None, sample_count: int | None = None) -> CampaignRecord:
        with self._lock:
            cur = self._db.execute(
                "UPDATE campaigns SET status = COALESCE(?, status), sample_count = COALESCE(?, sample_count) WHERE id = ?",
                (status, sample_count, campaign_id),
            )
            if cur.rowcount == 0:
                raise NotFoundError(f"no campaign {campaign_id!r}")
        return self.campaign(campaign_id)

    def campaign(self, campaign_id: str) -> CampaignRecord:
        with self._lock:
            row = self._db.execute("SELECT * FROM campaigns WHERE id = ?", (campaign_id,)).fetchone()
        if row is None:
            raise NotFoundError(f"no campaign {campaign_id!r}")
        return _campaign(row)

    def campaigns(self) -> list[CampaignRecord]:
        """Every campaign, newest first."""
        with self._lock:
            rows = self._db.execute("SELECT * FROM campaigns ORDER BY created_s DESC, rowid DESC").fetchall()
        return [_campaign(r) for r in rows]

    # -- sweeps ----------------------------------------------------------------------------
    def add_sweep(self, sweep_id: str, directory: str | Path, state: str, counts: dict, meta: dict) -> SweepRecord:
        """Register a sweep directory (stored as an absolute path). ConflictError if that
        directory or id is already registered."""
        directory = str(Path(directory).resolve())
        rec = SweepRecord(sweep_id, directory, self._clock(), state, None, None, dict(counts), meta)
        with self._lock:
            existing = self._db.execute("SELECT id FROM sweeps WHERE directory = ? OR id = ?",
                                        (directory, sweep_id)).fetchone()
            if existing is not None:
                raise ConflictError(f"sweep directory {directory} or id {sweep_id} is already registered as {existing['id']}")
            self._db.execute("INSERT INTO sweeps VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                             (rec.id, rec.directory, rec.created_s, rec.state, None, None, _dumps(rec.counts),
                              _dumps(rec.meta)))
        return rec

    def update_sweep(self, sweep_id: str, *, state: str | None = None, counts: dict | None = None,
                     reason: str | None = None, finished: bool = False) -> SweepRecord:
        """Change a sweep's state, counts or reason; ``finished`` stamps its end (the store's clock)."""
        with self._lock:
            cur = self._db.execute(
                "UPDATE sweeps SET state = COALESCE(?, state), counts_json = COALESCE(?, counts_json), "
                "reason = COALESCE(?, reason), finished_s = COALESCE(?, finished_s) WHERE id = ?",
                (state, None if counts is None else _dumps(counts), reason, self._clock() if finished else None,
                 sweep_id),
            )
            if cur.rowcount == 0:
                raise NotFoundError(f"no sweep {sweep_id!r}")
        return self.sweep(sweep_id)

    def sweep(self, sweep_id: str) -> SweepRecord:
        with self._lock:
            row = self._db.execute("SELECT * FROM sweeps WHERE id = ?", (sweep_id,)).fetchone()
        if row is None:
            raise NotFoundError(f"no sweep {sweep_id!r}")
        return _sweep(row)

    def sweeps(self) -> list[SweepRecord]:
        """Every sweep, newest first."""
        with self._lock:
            rows = self._db.execute("SELECT * FROM sweeps ORDER BY created_s DESC, rowid DESC").fetchall()
        return [_sweep(r) for r in rows]

    # -- calibrations ----------------------------------------------------------------------
    def add_calibration(self, campaign_id: str, method: str, params: dict, T_tool_lidar: np.ndarray, result: dict,
                        *, trusted: bool, untrusted_reason: str | None = None, drift: dict | None = None) -> CalibrationRecord:
        """Store one solve's result. T_tool_lidar: (4, 4), mm. NotFoundError for an unknown campaign."""
        T = np.asarray(T_tool_lidar, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_tool_lidar must be a finite (4, 4) matrix, got shape {T.shape}")
        rec = CalibrationRecord(new_id("cal"), campaign_id, self._clock(), method, dict(params), bool(trusted),
                                untrusted_reason, T.copy(), result, drift)
        with self._lock:
            if self._db.execute("SELECT 1 FROM campaigns WHERE id = ?", (campaign_id,)).fetchone() is None:
                raise NotFoundError(f"no campaign {campaign_id!r}")
            self._db.execute(
                "INSERT INTO calibrations VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (rec.id, campaign_id, rec.created_s, method, _dumps(rec.params), int(rec.trusted), untrusted_reason,
                 _dumps(T.tolist()), _dumps(result), None if drift is None else _dumps(drift)),
            )
        return rec

    def calibration(self, calibration_id: str) -> CalibrationRecord:
        with self._lock:
            row = self._db.execute("SELECT * FROM calibrations WHERE id = ?", (calibration_id,)).fetchone()
        if row is None:
            raise NotFoundError(f"no calibration {calibration_id!r}")
        return self._parsed(row)

    def _parsed(self, row: sqlite3.Row) -> CalibrationRecord:
        # A calibration row never changes once written, so its parsed record is kept: reading
        # the result JSON again on every poll would be most of a read request's cost.
        rec = self._calibration_cache.get(row["id"])
        if rec is None:
            rec = _calibration(row)
            with self._lock:
                self._calibration_cache[row["id"]] = rec
                while len(self._calibration_cache) > 512:
                    self._calibration_cache.pop(next(iter(self._calibration_cache)))
        return rec

    def calibrations(self, campaign_id: str | None = None) -> list[CalibrationRecord]:
        """The calibration history, newest first (of one campaign if campaign_id is given)."""
        sql = "SELECT * FROM calibrations"
        args: tuple = ()
        if campaign_id is not None:
            sql, args = sql + " WHERE campaign_id = ?", (campaign_id,)
        with self._lock:
            rows = self._db.execute(sql + " ORDER BY created_s DESC, rowid DESC", args).fetchall()
        return [self._parsed(r) for r in rows]

    # -- activation ------------------------------------------------------------------------
    def activate(self, cell: str, calibration_id: str, activated_by: str) -> ActivationRecord:
        """Make a calibration the active one of ``cell`` and append it to the history.

        Whether it may be activated (trusted) is the caller's decision; this only records it."""
        now = self._clock()
        with self._lock:
            if self._db.execute("SELECT 1 FROM calibrations WHERE id = ?", (calibration_id,)).fetchone() is None:
                raise NotFoundError(f"no calibration {calibration_id!r}")
            self._db.execute("BEGIN IMMEDIATE")
            try:
                prev = self._db.execute("SELECT calibration_id FROM active_calibration WHERE cell = ?", (cell,)).fetchone()
                previous_id = None if prev is None else prev[0]
                self._db.execute(
                    "INSERT INTO active_calibration VALUES (?, ?, ?, ?) ON CONFLICT(cell) DO UPDATE SET "
                    "calibration_id = excluded.calibration_id, activated_s = excluded.activated_s, "
                    "activated_by = excluded.activated_by",
                    (cell, calibration_id, now, activated_by),
                )
                cur = self._db.execute(
                    "INSERT INTO activations (cell, calibration_id, previous_id, activated_s, activated_by) VALUES (?, ?, ?, ?, ?)",
                    (cell, calibration_id, previous_id, now, activated_by),
                )
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
        return ActivationRecord(int(cur.lastrowid), cell, calibration_id, previous_id, now, activated_by)

    def active(self, cell: str) -> CalibrationRecord | None:
        """The active calibration of ``cell``, or None if none was ever activated."""
        with self._lock:
            row = self._db.execute("SELECT calibration_id FROM active_calibration WHERE cell = ?", (cell,)).fetchone()
        return None if row is None else self.calibration(row[0])

    def activations(self, cell: str) -> list[ActivationRecord]:
        """The activation history of ``cell``, newest first."""
        with self._lock:
            rows = self._db.execute("SELECT * FROM activations WHERE cell = ? ORDER BY seq DESC", (cell,)).fetchall()
        return [ActivationRecord(r["seq"], r["cell"], r["calibration_id"], r["previous_id"], r["activated_s"], r["activated_by"])
                for r in rows]


def _campaign(row: sqlite3.Row) -> CampaignRecord:
    return CampaignRecord(row["id"], row["directory"], row["created_s"], row["status"], row["sample_count"],
                          json.loads(row["meta_json"]))


def _sweep(row: sqlite3.Row) -> SweepRecord:
    return SweepRecord(row["id"], row["directory"], row["created_s"], row["state"], row["finished_s"], row["reason"],
                       json.loads(row["counts_json"]), json.loads(row["meta_json"]))


def _calibration(row: sqlite3.Row) -> CalibrationRecord:
    return CalibrationRecord(
        id=row["id"], campaign_id=row["campaign_id"], created_s=row["created_s"], method=row["method"],
        params=json.loads(row["params_json"]), trusted=bool(row["trusted"]), untrusted_reason=row["untrusted_reason"],
        T_tool_lidar=np.array(json.loads(row["T_tool_lidar"]), dtype=float), result=json.loads(row["result_json"]),
        drift=None if row["drift_json"] is None else json.loads(row["drift_json"]),
    )
