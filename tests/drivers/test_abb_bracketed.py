"""AbbRobot.bracketed_pose against the ABB controller fake without EGM (drivers/sim/abb_controller.py,
in this process): each RWS position read is where the arm was at an instant between the
request's send and the reply's arrival, checked against the fake's own time law of the move
(its motion log, drivers/sim/motion.py MotionLog), on one clock."""

from __future__ import annotations

import threading

import numpy as np

from cellcal.limits import MotionLimits
from drivers.abb.robot import AbbRobot
from drivers.sim.abb_controller import FakeIRC5
from drivers.sim.motion import Profile
from drivers.sim.truth import load_jsonl

from waiting import wait_until

WAIT_S = 60.0


def test_each_position_read_lies_on_the_moves_time_law_within_its_bracket(tmp_path):
    log = tmp_path / "motion.jsonl"
    with FakeIRC5(rws_port=0, egm_port=None, rapid_running=True, motion_log=str(log)) as fake:
        host, port = fake.rws_address
        limits = MotionLimits(np.full(3, -5000.0), np.full(3, 5000.0), 1000.0)
        robot = AbbRobot(host, limits, rws_port=port, egm_port=None)
        robot.connect()
        try:
            T0 = robot.pose().T_base_tool
            T1 = T0.copy()
            T1[:3, 3] += [120.0, -50.0, 30.0]
            moved = threading.Event()
            mover = threading.Thread(target=lambda: (robot.move_to(T1, 100.0, WAIT_S), moved.set()), daemon=True)
            mover.start()
            reads = []
            while not moved.is_set() and mover.is_alive():
                reads.append(robot.bracketed_pose())
            mover.join(WAIT_S)
            assert moved.is_set(), "the move did not end"
            reads.append(robot.bracketed_pose())
        finally:
            robot.close()
    wait_until(lambda: any(r["segment"].get("profile") for r in load_jsonl(log)), WAIT_S, "the move is logged")
    (row,) = [r for r in load_jsonl(log) if r["segment"].get("profile")]
    law = Profile.from_dict(row["segment"]["profile"])
    p0, p1 = np.array(row["T_start"])[:3, 3], np.array(row["T_end"])[:3, 3]
    wm = robot._wall_minus_mono  # the driver's stamps are monotonic + this
    assert len(reads) > 20, len(reads)
    moving = 0
    for r in reads:
        x = np.asarray(r.T_base_tool)[:3, 3]
        u = float(np.dot(x - p0, p1 - p0) / np.dot(p1 - p0, p1 - p0))
        assert np.linalg.norm(x - (p0 + u * (p1 - p0))) < 1e-3  # mm: on the line
        lo, _ = law.at(r.sent_s - wm)
        hi, _ = law.at(r.received_s - wm)
        # the arm's path parameter when the request left and when the reply came back bound the read's
        # (1e-7: the reply's 9 significant digits, about 1e-5 mm in 130 mm)
        assert lo - 1e-7 <= u <= hi + 1e-7, (lo, u, hi, r)
        moving += 0.0 < u < 1.0
    assert moving > 10, moving  # most reads were taken while it moved (1.4 s at 100 mm/s)
