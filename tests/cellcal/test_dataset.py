"""Campaign dataset cellcal.campaign/1: round trip, durability, crash recovery, rejection."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
from disk_full import disk_full_halfway

from cellcal import dataset as ds
from cellcal.dataset import (
    FORMAT,
    Campaign,
    CampaignWriter,
    Sample,
    pose_from_json,
    pose_to_json,
    read_campaign,
    sample_from_json,
    sample_to_json,
)
from cellcal.errors import DatasetError
from cellcal.fixture import FixtureKind
from cellcal.geometry import exp_so3, make_T
from cellcal.scan import Scan

META = {"fixture": {"kind": "inner-corner"}, "scanner": {"model": "LMS4121R"}, "robot": {"model": "UR10e"}}
POSE_ATOL = 1e-12  # mm and rotation entries: a pose passes through a quaternion, a few ulp off


def random_T(rng) -> np.ndarray:
    return make_T(exp_so3(rng.normal(size=3)), rng.uniform(-1500.0, 1500.0, 3))


def make_sample(index: int, rng, n_beams: int = 25, **kw) -> Sample:
    ranges = rng.uniform(100.0, 3000.0, n_beams)
    ranges[::7] = 0.0  # no return
    scan = Scan(
        ranges,
        kw.pop("start_angle_rad", math.radians(-35.0)),
        kw.pop("step_rad", math.radians(0.0833)),
        kw.pop("rssi", rng.integers(0, 255, n_beams).astype(float)),
        kw.pop("meta", {}),
    )
    kw.setdefault("robot_stamp_s", 1_700_000_000.0 + index * 0.1)
    kw.setdefault("scan_stamp_s", 1_700_000_000.0 + index * 0.1 + 0.0123)
    return Sample(index, random_T(rng), scan, **kw)


def write_campaign(path, n: int, rng, n_beams: int = 25) -> list[Sample]:
    samples = [make_sample(i, rng, n_beams) for i in range(n)]
    with CampaignWriter.create(path, META) as w:
        for s in samples:
            w.append(s)
    return samples


def assert_same_sample(a: Sample, b: Sample):
    assert a.index == b.index
    np.testing.assert_allclose(a.T_base_tool, b.T_base_tool, rtol=0, atol=POSE_ATOL)
    assert np.array_equal(a.scan.ranges_mm, b.scan.ranges_mm)  # exact
    assert a.scan.start_angle_rad == b.scan.start_angle_rad  # exact
    assert a.scan.step_rad == b.scan.step_rad
    if a.scan.rssi is None:
        assert b.scan.rssi is None
    else:
        assert np.array_equal(a.scan.rssi, b.scan.rssi)
    assert a.scan.meta == b.scan.meta
    assert a.robot_stamp_s == b.robot_stamp_s and a.scan_stamp_s == b.scan_stamp_s
    assert a.extra == b.extra


# ----------------------------------------------------------------------------- round trip


def test_round_trip_every_field(tmp_path):
    rng = np.random.default_rng(1)
    awkward = np.array([0.1 + 0.2, 1e-300, 123456.78901234567, 0.0, 2.0**52 + 1, 5e-324, 1234.0])
    samples = [
        make_sample(0, rng, meta={"device_stamp_us": 123456789, "scan_counter": 17, "note": "äö"},
                    extra={"tag": [1, 2.5, None, {"x": "y"}], "T_base_tool": {"frame": "flange", "speed": 0.25}}),
        make_sample(1, rng, rssi=None, robot_stamp_s=None, scan_stamp_s=None),
        Sample(3, random_T(rng), Scan(awkward, 0.123456789012345, -1e-3, awkward[::-1]),
               robot_stamp_s=1712345678.1234567, scan_stamp_s=-0.0),
    ]
    meta = dict(META, operator={"name": "x"}, cell=7)
    truth = random_T(rng)
    with CampaignWriter.create(tmp_path / "c", meta) as w:
        for s in samples:
            w.append(s)
        w.write_truth(truth)

    c = read_campaign(tmp_path / "c")
    assert isinstance(c, Campaign) and c.path == tmp_path / "c"
    assert c.meta == dict(meta, format=FORMAT)
    assert c.fixture_kind is FixtureKind.INNER
    assert not c.truncated_tail
    assert len(c.samples) == 3
    for a, b in zip(samples, c.samples):
        assert_same_sample(a, b)
    assert c.samples[1].scan.rssi is None and c.samples[1].robot_stamp_s is None
    np.testing.assert_allclose(c.truth_T_tool_lidar, truth, rtol=0, atol=POSE_ATOL)
    assert c.T_base_tool.shape == (3, 4, 4)
    np.testing.assert_allclose(c.T_base_tool[2], samples[2].T_base_tool, rtol=0, atol=POSE_ATOL)

    # The pose's extra keys sit inside the file's T_base_tool object, not at the top level.
    first = json.loads((tmp_path / "c" / "samples.jsonl").read_text().splitlines()[0])
    assert first["T_base_tool"]["frame"] == "flange" and "frame" not in first
    assert first["scan"]["device_stamp_us"] == 123456789 and first["tag"][3] == {"x": "y"}


def test_rewriting_a_read_campaign_reproduces_it(tmp_path):
    rng = np.random.default_rng(2)
    write_campaign(tmp_path / "a", 4, rng)
    a = read_campaign(tmp_path / "a")
    with CampaignWriter.create(tmp_path / "b", a.meta) as w:
        for s in a.samples:
            w.append(s)
    b = read_campaign(tmp_path / "b")
    assert b.meta == a.meta
    for sa, sb in zip(a.samples, b.samples):
        assert_same_sample(sa, sb)


def test_hand_written_degrees_and_integer_ranges_stay_as_written(tmp_path):
    d = tmp_path / "c"
    d.mkdir()
    (d / "campaign.json").write_text(json.dumps({"format": FORMAT, "fixture": {"kind": "outer-corner"}}))
    line = {"index": 4, "T_base_tool": {"xyz_mm": [1.5, -2, 3], "quat_wxyz": [1, 0, 0, 0]},
            "scan": {"start_angle_deg": -35.0, "step_deg": 0.0833, "ranges_mm": [0, 1200, 1201, 99999]}}
    (d / "samples.jsonl").write_text(json.dumps(line) + "\n")
    s = read_campaign(d).samples[0]
    assert s.scan.start_angle_rad == math.radians(-35.0) and s.scan.step_rad == math.radians(0.0833)
    np.testing.assert_array_equal(s.T_base_tool, make_T(np.eye(3), [1.5, -2.0, 3.0]))
    out = sample_to_json(s)
    assert out["scan"] == line["scan"]  # same decimal degrees, same integers
    assert all(type(v) is int for v in out["scan"]["ranges_mm"])
    assert out["T_base_tool"] == {"xyz_mm": [1.5, -2.0, 3.0], "quat_wxyz": [1.0, 0.0, 0.0, 0.0]}


def test_angles_round_trip_within_one_ulp_and_exactly_when_they_came_from_degrees():
    rng = np.random.default_rng(3)
    for r in rng.uniform(-math.pi, math.pi, 2000):
        r = float(r)
        # Not every double is pi/180 times a double, so 1 ulp is the best any degree value can do.
        assert abs(math.radians(ds._angle_to_deg(r)) - r) <= math.ulp(r)
    for d in np.round(rng.uniform(-180, 180, 2000), 4):
        d = float(d)
        assert ds._angle_to_deg(math.radians(d)) == d


def test_pose_and_sample_json_helpers_invert_each_other():
    rng = np.random.default_rng(4)
    T = random_T(rng)
    obj = pose_to_json(T)
    assert set(obj) == {"xyz_mm", "quat_wxyz"} and obj["quat_wxyz"][0] >= 0
    np.testing.assert_allclose(pose_from_json(obj, "f", 1, "T"), T, rtol=0, atol=POSE_ATOL)
    s = make_sample(9, rng, extra={"k": 1})
    assert_same_sample(s, sample_from_json(json.loads(json.dumps(sample_to_json(s))), "f", 1))


def test_empty_campaign_is_valid(tmp_path):
    CampaignWriter.create(tmp_path / "c", {"fixture": {"kind": "outer-corner"}}).close()
    c = read_campaign(tmp_path / "c")
    assert c.samples == () and c.T_base_tool.shape == (0, 4, 4)
    assert c.truth_T_tool_lidar is None and c.fixture_kind == "outer-corner" and not c.truncated_tail
    with CampaignWriter.open(tmp_path / "c") as w:
        assert w.next_index == 0


# ----------------------------------------------------------------------------- durability


def test_every_append_is_fsynced_and_on_disk(tmp_path, monkeypatch):
    rng = np.random.default_rng(5)
    w = CampaignWriter.create(tmp_path / "c", META)
    calls = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.append(fd), real_fsync(fd)))
    path = tmp_path / "c" / "samples.jsonl"
    for i in range(4):
        before = len(calls)
        w.append(make_sample(i, rng))
        assert len(calls) - before == 1  # exactly one fsync per sample
        # Visible to an independent reader before close: nothing sits in a user-space buffer.
        assert path.read_bytes().count(b"\n") == i + 1
    w.close()


def test_bad_append_writes_nothing_and_calls_no_fsync(tmp_path, monkeypatch):
    rng = np.random.default_rng(6)
    w = CampaignWriter.create(tmp_path / "c", META)
    w.append(make_sample(0, rng))
    path = tmp_path / "c" / "samples.jsonl"
    before = path.read_bytes()
    calls = []
    monkeypatch.setattr(os, "fsync", lambda fd: calls.append(fd))
    bad = make_sample(1, rng)
    bad.T_base_tool[0, 3] = np.nan
    with pytest.raises(DatasetError) as e:
        w.append(bad)
    assert e.value.field == "T_base_tool" and e.value.line == 2
    assert path.read_bytes() == before and calls == [] and w.next_index == 1
    w.append(make_sample(1, rng))
    assert len(read_campaign(tmp_path / "c").samples) == 2
    w.close()


def _reflected(rng):
    s = make_sample(1, rng)
    s.T_base_tool[:3, 0] *= -1
    return s


def _skewed(rng):
    s = make_sample(1, rng)
    s.T_base_tool[0, 1] += 0.01
    return s


def _with_range(rng, i, value):
    s = make_sample(1, rng)
    r = s.scan.ranges_mm.copy()  # a Scan's ranges are read-only
    r[i] = value
    scan = Scan(r, s.scan.start_angle_rad, s.scan.step_rad, rssi=s.scan.rssi, meta=s.scan.meta)
    return Sample(s.index, s.T_base_tool, scan, s.robot_stamp_s, s.scan_stamp_s, s.extra)


def _with_rssi_nan(rng):
    s = make_sample(1, rng)
    s.scan.rssi[4] = np.inf
    return s


BAD_APPENDS = {
    "index below next": (lambda rng: make_sample(0, rng), "index", "below the next index 1"),
    "negative index": (lambda rng: make_sample(-1, rng), "index", "negative"),
    "bool index": (lambda rng: Sample(True, np.eye(4), Scan(np.ones(3), 0.0, 0.1)), "index", "not an integer"),
    "reflection": (_reflected, "T_base_tool", "reflection"),
    "not orthonormal": (_skewed, "T_base_tool", "not orthonormal"),
    "wrong shape": (lambda rng: Sample(1, np.eye(3), Scan(np.ones(3), 0.0, 0.1)), "T_base_tool", "(4, 4)"),
    "nan range": (lambda rng: _with_range(rng, 3, np.nan), "scan.ranges_mm[3]", "finite range"),
    "negative range": (lambda rng: _with_range(rng, 5, -1.0), "scan.ranges_mm[5]", "finite range"),
    "inf rssi": (_with_rssi_nan, "scan.rssi[4]", "not finite"),
    "nan stamp": (lambda rng: make_sample(1, rng, scan_stamp_s=float("nan")), "scan_stamp_s", "not finite"),
    "nan in extra": (lambda rng: make_sample(1, rng, extra={"q": [1.0, float("nan")]}), "q", "strict JSON"),
    "object in meta": (lambda rng: make_sample(1, rng, meta={"o": object()}), "scan.o", "strict JSON"),
    "extra clashes": (lambda rng: make_sample(1, rng, extra={"index": 3}), "extra['index']", "clashes"),
    "meta clashes": (lambda rng: make_sample(1, rng, meta={"step_deg": 3}), "scan.meta['step_deg']", "clashes"),
    "pose extra clashes": (lambda rng: make_sample(1, rng, extra={"T_base_tool": {"xyz_mm": 1}}),
                           "extra.T_base_tool.xyz_mm", "clashes"),
}


@pytest.mark.parametrize("case", sorted(BAD_APPENDS))
def test_append_rejects_bad_samples(tmp_path, case):
    make, fld, reason = BAD_APPENDS[case]
    rng = np.random.default_rng(7)
    with CampaignWriter.create(tmp_path / "c", META) as w:
        w.append(make_sample(0, rng))
        size = (tmp_path / "c" / "samples.jsonl").stat().st_size
        with pytest.raises(DatasetError) as e:
            w.append(make(rng))
        assert e.value.field == fld and reason in e.value.reason, str(e.value)
        assert e.value.line == 2 and "samples.jsonl:2" in str(e.value)
        assert (tmp_path / "c" / "samples.jsonl").stat().st_size == size
        assert w.next_index == 1


def test_numpy_values_in_meta_are_written_as_json(tmp_path):
    rng = np.random.default_rng(8)
    with CampaignWriter.create(tmp_path / "c", META) as w:
        w.append(make_sample(np.int64(0), rng, meta={"counter": np.uint32(5), "v": np.array([1.5, 2.0])}))
    s = read_campaign(tmp_path / "c").samples[0]
    assert s.index == 0 and s.scan.meta == {"counter": 5, "v": [1.5, 2.0]}


def test_indices_may_skip_but_must_increase(tmp_path):
    rng = np.random.default_rng(9)
    with CampaignWriter.create(tmp_path / "c", META) as w:
        w.append(make_sample(2, rng))
        w.append(make_sample(5, rng))
        assert w.next_index == 6
    assert [s.index for s in read_campaign(tmp_path / "c").samples] == [2, 5]


def test_writer_lifecycle(tmp_path):
    rng = np.random.default_rng(10)
    w = CampaignWriter.create(tmp_path / "c", META)
    w.close()
    w.close()  # twice is safe
    assert w.closed
    with pytest.raises(ValueError, match="after close"):
        w.append(make_sample(0, rng))
    with pytest.raises(ValueError, match="after close"):
        w.write_truth(np.eye(4))
    with CampaignWriter.open(tmp_path / "c") as w2:
        pass
    assert w2.closed


def test_create_validates_meta_and_fills_format(tmp_path):
    with pytest.raises(DatasetError, match="fixture.kind"):
        CampaignWriter.create(tmp_path / "a", {"fixture": {"kind": "flat"}})
    with pytest.raises(DatasetError, match="fixture"):
        CampaignWriter.create(tmp_path / "b", {"scanner": {}})
    with pytest.raises(DatasetError, match="cellcal.campaign/0"):
        CampaignWriter.create(tmp_path / "c", dict(META, format="cellcal.campaign/0"))
    assert not (tmp_path / "a").exists() and not (tmp_path / "c").exists()  # nothing made
    CampaignWriter.create(tmp_path / "d" / "deeper", META).close()
    on_disk = json.loads((tmp_path / "d" / "deeper" / "campaign.json").read_text())
    assert on_disk == dict(META, format=FORMAT)


def test_create_refuses_existing_campaign_unless_exist_ok(tmp_path):
    rng = np.random.default_rng(11)
    write_campaign(tmp_path / "c", 2, rng)
    with CampaignWriter.open(tmp_path / "c") as w:
        w.write_truth(np.eye(4))
    with pytest.raises(DatasetError, match="already holds a campaign"):
        CampaignWriter.create(tmp_path / "c", META)
    assert len(read_campaign(tmp_path / "c").samples) == 2  # untouched by the refusal
    (tmp_path / "empty").mkdir()
    CampaignWriter.create(tmp_path / "empty", META).close()  # an empty directory is no campaign
    with CampaignWriter.create(tmp_path / "c", dict(META, fixture={"kind": "outer-corner"}), exist_ok=True) as w:
        assert w.next_index == 0
    c = read_campaign(tmp_path / "c")
    assert c.samples == () and c.truth_T_tool_lidar is None and c.fixture_kind == "outer-corner"


def test_json_files_are_replaced_atomically(tmp_path, monkeypatch):
    rng = np.random.default_rng(12)
    w = CampaignWriter.create(tmp_path / "c", META)
    first = random_T(rng)
    w.write_truth(first)

    def failing_replace(src, dst):
        raise OSError("disk gone")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError, match="disk gone"):
        w.write_truth(random_T(rng))
    monkeypatch.undo()
    # The old truth survives whole and no temporary file is left behind.
    np.testing.assert_allclose(read_campaign(tmp_path / "c").truth_T_tool_lidar, first, rtol=0, atol=POSE_ATOL)
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == ["campaign.json", "samples.jsonl", "truth.json"]
    with pytest.raises(DatasetError, match="T_tool_lidar"):
        w.write_truth(np.diag([1.0, 1.0, -1.0, 1.0]))
    w.close()


# ----------------------------------------------------------------------------- crash and resume


def test_truncated_last_line_is_ignored_and_flagged(tmp_path):
    rng = np.random.default_rng(13)
    write_campaign(tmp_path / "c", 3, rng)
    path = tmp_path / "c" / "samples.jsonl"
    whole = (json.dumps(sample_to_json(make_sample(3, rng))) + "\n").encode()
    with open(path, "ab") as fh:
        fh.write(whole[: len(whole) // 2])
    c = read_campaign(tmp_path / "c")
    assert [s.index for s in c.samples] == [0, 1, 2] and c.truncated_tail


def test_clean_file_is_not_flagged(tmp_path):
    write_campaign(tmp_path / "c", 2, np.random.default_rng(14))
    assert not read_campaign(tmp_path / "c").truncated_tail


def test_crash_simulation_garbage_tail_keeps_the_five_samples(tmp_path):
    rng = np.random.default_rng(15)
    samples = write_campaign(tmp_path / "c", 5, rng)
    with open(tmp_path / "c" / "samples.jsonl", "ab") as fh:
        fh.write(b'{"index": 5, "T_base_tool": {"xyz_mm": [1.0, 2.\xe2\x82')  # cut inside a UTF-8 char
    c = read_campaign(tmp_path / "c")
    assert c.truncated_tail and len(c.samples) == 5
    for a, b in zip(samples, c.samples):
        assert_same_sample(a, b)


def test_resume_cuts_the_partial_line_and_continues(tmp_path):
    rng = np.random.default_rng(16)
    samples = write_campaign(tmp_path / "c", 3, rng)
    path = tmp_path / "c" / "samples.jsonl"
    complete = path.read_bytes()
    with open(path, "ab") as fh:
        fh.write(b'{"index": 3, "scan": {"ranges_mm": [1.0, 2')
    with CampaignWriter.open(tmp_path / "c") as w:
        assert path.read_bytes() == complete  # exactly the partial line is gone
        assert w.next_index == 3
        samples.append(make_sample(3, rng))
        w.append(samples[-1])
        with pytest.raises(DatasetError, match="samples.jsonl:5: field 'index'"):
            w.append(make_sample(3, rng))  # the writer counts lines after the cut
    c = read_campaign(tmp_path / "c")
    assert not c.truncated_tail and [s.index for s in c.samples] == [0, 1, 2, 3]
    for a, b in zip(samples, c.samples):
        assert_same_sample(a, b)


def test_resume_keeps_a_complete_last_line_that_lost_its_newline(tmp_path):
    rng = np.random.default_rng(17)
    write_campaign(tmp_path / "c", 3, rng)
    path = tmp_path / "c" / "samples.jsonl"
    path.write_bytes(path.read_bytes()[:-1])  # died between the object and its newline
    c = read_campaign(tmp_path / "c")
    assert len(c.samples) == 3 and not c.truncated_tail
    with CampaignWriter.open(tmp_path / "c") as w:
        assert w.next_index == 3
        w.append(make_sample(3, rng))
    assert [s.index for s in read_campaign(tmp_path / "c").samples] == [0, 1, 2, 3]


def test_resume_refuses_a_malformed_campaign(tmp_path):
    write_campaign(tmp_path / "c", 2, np.random.default_rng(18))
    path = tmp_path / "c" / "samples.jsonl"
    path.write_bytes(b"\n" + path.read_bytes())
    before = path.read_bytes()
    with pytest.raises(DatasetError, match="blank line"):
        CampaignWriter.open(tmp_path / "c")
    assert path.read_bytes() == before


# ----------------------------------------------------------------------------- malformed samples


def _good_lines(rng) -> list[dict]:
    return [sample_to_json(make_sample(i, rng, n_beams=20)) for i in range(3)]


def _set(path, value):
    """Mutator of a line's object: set the value at a key path (ints index lists); _DELETE deletes."""

    def mutate(obj):
        *head, last = path
        for key in head:
            obj = obj[key]
        if value is _DELETE:
            del obj[last]
        else:
            obj[last] = value

    return mutate


_DELETE = object()

# name: (line to damage (1-based), mutator of that line's object or raw text, field, words in reason)
BAD_LINES = {
    "range not a number": (2, _set(("scan", "ranges_mm", 12), "abc"), "scan.ranges_mm[12]", 'not a number ("abc")'),
    "range a boolean": (2, _set(("scan", "ranges_mm", 1), True), "scan.ranges_mm[1]", "not a number (true)"),
    "range null": (2, _set(("scan", "ranges_mm", 0), None), "scan.ranges_mm[0]", "not a number (null)"),
    "range negative": (2, _set(("scan", "ranges_mm", 3), -4.5), "scan.ranges_mm[3]", "negative"),
    "range NaN": (2, _set(("scan", "ranges_mm", 4), float("nan")), "scan.ranges_mm[4]", "not finite"),
    "range Infinity": (3, _set(("scan", "ranges_mm", 19), float("inf")), "scan.ranges_mm[19]", "not finite"),
    "range huge int": (2, _set(("scan", "ranges_mm", 2), 10**400), "scan.ranges_mm[2]", "not finite"),
    "ranges not a list": (2, _set(("scan", "ranges_mm"), "1,2"), "scan.ranges_mm", "got a string"),
    "quat 3 numbers": (2, _set(("T_base_tool", "quat_wxyz"), [1, 0, 0]), "T_base_tool.quat_wxyz",
                       "needs 4 numbers, got 3"),
    "quat zero": (2, _set(("T_base_tool", "quat_wxyz"), [0, 0, 0, 0]), "T_base_tool.quat_wxyz", "unit quaternion"),
    "quat not unit": (2, _set(("T_base_tool", "quat_wxyz"), [1, 0, 0, 0.5]), "T_base_tool.quat_wxyz", "norm"),
    "xyz string": (2, _set(("T_base_tool", "xyz_mm", 1), "x"), "T_base_tool.xyz_mm[1]", "not a number"),
    "xyz NaN": (2, _set(("T_base_tool", "xyz_mm", 2), float("nan")), "T_base_tool.xyz_mm[2]", "not finite"),
    "pose not object": (2, _set(("T_base_tool",), [1, 2, 3]), "T_base_tool", "needs an object, got a list"),
    "index backwards": (3, _set(("index",), 0), "index", "0 follows 1 (indices must increase)"),
    "index duplicate": (3, _set(("index",), 1), "index", "duplicate index 1 (also on line 2)"),
    "index string": (2, _set(("index",), "1"), "index", 'not an integer ("1")'),
    "index float": (2, _set(("index",), 1.0), "index", "not an integer"),
    "index negative": (1, _set(("index",), -1), "index", "negative"),
    "rssi length": (2, _set(("scan", "rssi"), [1.0, 2.0]), "scan.rssi", "has 2 values but scan.ranges_mm has 20"),
    "rssi string": (2, _set(("scan", "rssi", 5), "hi"), "scan.rssi[5]", "not a number"),
    "step zero": (2, _set(("scan", "step_deg"), 0), "scan.step_deg", "is 0"),
    "step string": (2, _set(("scan", "step_deg"), "0.1"), "scan.step_deg", "not a number"),
    "start NaN": (2, _set(("scan", "start_angle_deg"), float("nan")), "scan.start_angle_deg", "not finite"),
    "stamp string": (2, _set(("robot_stamp_s",), "now"), "robot_stamp_s", "not a number"),
    "scan not object": (2, _set(("scan",), 5), "scan", "needs an object, got a number"),
    "missing index": (2, _set(("index",), _DELETE), "index", "missing"),
    "missing pose": (2, _set(("T_base_tool",), _DELETE), "T_base_tool", "missing"),
    "missing xyz": (2, _set(("T_base_tool", "xyz_mm"), _DELETE), "T_base_tool.xyz_mm", "missing"),
    "missing quat": (2, _set(("T_base_tool", "quat_wxyz"), _DELETE), "T_base_tool.quat_wxyz", "missing"),
    "missing scan": (2, _set(("scan",), _DELETE), "scan", "missing"),
    "missing start": (2, _set(("scan", "start_angle_deg"), _DELETE), "scan.start_angle_deg", "missing"),
    "missing step": (2, _set(("scan", "step_deg"), _DELETE), "scan.step_deg", "missing"),
    "missing ranges": (2, _set(("scan", "ranges_mm"), _DELETE), "scan.ranges_mm", "missing"),
    "NaN in an extra": (2, _set(("extra_key",), [float("nan")]), "extra_key", "strict JSON"),
    "not an object": (2, "[1, 2, 3]", None, "not a JSON object (got a list)"),
    "a bare number": (2, "42", None, "not a JSON object (got a number)"),
    "invalid JSON inside": (2, '{"index": 1, ', None, "not valid JSON"),
    "invalid JSON first": (1, "{oops}", None, "not valid JSON"),
    "blank line inside": (2, "", None, "blank line"),
    "whitespace line inside": (2, "   \t", None, "blank line"),
    "duplicate key": (2, '{"index": 1, "index": 2}', "index", "duplicate key"),
}


@pytest.mark.parametrize("case", sorted(BAD_LINES))
def test_malformed_sample_line_is_rejected_with_line_and_field(tmp_path, case):
    number, damage, fld, reason = BAD_LINES[case]
    rng = np.random.default_rng(19)
    d = tmp_path / "c"
    CampaignWriter.create(d, META).close()
    objs = _good_lines(rng)
    texts = [json.dumps(o) for o in objs]
    if isinstance(damage, str):
        texts[number - 1] = damage
    else:
        damage(objs[number - 1])
        texts[number - 1] = json.dumps(objs[number - 1])  # json writes NaN/Infinity: a bad writer's file
    (d / "samples.jsonl").write_text("\n".join(texts) + "\n")
    with pytest.raises(DatasetError) as e:
        read_campaign(d)
    err = e.value
    assert err.line == number and err.field == fld and reason in err.reason, str(err)
    assert err.file == str(d / "samples.jsonl")
    assert f"samples.jsonl:{number}" in str(err)
    if fld:
        assert f"field '{fld}'" in str(err)


def test_message_format_matches_the_brief(tmp_path):
    d = tmp_path / "c"
    CampaignWriter.create(d, META).close()
    objs = _good_lines(np.random.default_rng(20))
    objs[1]["scan"]["ranges_mm"][12] = "abc"
    (d / "samples.jsonl").write_text("".join(json.dumps(o) + "\n" for o in objs))
    with pytest.raises(DatasetError) as e:
        read_campaign(d)
    assert str(e.value) == f"{d / 'samples.jsonl'}:2: field 'scan.ranges_mm[12]': not a number (\"abc\")"


@pytest.mark.parametrize(
    "tail, line, reason",
    [
        (b"{bad}\n", 4, "not valid JSON"),  # newline-terminated: it was finished, so it is an error
        (b"[1]", 4, "not a JSON object"),  # unterminated but parses: a complete (bad) line
        (b"\n", 4, "blank line"),  # a second trailing newline is a blank last line
        (b"\n\n", 4, "blank line"),
    ],
)
def test_only_an_unparseable_unterminated_last_line_counts_as_truncated(tmp_path, tail, line, reason):
    write_campaign(tmp_path / "c", 3, np.random.default_rng(21))
    with open(tmp_path / "c" / "samples.jsonl", "ab") as fh:
        fh.write(tail)
    with pytest.raises(DatasetError) as e:
        read_campaign(tmp_path / "c")
    assert e.value.line == line and reason in e.value.reason, str(e.value)


def test_invalid_utf8_inside_the_file_is_an_error(tmp_path):
    write_campaign(tmp_path / "c", 2, np.random.default_rng(22))
    path = tmp_path / "c" / "samples.jsonl"
    lines = path.read_bytes().split(b"\n")
    lines[0] = lines[0][:-1] + b', "x": "\xff"}'
    path.write_bytes(b"\n".join(lines))
    with pytest.raises(DatasetError) as e:
        read_campaign(tmp_path / "c")
    assert e.value.line == 1 and "UTF-8" in e.value.reason


# ----------------------------------------------------------------------------- malformed files


def _campaign_dir(tmp_path, campaign_text: str | None, truth_text: str | None = None):
    d = tmp_path / "c"
    d.mkdir()
    if campaign_text is not None:
        (d / "campaign.json").write_text(campaign_text)
    (d / "samples.jsonl").write_text("")
    if truth_text is not None:
        (d / "truth.json").write_text(truth_text)
    return d


GOOD_META = json.dumps({"format": FORMAT, "fixture": {"kind": "inner-corner"}})

BAD_FILES = {
    "campaign.json missing": (None, None, "campaign.json", None, "missing"),
    "campaign.json not JSON": ('{"format": ', None, "campaign.json", None, "not valid JSON"),
    "campaign.json a list": ("[]", None, "campaign.json", None, "needs a JSON object"),
    "format missing": ('{"fixture": {"kind": "inner-corner"}}', None, "campaign.json", "format", "missing"),
    "format other": (json.dumps({"format": "cellcal.campaign/2", "fixture": {"kind": "inner-corner"}}), None,
                     "campaign.json", "format", '"cellcal.campaign/2"'),
    "fixture missing": (json.dumps({"format": FORMAT}), None, "campaign.json", "fixture",
                        "inner-corner, outer-corner"),
    "kind missing": (json.dumps({"format": FORMAT, "fixture": {}}), None, "campaign.json", "fixture.kind",
                     "missing; allowed: inner-corner, outer-corner"),
    "kind unknown": (json.dumps({"format": FORMAT, "fixture": {"kind": "flat"}}), None, "campaign.json",
                     "fixture.kind", 'is "flat"; allowed: inner-corner, outer-corner'),
    "truth not JSON": (GOOD_META, "{", "truth.json", None, "not valid JSON"),
    "truth without pose": (GOOD_META, "{}", "truth.json", "T_tool_lidar", "missing"),
    "truth bad quat": (GOOD_META, json.dumps({"T_tool_lidar": {"xyz_mm": [0, 0, 0], "quat_wxyz": [1, 0]}}),
                       "truth.json", "T_tool_lidar.quat_wxyz", "needs 4 numbers, got 2"),
    "truth a list": (GOOD_META, "[]", "truth.json", None, "needs an object"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_malformed_campaign_and_truth_files_are_rejected(tmp_path, case):
    campaign_text, truth_text, file, fld, reason = BAD_FILES[case]
    d = _campaign_dir(tmp_path, campaign_text, truth_text)
    with pytest.raises(DatasetError) as e:
        read_campaign(d)
    assert e.value.file == str(d / file) and e.value.field == fld and reason in e.value.reason, str(e.value)


def test_campaign_json_spells_the_two_corners_as_the_fixture_kind_values():
    assert [k.value for k in FixtureKind] == ["inner-corner", "outer-corner"] and FORMAT == "cellcal.campaign/1"


def test_missing_directory_and_missing_samples_file(tmp_path):
    with pytest.raises(DatasetError) as e:
        read_campaign(tmp_path / "nope")
    assert e.value.file == str(tmp_path / "nope") and "does not exist" in e.value.reason
    d = _campaign_dir(tmp_path, GOOD_META)
    (d / "samples.jsonl").unlink()
    with pytest.raises(DatasetError) as e:
        read_campaign(d)
    assert e.value.file == str(d / "samples.jsonl") and "missing" in e.value.reason
    with pytest.raises(DatasetError, match="not a directory"):
        read_campaign(d / "campaign.json")


def test_a_failed_append_leaves_no_partial_line_nor_hole(tmp_path, monkeypatch):
    rng = np.random.default_rng(13)
    w = CampaignWriter.create(tmp_path / "c", META)
    w.append(make_sample(0, rng))
    path = tmp_path / "c" / "samples.jsonl"
    before = path.read_bytes()
    with disk_full_halfway(monkeypatch), pytest.raises(OSError, match="No space left"):
        w.append(make_sample(1, rng))
    assert path.read_bytes() == before
    w.append(make_sample(1, rng))  # written where the cut line began, not after a hole of NULs
    w.close()
    assert len(read_campaign(tmp_path / "c").samples) == 2
