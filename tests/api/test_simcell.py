"""api.simcell.reserve_ur_host: parallel simulated cells never share the UR fake's address,
even while one cell's fake is "down" and has closed its fixed ports."""

import subprocess
import sys

from api.simcell import reserve_ur_host


def test_a_reserved_address_is_not_handed_out_again_until_released():
    # a band of its own, so that cells of other tests running at the same time are not involved
    host_a, lock_a = reserve_ur_host(230, 240)
    host_b, lock_b = reserve_ur_host(230, 240)
    try:
        # nothing listens on host_a's ports (as with a fake that is down), yet it stays reserved
        assert host_a != host_b
        lock_b.close()
        host_c, lock_c = reserve_ur_host(230, 240)
        assert host_c == host_b  # released: the lowest free address again
        lock_c.close()
    finally:
        lock_a.close()
        lock_b.close()


def test_the_reservation_holds_across_processes_and_ends_with_its_process():
    host_a, lock_a = reserve_ur_host(241, 245)
    try:
        code = "from api.simcell import reserve_ur_host; print(reserve_ur_host(241, 245)[0])"
        other = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
        assert other.returncode == 0, other.stderr
        assert other.stdout.strip() != host_a
    finally:
        lock_a.close()
    # that process ended, and with it its reservation: the same address is free again
    again = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert again.stdout.strip() == host_a


def test_the_cells_scanner_sees_the_nozzle_and_stamps_with_the_hidden_clock_offset(tmp_path):
    """The scanner process of a simulated cell gets the cell's nozzle and its hidden clock offset
    (api.simcell.cell_nozzle, TRUE_CLOCK_OFFSET_S, CLOCK_JITTER_S): its status names the scene,
    and the scans it sends carry first-shot stamps that lag the true first shots (its send log's
    ``true_us``) by the offset, with the jitter's spread."""
    import json

    import numpy as np

    from api.simcell import CLOCK_JITTER_S, TRUE_CLOCK_OFFSET_S, SimCellProcesses
    from api.simtruth import control_command
    from drivers.sick.device import SickLMS4000

    from waiting import wait_until

    with SimCellProcesses("abb", noise_mm=0.0, seed=3, log_dir=tmp_path, startup_timeout_s=120.0) as cell:
        assert control_command(cell.scanner_control, {"cmd": "status"})["scene"] == ["corner", "nozzle"]
        sick = SickLMS4000(*cell.scanner)
        sick.connect()
        try:
            sick.start()
            got = []
            wait_until(lambda: got.extend(sick.latest().scans) or len(got) >= 400, 120.0, "400 stamped scans")
        finally:
            sick.close()
    rows = [json.loads(line) for line in cell.send_log.read_text().splitlines() if line.strip()]
    lag_us = np.array([(r["true_us"] - r["time_since_startup_us"]) % (1 << 32) for r in rows])
    assert lag_us.size >= 400
    # us: the mean of >= 400 draws of sd 50 us is within 8 us (3.2 standard errors) of the offset
    assert abs(lag_us.mean() - TRUE_CLOCK_OFFSET_S * 1e6) < 8.0, lag_us.mean()
    assert 0.8 * CLOCK_JITTER_S * 1e6 < lag_us.std() < 1.2 * CLOCK_JITTER_S * 1e6, lag_us.std()
