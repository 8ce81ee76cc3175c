"""Sweep dataset cellcal.sweep/1: round trip, batched durability, truncation, rejection."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
from disk_full import disk_full_halfway

from cellcal.errors import DatasetError
from cellcal.geometry import exp_so3, make_T
from cellcal.scan import Scan
from cellcal.sweep import (
    FORMAT,
    SYNC_SPAN_S,
    TARGET_KINDS,
    Sweep,
    SweepScan,
    SweepWriter,
    _fast_scan_line,
    _pose_to_line,
    planned_motion_to_json,
    read_sweep,
)
from cellcal.trajectory import PlannedSegment, PlannedTrack

META = {"target": {"kind": "nozzle", "diameter_mm": 120}, "scanner": {"model": "LMS4121R"},
        "robot": {"model": "IRB 4600"}}
POSE_ATOL = 1e-12  # mm and rotation entries: a pose passes through a quaternion, a few ulp off
T0 = 1_700_000_000.0  # host epoch seconds, where float steps are 2.4e-7 s
SCAN_PERIOD_S = 1 / 600
POSE_PERIOD_S = 1 / 250
BEAM_DT_S = 1 / 864_000


def random_T(rng) -> np.ndarray:
    return make_T(exp_so3(rng.normal(size=3)), rng.uniform(-1500.0, 1500.0, 3))


def make_scan(rng, n_beams: int = 31, rssi: bool = True) -> Scan:
    ranges = rng.uniform(700.0, 3000.0, n_beams)
    ranges[::2] = np.round(ranges[::2])  # integral ranges are written as JSON integers
    ranges[::7] = 0.0  # no return
    return Scan(ranges, math.radians(-35.0) + rng.normal() * 1e-3, math.radians(1 / 12),
                rng.integers(0, 255, n_beams).astype(float) if rssi else None)


def write_sweep(path, rng, n_scans=20, n_poses=12, meta=META):
    """A sweep of n_scans at 600 Hz and n_poses at 250 Hz; returns (scans, stamps, poses)."""
    scans = [SweepScan(i * 2, T0 + i * SCAN_PERIOD_S + 1e-4, make_scan(rng, rssi=i % 3 != 0), BEAM_DT_S)
             for i in range(n_scans)]
    stamps = T0 + np.arange(n_poses) * POSE_PERIOD_S
    poses = [random_T(rng) for _ in range(n_poses)]
    with SweepWriter.create(path, meta) as w:
        for s in scans:
            w.add_scan(s.index, s.scan_stamp_s, s.scan, s.beam_dt_s)
        for t, T in zip(stamps, poses):
            w.add_pose(t, T)
    return scans, stamps, poses


def lines_of(path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()]


def rewrite(path, objs) -> None:
    path.write_text("".join(json.dumps(o) + "\n" for o in objs))


# ----------------------------------------------------------------------------- round trip


def test_round_trip_every_field(tmp_path):
    """Stamps, ranges, rssi and beam_dt_s read back exactly (JSON holds each float's shortest
    round-trip repr); angles within one ulp of their radians; poses within POSE_ATOL."""
    rng = np.random.default_rng(1)
    scans, stamps, poses = write_sweep(tmp_path / "s", rng)
    with SweepWriter.create(tmp_path / "s", META, exist_ok=True) as w:
        for s in scans:
            w.add_scan(s.index, np.float64(s.scan_stamp_s), s.scan, np.float64(s.beam_dt_s))  # numpy scalars too
        for t, T in zip(stamps, poses):
            w.add_pose(t, T)
        w.write_truth(poses[0], np.float64(0.0042), center_mm=np.array([1.5, -2.0, 2500.0]), axis=[0, 0, 1])
    sweep = read_sweep(tmp_path / "s")
    assert isinstance(sweep, Sweep) and sweep.truncated == () and sweep.path == tmp_path / "s"
    assert sweep.meta == {**META, "format": FORMAT} and sweep.target["diameter_mm"] == 120
    assert len(sweep.scans) == len(scans)
    for a, b in zip(scans, sweep.scans):
        assert b.index == a.index and b.scan_stamp_s == a.scan_stamp_s and b.beam_dt_s == a.beam_dt_s
        assert np.array_equal(b.scan.ranges_mm, a.scan.ranges_mm)
        assert abs(b.scan.start_angle_rad - a.scan.start_angle_rad) <= math.ulp(a.scan.start_angle_rad)
        assert abs(b.scan.step_rad - a.scan.step_rad) <= math.ulp(a.scan.step_rad)
        assert (b.scan.rssi is None) == (a.scan.rssi is None)
        if a.scan.rssi is not None:
            assert np.array_equal(b.scan.rssi, a.scan.rssi)
        assert b.scan.meta == {}  # beam_dt_s is the sweep's, not left in the scan's meta
    assert np.array_equal(sweep.pose_stamps_s, stamps)
    np.testing.assert_allclose(sweep.T_base_tool, np.stack(poses), rtol=0, atol=POSE_ATOL)
    assert np.array_equal(sweep.scan_stamps_s(), [s.scan_stamp_s for s in scans])
    np.testing.assert_allclose(sweep.truth["T_tool_lidar"], poses[0], rtol=0, atol=POSE_ATOL)
    assert sweep.truth["time_offset_s"] == 0.0042
    assert sweep.truth["center_mm"] == [1.5, -2.0, 2500.0] and sweep.truth["axis"] == [0, 0, 1]


def test_beam_stamps_step_by_beam_dt():
    s = SweepScan(0, 10.0, Scan(np.ones(5), 0.0, 0.01), 0.25)
    assert s.beam_stamps_s().tolist() == [10.0, 10.25, 10.5, 10.75, 11.0]
    unknown = SweepScan(0, 10.0, Scan(np.ones(3), 0.0, 0.01))  # beam_dt_s 0: all at the scan's stamp
    assert unknown.beam_stamps_s().tolist() == [10.0, 10.0, 10.0]


def test_empty_sweep_and_every_target_kind(tmp_path):
    for kind in TARGET_KINDS:
        target = {"kind": kind, "diameter_mm": 80.5} if kind == "nozzle" else {"kind": kind}
        SweepWriter.create(tmp_path / kind, {"target": target}).close()
        sweep = read_sweep(tmp_path / kind)
        assert sweep.target == target and sweep.scans == () and sweep.truth is None
        assert sweep.pose_stamps_s.shape == (0,) and sweep.T_base_tool.shape == (0, 4, 4)


def test_existing_sweep_is_refused_unless_exist_ok(tmp_path):
    rng = np.random.default_rng(2)
    write_sweep(tmp_path / "s", rng)
    with SweepWriter.create(tmp_path / "s2", META) as w:
        w.write_truth(np.eye(4), 0.0)
    with pytest.raises(DatasetError, match="already holds a sweep"):
        SweepWriter.create(tmp_path / "s", META)
    assert len(read_sweep(tmp_path / "s").scans) == 20  # untouched by the refusal
    SweepWriter.create(tmp_path / "s2", {"target": {"kind": "none"}}, exist_ok=True).close()
    sweep = read_sweep(tmp_path / "s2")
    assert sweep.truth is None and sweep.scans == () and sweep.target == {"kind": "none"}


# ----------------------------------------------------------------------------- durability


def test_fsync_batches_span_at_most_half_a_second_of_data(tmp_path, monkeypatch):
    """Lines reach the OS at once; fsync comes once the data given since the last one spans
    SYNC_SPAN_S, so at any moment the data not yet fsynced spans less than that."""
    rng = np.random.default_rng(3)
    w = SweepWriter.create(tmp_path / "s", META)
    pending: list[float] = []  # stamps of the lines given since the last fsync
    calls = []
    real_fsync = os.fsync

    def fsync(fd):
        calls.append(fd)
        pending.clear()
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    scan = make_scan(rng, n_beams=9)
    n_scans, n_poses = 0, 0
    t = 0.0
    while t < 1.8:  # 1.8 s of data: scans at 600 Hz and poses at 250 Hz, interleaved by time
        if n_scans * SCAN_PERIOD_S <= n_poses * POSE_PERIOD_S:
            t = n_scans * SCAN_PERIOD_S
            pending.extend((t, t + 8 * BEAM_DT_S))
            w.add_scan(n_scans, t, scan, BEAM_DT_S)
            n_scans += 1
        else:
            t = n_poses * POSE_PERIOD_S
            pending.append(t)
            w.add_pose(t, np.eye(4))
            n_poses += 1
        # What a crash would lose here spans less than SYNC_SPAN_S of data.
        assert not pending or max(pending) - min(pending) < SYNC_SPAN_S
        # Every line is with the OS already (an independent reader sees it).
        assert (tmp_path / "s" / "scans.jsonl").read_bytes().count(b"\n") == n_scans
    batches = len(calls) // 2  # each batch fsyncs both streams
    assert len(calls) % 2 == 0 and batches == 3, calls  # near 0.5, 1.0 and 1.5 s of data: not one per line
    w.flush()
    assert len(calls) == 2 * batches + 2
    w.flush()  # nothing new: nothing to fsync
    assert len(calls) == 2 * batches + 2
    w.add_pose(5.0, np.eye(4))
    w.close()  # close fsyncs what it was given
    assert len(calls) == 2 * batches + 3
    sweep = read_sweep(tmp_path / "s")
    assert len(sweep.scans) == n_scans and sweep.pose_stamps_s.size == n_poses + 1


def test_bad_adds_write_nothing(tmp_path):
    rng = np.random.default_rng(4)
    w = SweepWriter.create(tmp_path / "s", META)
    w.add_scan(3, 1.0, make_scan(rng), BEAM_DT_S)
    w.add_pose(1.0, random_T(rng))
    scans_before = (tmp_path / "s" / "scans.jsonl").read_bytes()
    poses_before = (tmp_path / "s" / "poses.jsonl").read_bytes()
    bad_pose = random_T(rng)
    bad_pose[0, 1] += 0.01
    ranges = make_scan(rng).ranges_mm.copy()
    ranges[4] = np.nan
    cases = [
        (lambda: w.add_scan(3, 1.1, make_scan(rng), BEAM_DT_S), "scans.jsonl:2", "index",
         "duplicate index 3 (also on line 1)"),
        (lambda: w.add_scan(2, 1.1, make_scan(rng), BEAM_DT_S), "scans.jsonl:2", "index", "2 follows 3"),
        (lambda: w.add_scan(4, math.nan, make_scan(rng), BEAM_DT_S), "scans.jsonl:2", "scan_stamp_s", "finite"),
        (lambda: w.add_scan(4, 1.1, make_scan(rng), -1e-6), "scans.jsonl:2", "scan.beam_dt_s", "negative"),
        (lambda: w.add_scan(4, 1.1, Scan(ranges, 0.0, 0.01), 0.0), "scans.jsonl:2", "scan.ranges_mm[4]", "finite"),
        (lambda: w.add_scan(4, 1.1, Scan(np.ones(3), 0.0, 0.01, meta={"beam_dt_s": 1}), 0.0),
         "scans.jsonl:2", "scan.meta['beam_dt_s']", "clashes"),
        (lambda: w.add_pose(1.0, random_T(rng)), "poses.jsonl:2", "stamp_s", "repeats 1.0 of line 1"),
        (lambda: w.add_pose(0.9, random_T(rng)), "poses.jsonl:2", "stamp_s", "is before 1.0 of line 1"),
        (lambda: w.add_pose(1.1, bad_pose), "poses.jsonl:2", "T_base_tool", "not orthonormal"),
        (lambda: w.add_pose(math.inf, random_T(rng)), "poses.jsonl:2", "stamp_s", "finite"),
    ]
    for call, where, fld, reason in cases:
        with pytest.raises(DatasetError) as e:
            call()
        assert where in str(e.value) and e.value.field == fld and reason in e.value.reason, str(e.value)
    assert (tmp_path / "s" / "scans.jsonl").read_bytes() == scans_before
    assert (tmp_path / "s" / "poses.jsonl").read_bytes() == poses_before
    w.add_scan(4, 1.1, make_scan(rng), BEAM_DT_S)  # the writer goes on after refusals
    w.close()
    with pytest.raises(ValueError, match="after close"):
        w.add_pose(2.0, np.eye(4))
    assert [s.index for s in read_sweep(tmp_path / "s").scans] == [3, 4]


# ----------------------------------------------------------------------------- truncation


@pytest.mark.parametrize("name", ["scans.jsonl", "poses.jsonl"])
def test_truncated_last_line_is_accepted_and_flagged(tmp_path, name):
    rng = np.random.default_rng(5)
    scans, stamps, _ = write_sweep(tmp_path / "s", rng)
    path = tmp_path / "s" / name
    data = path.read_bytes()
    last = data[: -1].rfind(b"\n") + 1
    path.write_bytes(data[: last + (len(data) - last) // 2])  # cut inside the last line
    sweep = read_sweep(tmp_path / "s")
    assert sweep.truncated == (name,)
    n_scans = len(scans) - (name == "scans.jsonl")
    n_poses = len(stamps) - (name == "poses.jsonl")
    assert len(sweep.scans) == n_scans and sweep.pose_stamps_s.size == n_poses


def test_truncation_inside_a_multibyte_character_is_a_cut_tail(tmp_path):
    rng = np.random.default_rng(6)
    write_sweep(tmp_path / "s", rng, n_poses=3)
    path = tmp_path / "s" / "poses.jsonl"
    path.write_bytes(path.read_bytes() + '{"stamp_s": 1e10, "T_base_tool": "\u00e9'.encode()[:-1])
    assert read_sweep(tmp_path / "s").truncated == ("poses.jsonl",)


def test_a_cut_line_that_is_not_the_last_is_an_error(tmp_path):
    rng = np.random.default_rng(7)
    write_sweep(tmp_path / "s", rng)
    path = tmp_path / "s" / "scans.jsonl"
    lines = path.read_bytes().split(b"\n")
    lines[4] = lines[4][:50]
    path.write_bytes(b"\n".join(lines))
    with pytest.raises(DatasetError) as e:
        read_sweep(tmp_path / "s")
    assert e.value.line == 5 and "scans.jsonl:5" in str(e.value) and "not valid JSON" in e.value.reason


def test_a_complete_last_line_without_newline_is_kept(tmp_path):
    rng = np.random.default_rng(8)
    scans, _, _ = write_sweep(tmp_path / "s", rng)
    path = tmp_path / "s" / "scans.jsonl"
    path.write_bytes(path.read_bytes().rstrip(b"\n"))
    sweep = read_sweep(tmp_path / "s")
    assert sweep.truncated == () and len(sweep.scans) == len(scans)


# ----------------------------------------------------------------------------- rejection


def _set(path_in_obj, value):
    def edit(obj):
        *head, last = path_in_obj
        for key in head:
            obj = obj[key]
        obj[last] = value
    return edit


def _delete(path_in_obj):
    def edit(obj):
        *head, last = path_in_obj
        for key in head:
            obj = obj[key]
        del obj[last]
    return edit


# name: (file, edit of the JSON object on line 3, field named, words of the reason)
BAD_LINES = {
    "scan index missing": ("scans.jsonl", _delete(["index"]), "index", "missing"),
    "scan index string": ("scans.jsonl", _set(["index"], "4"), "index", "not an integer"),
    "scan index repeated": ("scans.jsonl", _set(["index"], 2), "index", "duplicate index 2 (also on line 2)"),
    "scan index decreasing": ("scans.jsonl", _set(["index"], 1), "index", "1 follows 2"),
    "scan stamp missing": ("scans.jsonl", _delete(["scan_stamp_s"]), "scan_stamp_s", "missing"),
    "scan stamp boolean": ("scans.jsonl", _set(["scan_stamp_s"], True), "scan_stamp_s", "not a number"),
    "scan stamp nan": ("scans.jsonl", _set(["scan_stamp_s"], math.nan), "scan_stamp_s", "not finite"),
    "unknown scan line key": ("scans.jsonl", _set(["pose"], 1), "pose", "unknown key"),
    "scan not an object": ("scans.jsonl", _set(["scan"], [1, 2]), "scan", "needs an object"),
    "beam_dt missing": ("scans.jsonl", _delete(["scan", "beam_dt_s"]), "scan.beam_dt_s", "missing"),
    "beam_dt negative": ("scans.jsonl", _set(["scan", "beam_dt_s"], -1e-6), "scan.beam_dt_s", "negative"),
    "step missing": ("scans.jsonl", _delete(["scan", "step_deg"]), "scan.step_deg", "missing"),
    "step zero": ("scans.jsonl", _set(["scan", "step_deg"], 0), "scan.step_deg", "is 0"),
    "range negative": ("scans.jsonl", _set(["scan", "ranges_mm", 6], -3), "scan.ranges_mm[6]", "negative"),
    "range string": ("scans.jsonl", _set(["scan", "ranges_mm", 5], "x"), "scan.ranges_mm[5]", "not a number"),
    "rssi short": ("scans.jsonl", _set(["scan", "rssi"], [1, 2]), "scan.rssi", "has 2 values"),
    "pose stamp missing": ("poses.jsonl", _delete(["stamp_s"]), "stamp_s", "missing"),
    "pose stamp repeated": ("poses.jsonl", _set(["stamp_s"], T0 + POSE_PERIOD_S), "stamp_s", "repeats"),
    "pose stamp earlier": ("poses.jsonl", _set(["stamp_s"], T0 - 1), "stamp_s", "increasing time"),
    "pose missing": ("poses.jsonl", _delete(["T_base_tool"]), "T_base_tool", "missing"),
    "pose xyz short": ("poses.jsonl", _set(["T_base_tool", "xyz_mm"], [1, 2]), "T_base_tool.xyz_mm", "needs 3"),
    "pose quat not unit": ("poses.jsonl", _set(["T_base_tool", "quat_wxyz"], [1, 1, 0, 0]),
                           "T_base_tool.quat_wxyz", "not 1"),
    "pose unknown key": ("poses.jsonl", _set(["T_base_tool", "frame"], "base"), "T_base_tool.frame", "unknown key"),
    "unknown pose line key": ("poses.jsonl", _set(["joints"], [0] * 6), "joints", "unknown key"),
}


@pytest.mark.parametrize("case", sorted(BAD_LINES))
def test_malformed_line_names_file_line_and_field(tmp_path, case):
    name, edit, fld, reason = BAD_LINES[case]
    rng = np.random.default_rng(9)
    write_sweep(tmp_path / "s", rng)
    path = tmp_path / "s" / name
    objs = lines_of(path)
    edit(objs[2])
    rewrite(path, objs)
    with pytest.raises(DatasetError) as e:
        read_sweep(tmp_path / "s")
    assert e.value.file == str(path) and e.value.line == 3, str(e.value)
    assert e.value.field == fld and reason in e.value.reason, str(e.value)
    assert f"{name}:3: field {fld!r}" in str(e.value)


@pytest.mark.parametrize("name", ["scans.jsonl", "poses.jsonl"])
def test_blank_or_non_object_lines_are_refused(tmp_path, name):
    rng = np.random.default_rng(10)
    write_sweep(tmp_path / "s", rng)
    path = tmp_path / "s" / name
    lines = path.read_text().splitlines()
    for bad, reason in (("", "blank line"), ("[1, 2]", "not a JSON object"), ('{"a": 1, "a": 2}', "duplicate key")):
        path.write_text("\n".join(lines[:3] + [bad] + lines[3:]) + "\n")
        with pytest.raises(DatasetError) as e:
            read_sweep(tmp_path / "s")
        assert e.value.line == 4 and f"{name}:4" in str(e.value) and reason in str(e.value), str(e.value)


BAD_META = {
    "no format": ({"target": {"kind": "none"}}, "format", "missing"),
    "other format": ({"format": "cellcal.campaign/1", "target": {"kind": "none"}}, "format", "this reader reads"),
    "no target": ({"format": FORMAT}, "target", "missing"),
    "target not object": ({"format": FORMAT, "target": "nozzle"}, "target", "needs an object"),
    "unknown kind": ({"format": FORMAT, "target": {"kind": "ladle"}}, "target.kind", "allowed: nozzle"),
    "nozzle without diameter": ({"format": FORMAT, "target": {"kind": "nozzle"}}, "target.diameter_mm", "missing"),
    "nozzle diameter zero": ({"format": FORMAT, "target": {"kind": "nozzle", "diameter_mm": 0}},
                             "target.diameter_mm", "> 0"),
    "nozzle diameter string": ({"format": FORMAT, "target": {"kind": "nozzle", "diameter_mm": "120"}},
                               "target.diameter_mm", "not a number"),
    "corner with diameter": ({"format": FORMAT, "target": {"kind": "inner-corner", "diameter_mm": 5}},
                             "target.diameter_mm", "belongs to a nozzle"),
    "scanner not object": ({"format": FORMAT, "target": {"kind": "none"}, "scanner": "LMS"}, "scanner",
                           "needs an object"),
}


@pytest.mark.parametrize("case", sorted(BAD_META))
def test_bad_sweep_json_is_refused_by_reader_and_writer(tmp_path, case):
    meta, fld, reason = BAD_META[case]
    SweepWriter.create(tmp_path / "s", META).close()
    (tmp_path / "s" / "sweep.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError) as e:
        read_sweep(tmp_path / "s")
    assert e.value.field == fld and reason in e.value.reason and "sweep.json" in e.value.file, str(e.value)
    if "format" in meta and meta["format"] == FORMAT:
        with pytest.raises(DatasetError) as e:
            SweepWriter.create(tmp_path / "w", meta)
        assert e.value.field == fld and reason in e.value.reason
        assert not (tmp_path / "w").exists()  # nothing created for a refused meta


def test_missing_pieces_are_named(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        read_sweep(tmp_path / "nowhere")
    (tmp_path / "file").write_text("")
    with pytest.raises(DatasetError, match="not a directory"):
        read_sweep(tmp_path / "file")
    SweepWriter.create(tmp_path / "s", META).close()
    (tmp_path / "s" / "poses.jsonl").unlink()
    with pytest.raises(DatasetError) as e:
        read_sweep(tmp_path / "s")
    assert e.value.file.endswith("poses.jsonl") and "missing" in e.value.reason
    (tmp_path / "s" / "sweep.json").unlink()
    with pytest.raises(DatasetError) as e:
        read_sweep(tmp_path / "s")
    assert e.value.file.endswith("sweep.json")


def test_bad_truth_is_named(tmp_path):
    rng = np.random.default_rng(11)
    with SweepWriter.create(tmp_path / "s", META) as w:
        w.write_truth(random_T(rng), 0.003)
    path = tmp_path / "s" / "truth.json"
    truth = json.loads(path.read_text())
    del truth["time_offset_s"]
    path.write_text(json.dumps(truth))
    with pytest.raises(DatasetError) as e:
        read_sweep(tmp_path / "s")
    assert e.value.file == str(path) and e.value.field == "time_offset_s" and "missing" in e.value.reason
    with SweepWriter.create(tmp_path / "s", META, exist_ok=True) as w:
        with pytest.raises(DatasetError) as e:
            w.write_truth(np.eye(4), 0.0, center_mm=[math.nan, 0, 0])
        assert e.value.field == "center_mm" and "strict JSON" in e.value.reason
        assert not path.exists()


def test_a_failed_write_leaves_no_partial_line(tmp_path, monkeypatch):
    rng = np.random.default_rng(12)
    w = SweepWriter.create(tmp_path / "s", META)
    w.add_scan(0, 1.0, make_scan(rng), BEAM_DT_S)
    path = tmp_path / "s" / "scans.jsonl"
    before = path.read_bytes()
    with disk_full_halfway(monkeypatch), pytest.raises(OSError, match="No space left"):
        w.add_scan(1, 1.1, make_scan(rng), BEAM_DT_S)
    assert path.read_bytes() == before  # the half line was cut off again
    w.add_scan(1, 1.1, make_scan(rng), BEAM_DT_S)  # the same index is still free
    w.close()
    assert [s.index for s in read_sweep(tmp_path / "s").scans] == [0, 1]


def test_a_sweep_in_memory_needs_matching_pose_arrays():
    with pytest.raises(ValueError, match=r"pose_stamps_s \(3,\) and T_base_tool \(2, 4, 4\)"):
        Sweep({"format": FORMAT, "target": {"kind": "none"}}, (), np.zeros(3), np.tile(np.eye(4), (2, 1, 1)))
    empty = Sweep({"format": FORMAT, "target": {"kind": "none"}}, (), [], np.zeros((0, 4, 4)))
    assert empty.pose_stamps_s.shape == (0,) and empty.scan_stamps_s().shape == (0,)


# ----------------------------------------------------------------------------- fast scan lines


def compact(obj) -> str:
    return json.dumps(obj, separators=(",", ":"))


@pytest.mark.parametrize("case", sorted(k for k, v in BAD_LINES.items() if v[0] == "scans.jsonl"))
def test_malformed_lines_as_the_writer_lays_them_out_are_named_alike(tmp_path, case):
    # The writer's compact lines go through the reader's orjson path (cellcal/sweep.py
    # _fast_scan_line); its refusals must be the general reader's, word for word.
    name, edit, fld, reason = BAD_LINES[case]
    write_sweep(tmp_path / "s", np.random.default_rng(9))
    path = tmp_path / "s" / name
    objs = lines_of(path)
    edit(objs[2])
    path.write_text("".join(compact(o) + "\n" for o in objs))
    with pytest.raises(DatasetError) as e:
        read_sweep(tmp_path / "s")
    assert e.value.file == str(path) and e.value.line == 3 and e.value.field == fld and reason in e.value.reason


def test_fast_and_general_scan_lines_read_the_same(tmp_path):
    """Numbers that parsers are known to disagree on, a key named like the array in a nested
    object, the marker text in a string, and spaced-out JSON: the same scans either way."""
    write_sweep(tmp_path / "s", np.random.default_rng(13), n_scans=6)
    path = tmp_path / "s" / "scans.jsonl"
    objs = lines_of(path)
    tricky = [0, -0.0, 1e-300, 5e-324, 1.7976931348623157e308, 2**53 + 1, 10**22, 123456789012345678901234567890,
              0.1, 2.675, 1e16, 9007199254740993.0]
    objs[0]["scan"]["ranges_mm"] = [abs(x) for x in tricky]
    objs[0]["scan"]["rssi"] = [-x if isinstance(x, float) else x for x in tricky]
    objs[0]["scan"]["rssi"][1] = -0.0
    objs[1]["scan"]["note"] = {"ranges_mm": [1, 2, 3]}  # meta before the real array
    objs[1]["scan"] = {"note": objs[1]["scan"].pop("note"), **objs[1]["scan"]}
    objs[2]["scan"]["label"] = "\u0000r"
    text = [compact(o) for o in objs]
    text[3] = json.dumps(objs[3], indent=None)  # spaced: the general path
    text[4] = text[4].replace('"ranges_mm":[', '"ranges_mm":[ ', 1)  # a space is a number character too
    path.write_text("".join(t + "\n" for t in text))
    # Which lines take which path (the rest of this test holds both to the same result).
    assert [_fast_scan_line(t.encode()) is not None for t in text] == [True, False, False, False, True, True]
    got = read_sweep(tmp_path / "s").scans
    for obj, scan in zip(objs, got):
        want = obj["scan"]
        assert np.array_equal(scan.scan.ranges_mm, np.array(want["ranges_mm"], dtype=float))
        assert np.array_equal(scan.scan.rssi, np.array(want["rssi"], dtype=float)) if "rssi" in want else scan.scan.rssi is None
        assert scan.scan_stamp_s == obj["scan_stamp_s"] and scan.index == obj["index"]
    assert got[1].scan.meta == {"note": {"ranges_mm": [1, 2, 3]}} and got[2].scan.meta == {"label": "\x00r"}
    assert np.signbit(got[0].scan.rssi[1]) and got[0].scan.ranges_mm[3] == 5e-324
    # A repeated key inside the scan object, compact: refused as by the general reader.
    objs[5]["scan"]["step_deg"] = 1.0
    text[5] = compact(objs[5]).replace('"step_deg":1.0', '"step_deg":1.0,"step_deg":2.0')
    path.write_text("".join(t + "\n" for t in text))
    with pytest.raises(DatasetError) as e:
        read_sweep(tmp_path / "s")
    assert e.value.line == 6 and e.value.field == "step_deg" and "duplicate key" in e.value.reason


def test_a_truncated_compact_last_line_is_ignored(tmp_path):
    write_sweep(tmp_path / "s", np.random.default_rng(14), n_scans=5)
    path = tmp_path / "s" / "scans.jsonl"
    data = path.read_bytes()
    path.write_bytes(data[: data.rindex(b"]", 0, len(data) - 40)])  # cut inside the last line's rssi
    got = read_sweep(tmp_path / "s")
    assert len(got.scans) == 4 and got.truncated == ("scans.jsonl",)


# ----------------------------------------------------------------------------- planned motion


def plan(rng, start=T0 + 0.05):
    A, B = random_T(rng), random_T(rng)
    out_s = float(np.linalg.norm(B[:3, 3] - A[:3, 3])) / 250.0 + 250.0 / 2000.0
    return (PlannedSegment(A, B, start, 250.0, 2000.0), PlannedSegment(B, A, start + out_s + 0.2, 250.0, 2000.0))


def test_a_planned_motion_stands_in_for_an_empty_pose_stream(tmp_path):
    rng = np.random.default_rng(15)
    segments = plan(rng)
    meta = {**META, "motion": {**planned_motion_to_json(segments), "passes": 2}}
    with SweepWriter.create(tmp_path / "s", meta) as w:
        w.add_scan(0, T0 + 0.1, make_scan(rng), BEAM_DT_S)
    got = read_sweep(tmp_path / "s")
    assert got.pose_stamps_s.size == 0 and got.meta["motion"]["passes"] == 2
    back = got.planned_motion
    assert len(back) == 2
    for x, y in zip(back, segments):
        assert x.start_s == y.start_s and x.speed_mm_s == 250.0 and x.accel_mm_s2 == 2000.0
        assert np.abs(x.T_from - y.T_from).max() < POSE_ATOL and np.abs(x.T_to - y.T_to).max() < POSE_ATOL
    t = np.linspace(*PlannedTrack(segments).span_s, 50)
    assert np.abs(PlannedTrack(back).at(t).T_base_tool - PlannedTrack(segments).at(t).T_base_tool).max() < 1e-9
    # A motion object that only describes (no source) is kept and means no plan.
    assert Sweep({"format": FORMAT, **META, "motion": {"passes": 2}}, (), [], np.zeros((0, 4, 4))).planned_motion is None


def _motion(rng, edit):
    motion = json.loads(json.dumps(planned_motion_to_json(plan(rng))))
    edit(motion)
    return {"format": FORMAT, "target": {"kind": "none"}, "motion": motion}


BAD_PLANS = {
    "unknown source": (lambda m: m.update(source="guessed"), "motion.source", "allowed: stream, planned"),
    "no segments": (lambda m: m.pop("segments"), "motion.segments", "missing"),
    "empty segments": (lambda m: m.update(segments=[]), "motion.segments", "non-empty list"),
    "segment not object": (lambda m: m["segments"].__setitem__(1, 3), "motion.segments[1]", "needs an object"),
    "unknown segment key": (lambda m: m["segments"][0].update(zone="z10"), "motion.segments[0].zone", "unknown key"),
    "no start": (lambda m: m["segments"][1].pop("start_s"), "motion.segments[1].start_s", "missing"),
    "speed zero": (lambda m: m["segments"][0].update(speed_mm_s=0), "motion.segments[0].speed_mm_s", "not > 0"),
    "bad pose": (lambda m: m["segments"][0]["to"].update(quat_wxyz=[1, 1, 0, 0]),
                 "motion.segments[0].to.quat_wxyz", "not 1"),
    "overlap": (lambda m: m["segments"][1].update(start_s=m["segments"][0]["start_s"] + 0.01),
                "motion.segments[1].start_s", "before segment 0 ends"),
    "jump": (lambda m: m["segments"][1]["from"]["xyz_mm"].__setitem__(0, m["segments"][1]["from"]["xyz_mm"][0] + 1.0),
             "motion.segments[1].from", "must be continuous"),
    "negative ramp": (lambda m: m["segments"][0].update(ramp_mm=-1.0), "motion.segments[0].ramp_mm", "not >= 0"),
    "negative start sd": (lambda m: m["segments"][0].update(start_sd_s=-1e-3), "motion.segments[0].start_sd_s",
                          "not >= 0"),
    "gap not a bool": (lambda m: m["segments"][1].update(after_gap=1), "motion.segments[1].after_gap", "true or false"),
}


@pytest.mark.parametrize("case", sorted(BAD_PLANS))
def test_a_plan_that_cannot_be_followed_is_refused_naming_the_field(tmp_path, case):
    edit, fld, reason = BAD_PLANS[case]
    meta = _motion(np.random.default_rng(16), edit)
    SweepWriter.create(tmp_path / "s", META).close()
    (tmp_path / "s" / "sweep.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError) as e:
        read_sweep(tmp_path / "s")
    assert e.value.field == fld and reason in e.value.reason and "sweep.json" in e.value.file, str(e.value)
    with pytest.raises(DatasetError) as e:
        SweepWriter.create(tmp_path / "w", meta)
    assert e.value.field == fld


def test_the_motion_written_after_each_pass_reads_back_from_a_sweep_cut_short(tmp_path):
    """A recorder learns each pass's start after the pass (api/sweeps.py): sweep.json is rewritten
    with the motion so far, and a sweep whose writer died mid-pass reads with that motion."""
    rng = np.random.default_rng(17)
    first, second = plan(rng)
    first = PlannedSegment(first.T_from, first.T_to, first.start_s, 250.0, 2000.0, ramp_mm=4.0, start_sd_s=7e-4)
    # a third pass after an unmeasured second: from A to B again, after a gap
    second = PlannedSegment(first.T_from, first.T_to, second.start_s + 5.0, 250.0, 2000.0, after_gap=True)
    w = SweepWriter.create(tmp_path / "s", {**META, "motion": {"measured_by": "rws_position_polls", "passes": []}})
    w.add_scan(0, T0 + 0.1, make_scan(rng), BEAM_DT_S)
    assert read_sweep(tmp_path / "s").planned_motion is None  # before the first pass is measured
    w.write_motion(planned_motion_to_json([first], passes=[{"pass": 1, "reason": ""}]))
    with pytest.raises(DatasetError) as e:  # a motion that does not validate leaves sweep.json as it was
        w.write_motion({"source": "planned", "segments": []})
    assert e.value.field == "motion.segments"
    w.add_scan(1, T0 + 0.2, make_scan(rng), BEAM_DT_S)
    # the writer dies mid-line: the last scan line is cut off
    w._scans.fh.write(b'{"index": 2, "scan_stamp_s": 17')
    got = read_sweep(tmp_path / "s")
    assert got.truncated == ("scans.jsonl",) and len(got.scans) == 2
    (seg,) = got.planned_motion
    assert seg.ramp_mm == 4.0 and seg.start_sd_s == 7e-4 and not seg.after_gap
    assert got.meta["motion"]["passes"] == [{"pass": 1, "reason": ""}]  # the motion object is replaced whole
    w.close()
    w.write_motion(planned_motion_to_json([first, second]))  # after close: the last pass ends after recording
    both = read_sweep(tmp_path / "s").planned_motion
    assert [x.after_gap for x in both] == [False, True] and both[1].ramp_mm == 0.0 and both[1].start_sd_s is None
    # the second segment starts where the first began: only a gap lets a plan jump
    assert np.abs(both[1].T_from - first.T_to).max() > 1.0
    with pytest.raises(DatasetError, match="continuous"):
        w.write_motion(planned_motion_to_json([first, PlannedSegment(first.T_from, first.T_to, second.start_s, 250.0,
                                                                     2000.0)]))


def test_a_pose_line_holds_scipys_quaternion_within_1e_12():
    """The writer's poses go through cellcal.geometry.T_to_xyz_quat's closed form (scipy's formula
    written out, for the recorder's hot path): the same quaternion as scipy's Rotation, w >= 0,
    over random rotations, half turns and the identity; a matrix off orthonormal takes scipy's own."""
    from scipy.spatial.transform import Rotation

    from cellcal.geometry import T_to_xyz_quat

    def scipy_quat(R):
        x, y, z, w = Rotation.from_matrix(R).as_quat()
        q = np.array([w, x, y, z])
        return -q if q[0] < 0 else q

    Rs = list(Rotation.random(2000, random_state=5).as_matrix()) + [np.eye(3)]
    Rs += [Rotation.from_rotvec(axis * a).as_matrix() for axis in np.eye(3) for a in (math.pi, math.pi - 1e-9)]
    for R in Rs:
        line = _pose_to_line(T0, make_T(R, [1.0, -2.0, 3.0]), "poses.jsonl", 1)
        q, want = np.array(line["T_base_tool"]["quat_wxyz"]), scipy_quat(R)
        if abs(want[0]) < 1e-12:  # a half turn: q and -q are the same rotation, both with w = 0
            q = q if np.abs(q - want).max() < np.abs(q + want).max() else -q
        assert np.abs(q - want).max() < 1e-12, (R, q, want)
    off = Rs[0] + 1e-9  # off orthonormal: scipy's nearest rotation
    assert np.abs(T_to_xyz_quat(make_T(off, np.zeros(3)))[1] - scipy_quat(off)).max() == 0.0
