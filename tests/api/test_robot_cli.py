"""`cellcal robot pose|move` against the ABB controller fake, and `cellcal sim robot` as a
process: the workspace check refuses before anything is armed or moved."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import numpy as np
import pytest

from api.cli import main
from cellcal.geometry import T_to_xyz_quat
from drivers.sim.abb_controller import FakeIRC5


@pytest.fixture
def abb():
    with FakeIRC5(rws_port=0, egm_port=None, control_port=0) as fake:
        yield fake


def _args(fake, *more):
    host, port = fake.rws_address
    return ["robot", more[0], "--robot", "abb", "--host", host, "--port", str(port), *more[1:]]


def test_pose_prints_the_flange_pose(abb, capsys):
    assert main(_args(abb, "pose", "--json")) == 0
    out = json.loads(capsys.readouterr().out)
    xyz, _ = T_to_xyz_quat(abb.motion.pose())
    assert np.allclose(out["xyz_mm"], xyz, atol=1e-3)  # mm, RWS prints mm with limited digits
    assert out["state"]["connected"] and not out["state"]["armed"]  # RAPID is stopped


def test_move_outside_the_box_is_refused_before_anything_moves(abb, capsys):
    T = abb.motion.pose()
    xyz, q = T_to_xyz_quat(T)
    to = [*map(str, xyz + [0.0, 0.0, 50.0]), *map(str, q)]
    lo, hi = xyz - 10.0, xyz + 10.0  # the target is 40 mm above the box
    box = [*map(str, lo), *map(str, hi)]
    code = main(_args(abb, "move", "--to", *to, "--speed", "100", "--box", *box, "--speed-cap", "250", "--arm"))
    assert code == 4 and "above the workspace box" in capsys.readouterr().err
    st = abb.status()
    assert st["moves_started"] == 0 and st["execution"] == "stopped"  # not even armed
    assert main(_args(abb, "move", "--to", *to, "--speed", "100")) == 2  # no limits given: bad input
    box = [*map(str, lo), *map(str, hi + 100.0)]
    assert main(_args(abb, "move", "--to", *to, "--speed", "100", "--box", *box, "--speed-cap", "250", "--arm", "--json")) == 0
    out = json.loads(capsys.readouterr().out)
    assert np.allclose(out["xyz_mm"], xyz + [0, 0, 50.0], atol=0.01)  # lands within 0.01 mm
    assert abb.status()["moves_started"] == 1


def test_sim_robot_abb_prints_ready_and_stops_on_sigterm():
    p = subprocess.Popen([sys.executable, "-m", "api.cli", "sim", "robot", "--kind", "abb", "--rws-port", "0",
                          "--egm-port", "-1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = p.stdout.readline()
        assert first.startswith("abb rws http://127.0.0.1:")
        assert p.stdout.readline().strip() == "ready"
        p.send_signal(signal.SIGTERM)
        assert p.wait(20) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
