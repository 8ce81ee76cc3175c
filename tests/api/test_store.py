"""api.store: the SQLite metadata store (campaigns, calibrations, activation), migrations, restart."""

from __future__ import annotations

import itertools
import sqlite3
import threading

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from api.store import SCHEMA_VERSION, ConflictError, NotFoundError, Store, StoreError
from cellcal.geometry import make_T


def _clock():
    ticks = itertools.count(1000)
    return lambda: float(next(ticks))


def _T(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return make_T(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-200, 200, 3))


@pytest.fixture
def store(tmp_path):
    s = Store(tmp_path / "db" / "cellcal.sqlite3", clock=_clock())
    yield s
    s.close()


def _campaign(store, tmp_path, name="c1", n=20):
    d = tmp_path / name
    d.mkdir(exist_ok=True)
    return store.add_campaign(d, "complete", n, {"fixture": {"kind": "inner-corner"}})


def test_new_store_is_at_current_schema_in_wal_mode(store):
    assert store.schema_version() == SCHEMA_VERSION >= 1
    with sqlite3.connect(store.path) as other:
        assert other.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_reopening_does_not_rerun_migrations(tmp_path):
    path = tmp_path / "s.sqlite3"
    Store(path).close()
    Store(path).close()
    with sqlite3.connect(path) as db:
        versions = [r[0] for r in db.execute("SELECT version FROM schema_version ORDER BY version")]
    assert versions == list(range(1, SCHEMA_VERSION + 1))


def test_a_newer_schema_is_refused_with_the_versions(tmp_path):
    path = tmp_path / "s.sqlite3"
    Store(path).close()
    with sqlite3.connect(path) as db:
        db.execute("INSERT INTO schema_version VALUES (?, 0)", (SCHEMA_VERSION + 1,))
    with pytest.raises(StoreError, match=f"schema version {SCHEMA_VERSION + 1} is newer"):
        Store(path)


def test_campaign_roundtrip_update_and_listing(store, tmp_path):
    a = _campaign(store, tmp_path, "a", 20)
    b = _campaign(store, tmp_path, "b", 7)
    assert b.created_s == a.created_s + 1.0 and a.created_s >= 1000.0  # from the injected clock
    got = store.campaign(a.id)
    assert got == a and got.directory == str((tmp_path / "a").resolve())
    assert [c.id for c in store.campaigns()] == [b.id, a.id]  # newest first
    upd = store.update_campaign(b.id, status="acquiring", sample_count=9)
    assert (upd.status, upd.sample_count) == ("acquiring", 9)
    assert store.campaign(b.id).sample_count == 9


def test_unknown_and_duplicate_campaigns(store, tmp_path):
    a = _campaign(store, tmp_path, "a")
    with pytest.raises(ConflictError, match=f"already registered as {a.id}"):
        store.add_campaign(tmp_path / "a", "complete", 1, {})
    with pytest.raises(NotFoundError, match="no campaign 'nope'"):
        store.campaign("nope")
    with pytest.raises(NotFoundError):
        store.update_campaign("nope", status="x")


def test_calibration_roundtrip_and_history(store, tmp_path):
    a = _campaign(store, tmp_path, "a")
    b = _campaign(store, tmp_path, "b")
    T1, T2 = _T(1), _T(2)
    result = {"uncertainty": {"sd_rot_deg": [0.001, 0.002, 0.003]}, "validation": {"held_out": [1, 5]}}
    c1 = store.add_calibration(a.id, "joint", {"iterations": 10}, T1, result, trusted=True)
    c2 = store.add_calibration(b.id, "paper", {}, T2, {}, trusted=False, untrusted_reason="too few",
                               drift={"against_id": c1.id, "rot_deg": 1.0, "trans_mm": 2.0})
    got = store.calibration(c1.id)
    np.testing.assert_array_equal(got.T_tool_lidar, T1)  # JSON keeps doubles exactly
    assert got.result == result and got.params == {"iterations": 10} and got.trusted and got.drift is None
    got2 = store.calibration(c2.id)
    assert (got2.trusted, got2.untrusted_reason, got2.drift["against_id"]) == (False, "too few", c1.id)
    assert [c.id for c in store.calibrations()] == [c2.id, c1.id]
    assert [c.id for c in store.calibrations(a.id)] == [c1.id]


def test_calibration_errors(store, tmp_path):
    a = _campaign(store, tmp_path, "a")
    with pytest.raises(NotFoundError, match="no campaign 'nope'"):
        store.add_calibration("nope", "joint", {}, np.eye(4), {}, trusted=True)
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        store.add_calibration(a.id, "joint", {}, bad, {}, trusted=True)
    with pytest.raises(ValueError, match="JSON compliant|Out of range"):
        store.add_calibration(a.id, "joint", {}, np.eye(4), {"x": float("inf")}, trusted=True)
    with pytest.raises(NotFoundError, match="no calibration 'nope'"):
        store.calibration("nope")
    assert store.calibrations() == []  # nothing half-written


def test_activation_and_its_history_per_cell(store, tmp_path):
    a = _campaign(store, tmp_path, "a")
    c1 = store.add_calibration(a.id, "joint", {}, _T(1), {}, trusted=True)
    c2 = store.add_calibration(a.id, "joint", {}, _T(2), {}, trusted=True)
    assert store.active("cell-1") is None
    first = store.activate("cell-1", c1.id, "alice")
    second = store.activate("cell-1", c2.id, "bob")
    store.activate("cell-2", c1.id, "carol")
    assert store.active("cell-1").id == c2.id and store.active("cell-2").id == c1.id
    hist = store.activations("cell-1")
    assert [(h.calibration_id, h.previous_id, h.activated_by) for h in hist] == [(c2.id, c1.id, "bob"), (c1.id, None, "alice")]
    assert hist[0].seq == second.seq and hist[1].seq == first.seq
    with pytest.raises(NotFoundError, match="no calibration 'nope'"):
        store.activate("cell-1", "nope", "x")
    assert store.active("cell-1").id == c2.id


def test_reopened_store_keeps_everything(tmp_path):
    path = tmp_path / "s.sqlite3"
    (tmp_path / "a").mkdir()
    with Store(path) as s:
        a = s.add_campaign(tmp_path / "a", "complete", 20, {"fixture": {"kind": "outer-corner"}})
        c = s.add_calibration(a.id, "joint", {"holdout": 2}, _T(3), {"rms_mm": 1.1}, trusted=True)
        s.activate("default", c.id, "admin")
    with Store(path) as s:
        assert s.campaign(a.id) == a
        got = s.calibration(c.id)
        np.testing.assert_array_equal(got.T_tool_lidar, _T(3))
        assert got.result == {"rms_mm": 1.1}
        assert s.active("default").id == c.id
        assert len(s.activations("default")) == 1


def test_concurrent_writers_from_threads(store, tmp_path):
    a = _campaign(store, tmp_path, "a")
    errors = []

    def work(k):
        try:
            for i in range(25):
                store.add_calibration(a.id, "joint", {"k": k, "i": i}, np.eye(4), {}, trusted=True)
                store.calibrations(a.id)
        except Exception as e:  # noqa: BLE001 - collected and asserted on below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert errors == []
    cals = store.calibrations(a.id)
    assert len(cals) == 100 and len({c.id for c in cals}) == 100
    assert sorted((c.params["k"], c.params["i"]) for c in cals) == [(k, i) for k in range(4) for i in range(25)]
