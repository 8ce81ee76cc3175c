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
