"""The fake LMS4121R's scene and clock (drivers/sim/scanner.py): the simulated cell's nozzle is
rendered where its truth says, no corner view reaches it, and the device's first-shot stamps
lag the true measuring times by the hidden offset with its jitter."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from api.simcell import CLOCK_JITTER_S, TRUE_CLOCK_OFFSET_S, cell_nozzle, reference_pose
from cellcal.scanner_model import LMS4121R
from cellcal.sim import paper_cell, sample_tool_poses
from drivers.sick.codec import decode_scandata, decode_telegram
from drivers.sick.device import SickLMS4000
from drivers.sim.scanner import FakeLMS4121R

from waiting import wait_until

U32 = 1 << 32


def _ranges_mm(fake: FakeLMS4121R) -> np.ndarray:
    """(841,) ranges (mm) of the telegram the fake sends at its fixed pose (0: no return)."""
    frame = fake.telegrams().frame(0, fake.scan_fields(0))
    sd = decode_scandata(decode_telegram(frame[8:-1]).args)
    return sd.to_scan().ranges_mm


def _base_points(T_base_tool: np.ndarray, ranges_mm: np.ndarray) -> np.ndarray:
    """(n, 3) base-frame points (mm) of the beams with a return."""
    T = T_base_tool @ paper_cell().T_tool_lidar
    ok = ranges_mm > 0
    return (ranges_mm[ok, None] * LMS4121R.directions()[ok]) @ T[:3, :3].T + T[:3, 3]


def test_a_scan_under_the_nozzle_reads_its_bottom_face_and_side_where_the_truth_puts_them():
    scene, waypoints = cell_nozzle()
    T = waypoints.mean(axis=0)  # the sweep's middle (same orientation at both ends)
    with FakeLMS4121R(port=0, nozzle=scene, T_base_tool=T) as fake:
        r = _ranges_mm(fake)
    truth = scene.true_ranges_mm(np.broadcast_to(T, (LMS4121R.n_beams, 4, 4)))
    hit = r > 0
    # Noise-free: each return is the nozzle's true range to the DIST1 resolution (0.1 mm).
    assert hit.sum() > 300
    np.testing.assert_allclose(r[hit], truth[hit], atol=0.051)
    assert np.all(r[hit] > 2400.0) and np.all(r[hit] < 3000.0)  # mm: the nozzle about 2.5 m up
    p = _base_points(T, r)
    c = scene.center_mm
    on_bottom = (np.abs(p[:, 2] - c[2]) < 0.5) & (np.hypot(*(p[:, :2] - c[:2]).T) <= scene.radius_mm + 0.5)
    assert on_bottom.sum() >= 25  # beams across the bottom face (120 mm wide at 2.5 m): 33
    rho = np.hypot(*(p[:, :2] - c[:2]).T)
    on_side = (np.abs(rho - scene.radius_mm) < 0.5) & (p[:, 2] > c[2] + 0.5) & (p[:, 2] < c[2] + scene.length_mm)
    assert on_side.sum() >= 4  # the near side, seen 300 mm off its axis: 7 beams
    # the rest of the returns is the plate the nozzle hangs from
    rest = ~on_bottom & ~on_side
    np.testing.assert_allclose(p[rest, 2], c[2] + scene.length_mm, atol=0.5)


def test_without_the_nozzle_the_same_view_sees_nothing_and_a_corner_view_is_unchanged_with_it():
    scene, waypoints = cell_nozzle()
    for T in (waypoints[0], waypoints.mean(axis=0), waypoints[1]):
        with FakeLMS4121R(port=0, T_base_tool=T) as fake:
            assert not (_ranges_mm(fake) > 0).any()  # the corner is out of range from under the nozzle
    ref = reference_pose()
    with FakeLMS4121R(port=0, T_base_tool=ref) as plain, FakeLMS4121R(port=0, T_base_tool=ref, nozzle=scene) as both:
        np.testing.assert_array_equal(_ranges_mm(plain), _ranges_mm(both))


def test_no_view_the_corner_campaign_draws_from_reaches_the_nozzle():
    scene, _ = cell_nozzle()
    poses = np.concatenate([sample_tool_poses(paper_cell(), 200, np.random.default_rng(5)), reference_pose()[None]])
    n = LMS4121R.n_beams
    for T in poses:
        t = scene.true_ranges_mm(np.broadcast_to(T, (n, 4, 4)))
        assert not np.any(t <= LMS4121R.max_range_mm)  # mm: nothing of the nozzle or its plate in range


def test_a_nozzle_seen_by_another_scanner_is_refused():
    scene, _ = cell_nozzle()
    from cellcal.simsweep import NozzleScene

    other = NozzleScene(scene.T_base_nozzle, T_tool_lidar=np.eye(4))
    with pytest.raises(ValueError, match="T_tool_lidar is not the cell's"):
        FakeLMS4121R(port=0, nozzle=other)
    with pytest.raises(ValueError, match="clock_jitter_s"):
        FakeLMS4121R(port=0, clock_jitter_s=-1e-6)


@pytest.mark.parametrize("args, what", [(["--nozzle", "0", "0", "3000", "--nozzle-diameter-mm", "-1"], "diameter_mm -1"),
                                        (["--clock-jitter-us", "5000"], "clock_jitter_s 0.005")])
def test_the_fake_process_refuses_a_bad_scene_or_clock_in_one_line(args, what):
    p = subprocess.run([sys.executable, "-m", "drivers.sim.scanner", "--port", "0", *args], capture_output=True,
                       text=True, timeout=300)  # s: a bound, not a wait
    assert p.returncode == 2 and what in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert "ready" not in p.stdout


def test_the_first_shot_stamps_lag_the_true_times_by_the_hidden_offset_and_jitter(tmp_path):
    log = tmp_path / "send.jsonl"
    with FakeLMS4121R(port=0, send_log=str(log), clock_offset_s=TRUE_CLOCK_OFFSET_S,
                      clock_jitter_s=CLOCK_JITTER_S, seed=4) as fake:
        # On the telegram itself, without a host in the loop: the first-shot stamp lags the
        # true first shot, the transmission stamp does not.
        lag_us = np.array([(fake.true_device_us(k) - fake.scan_fields(k)[2]) % U32 for k in range(3000)])
        tx_us = np.array([(fake.scan_fields(k)[3] - fake.true_device_us(k)) % U32 for k in range(3000)])
        sick = SickLMS4000(*fake.address)
        sick.connect()
        try:
            sick.start()
            got = []
            wait_until(lambda: got.extend(sick.latest().scans) or len(got) >= 600, 120.0, "600 stamped scans")
        finally:
            sick.close()
    # us: 3000 draws of sd 50 us: mean within 3 us (a 3-sigma of 0.9 us), sd within 10%
    assert abs(lag_us.mean() - TRUE_CLOCK_OFFSET_S * 1e6) < 3.0, lag_us.mean()
    assert 0.9 * CLOCK_JITTER_S * 1e6 < lag_us.std() < 1.1 * CLOCK_JITTER_S * 1e6, lag_us.std()
    assert np.all(tx_us == round(1.5e-3 * 1e6))
    # Through the real driver: its host stamps are the true measuring times (the send log's)
    # less the offset, each within the jitter and the clock map's error.
    rows = {r["time_since_startup_us"]: r for r in map(json.loads, log.read_text().splitlines())}
    err = np.array([rows[s.time_since_startup_us]["measured_s"] - s.scan_stamp_s for s in got])
    assert np.all([rows[s.time_since_startup_us]["true_us"] != s.time_since_startup_us for s in got])
    # s: at load 2, median 5.989 ms, all within 5.83..6.15 ms (the jitter and the map's delay
    # floor on loopback, which a busy host raises: it makes stamps later, the error smaller)
    assert abs(np.median(err) - TRUE_CLOCK_OFFSET_S) < 1e-3, np.median(err)
    assert np.all(err > TRUE_CLOCK_OFFSET_S - 1.5e-3) and np.all(err < TRUE_CLOCK_OFFSET_S + 6 * CLOCK_JITTER_S), err
