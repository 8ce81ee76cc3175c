"""The cell commands of the ``cellcal`` CLI: robots, their fakes, the real demo, serve --sim.

    cellcal robot pose --robot abb|ur --host H [--port P] [--json]
    cellcal robot move --robot abb|ur --host H --to X Y Z QW QX QY QZ --speed V
                       (--config cell.toml | --box XMIN YMIN ZMIN XMAX YMAX ZMAX --speed-cap C)
    cellcal sim robot --kind abb [--host H] [--rws-port P] [--egm-port Q] ...
    cellcal sim robot --kind ur [--host H] ...
    cellcal demo [--robot abb|ur] [--poses N] [--json] [--offline | --sweep [--out DIR]]
    cellcal serve --sim [--robot abb|ur] ...

Exit status as in api.cli: 2 bad input, 4 device error or refused move.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

EXIT_DEVICE = 4

__all__ = ["add_robot_parser", "add_sim_robot_parser", "cmd_demo", "robot_from_args", "sim_robot_argv"]


def add_robot_parser(sub) -> None:
    rb = sub.add_parser("robot", help="read the pose of, or move, an ABB (RWS) or UR (RTDE) robot (exit 4 on device errors)")
    rbs = rb.add_subparsers(dest="robot_command", required=True, metavar="ACTION")
    for name, help_ in (("pose", "print the flange pose T_base_tool"), ("move", "move the flange to a pose (stop-and-go), checked against the workspace first")):
        c = rbs.add_parser(name, help=help_)
        c.add_argument("--robot", choices=("abb", "ur"), required=True)
        c.add_argument("--host", required=True, help="controller address (UR: RTDE 30004, dashboard 29999, script 30003)")
        c.add_argument("--port", type=int, help="ABB RWS port (default 80; 443 with --rws-version 2)")
        c.add_argument("--rws-version", type=int, choices=(1, 2), default=1, help="ABB: 1 = RobotWare 6, 2 = RobotWare 7")
        c.add_argument("--user", default="Default User", help="ABB RWS user")
        c.add_argument("--password", default="robotics", help="ABB RWS password")
        c.add_argument("--tool", default="tool0", help="ABB tooldata the move is made with (poses are always the flange, tool0)")
        c.add_argument("--wobj", default="wobj0", help="ABB wobjdata the move is made in")
        c.add_argument("--json", action="store_true", help="print one JSON object")
        if name == "move":
            c.add_argument("--to", type=float, nargs=7, required=True, metavar=("X", "Y", "Z", "QW", "QX", "QY", "QZ"),
                           help="target flange pose: mm and a unit quaternion, base frame")
            c.add_argument("--speed", type=float, required=True, help="TCP speed, mm/s")
            c.add_argument("--timeout", type=float, default=60.0, help="move timeout, s (default 60)")
            c.add_argument("--config", metavar="CELL_TOML", help="take the workspace box and speed cap from this config")
            c.add_argument("--box", type=float, nargs=6, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                           help="workspace box, base frame, mm (without --config)")
            c.add_argument("--speed-cap", type=float, help="speed cap, mm/s (without --config)")
            c.add_argument("--arm", action="store_true",
                           help="arm the robot first where the controller allows it (ABB: motors on, start CellCal)")
        c.set_defaults(handler=_cmd_robot)


def _limits(a):
    from cellcal.limits import MotionLimits

    if getattr(a, "config", None):
        from api.settings import limits_from_settings, load_settings

        settings = load_settings(a.config)
        if settings.robot is None:
            raise ValueError(f"--config {a.config}: has no [robot] table with the workspace box and speed cap")
        return limits_from_settings(settings)
    if getattr(a, "box", None) is None or getattr(a, "speed_cap", None) is None:
        if a.robot_command == "move":
            raise ValueError("move: give --config CELL_TOML, or both --box and --speed-cap: no move without a workspace check")
        # Reading a pose moves nothing; these limits are never consulted.
        return MotionLimits([-1e9] * 3, [1e9] * 3, 1.0)
    return MotionLimits(np.array(a.box[:3]), np.array(a.box[3:]), a.speed_cap)


def robot_from_args(a):
    """The project's driver for ``--robot`` at ``--host`` (not yet connected), opened by kind
    (drivers/registry.py)."""
    from drivers import open_robot

    options = {}
    if a.robot == "abb":
        options = dict(rws_port=a.port or (443 if a.rws_version == 2 else 80), rws_version=a.rws_version,
                       username=a.user, password=a.password, tool=a.tool, wobj=a.wobj)
    return open_robot(a.robot, a.host, _limits(a), **options)


def _pose_json(sp) -> dict:
    from cellcal.geometry import T_to_xyz_quat

    xyz, q = T_to_xyz_quat(sp.T_base_tool)
    return {"xyz_mm": xyz.tolist(), "quat_wxyz": q.tolist(), "host_stamp_s": sp.host_stamp_s,
            "controller_stamp_s": sp.controller_stamp_s}


def _cmd_robot(a) -> int:
    from drivers.errors import DriverError

    try:
        robot = robot_from_args(a)
        with robot:
            if a.robot_command == "pose":
                sp = robot.pose()
                st = robot.state()
                out = {**_pose_json(sp), "state": st.__dict__}
            else:
                from cellcal.geometry import T_from_xyz_quat
                from drivers.limits import check_move

                q = np.asarray(a.to[3:])
                n = float(np.linalg.norm(q))
                if abs(n - 1.0) > 1e-3:
                    raise ValueError(f"--to: the quaternion {q.tolist()} is not a unit quaternion (norm {n:.4g})")
                T = T_from_xyz_quat(a.to[:3], q / n)
                check_move(robot.limits, T, a.speed)  # refused before anything is armed, let alone moved
                if a.arm:
                    robot.arm()
                sp = robot.move_to(T, a.speed, a.timeout)
                out = _pose_json(sp)
    except DriverError as e:
        print(f"cellcal robot {a.robot_command}: {type(e).__name__}: {e}", file=sys.stderr)
        return EXIT_DEVICE
    if a.json:
        print(json.dumps(out))
    else:
        print("xyz_mm    " + " ".join(f"{v:.3f}" for v in out["xyz_mm"]))
        print("quat_wxyz " + " ".join(f"{v:.6f}" for v in out["quat_wxyz"]))
        if "state" in out:
            st = out["state"]
            print(f"state     connected={st['connected']} armed={st['armed']} moving={st['moving']} "
                  f"mode={st['mode']} fault={st['fault']}")
    return 0


def add_sim_robot_parser(sms) -> None:
    fr = sms.add_parser("robot", help="a fake ABB (RWS 1.0 + EGM) or UR (RTDE, dashboard, script) controller; prints `ready`",
                        description="The fake's own options follow --kind; `cellcal sim robot --kind abb --help` lists them.",
                        add_help=False)
    fr.add_argument("--kind", choices=("abb", "ur"), required=True)
    fr.add_argument("rest", nargs=argparse.REMAINDER, help="the fake's options (see --kind K --help)")
    fr.set_defaults(handler=_cmd_sim_robot)


def sim_robot_argv(argv: list[str]) -> int | None:
    """``cellcal sim robot --kind K ...``: run the fake with the rest of argv as its own options
    (argparse cannot pass options through a subcommand); None when argv is another command."""
    if argv[:2] != ["sim", "robot"]:
        return None
    rest = argv[2:]
    kind = None
    for i, word in enumerate(rest):
        if word == "--kind" and i + 1 < len(rest):
            kind, rest = rest[i + 1], rest[:i] + rest[i + 2:]
            break
        if word.startswith("--kind="):
            kind, rest = word.split("=", 1)[1], rest[:i] + rest[i + 1:]
            break
    if kind is None and any(w in ("-h", "--help") for w in rest):
        print("usage: cellcal sim robot --kind abb|ur [the fake's options]\n\n"
              "Runs a fake ABB IRC5 (RWS + EGM) or UR (RTDE, dashboard, script) controller and prints "
              "`ready`.\n`cellcal sim robot --kind abb --help` and `--kind ur --help` list each fake's options.")
        return 0
    if kind not in ("abb", "ur"):
        got = "" if kind is None else f" (got {kind!r})"
        print(f"cellcal sim robot: --kind must be abb or ur{got}; "
              "`cellcal sim robot --kind abb --help` lists the fake's options", file=sys.stderr)
        return 2
    return _cmd_sim_robot(argparse.Namespace(kind=kind, rest=rest))


def _cmd_sim_robot(a) -> int:
    if a.kind == "abb":
        from drivers.sim import abb as fake
    else:
        from drivers.sim import ur as fake
    return fake.main(list(a.rest))


def cmd_demo(a) -> int:
    """The real demo (api.demo; --sweep adds api/demo_sweep.py); --offline runs the core-only
    demo of api.cli."""
    from api.demo import DemoError, run_demo, summary

    try:
        out = run_demo(a.robot, n_poses=a.poses, seed=a.seed, quiet=a.json, sweep=a.sweep, out_dir=a.out)
    except DemoError as e:
        print(f"cellcal demo: {e}", file=sys.stderr)
        return EXIT_DEVICE
    print(json.dumps(out) if a.json else summary(out))
    return 0
