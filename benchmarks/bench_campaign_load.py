"""Campaigns under load, judged by the simulated cell's own truth (issue 10).

For each robot: the simulated cell as processes (api.simcell, the fakes logging when each scan
was measured and from which pose, and every motion segment), the service, CPU hogs saturating
the host, and 50 REST pollers plus 100 SSE followers reading the campaign (loopback, bounded in
time). One 30-pose stop-and-scan campaign, calibrated (joint). Every stored sample is checked
against the fakes' logs (drivers/sim/truth.py): stale = a scan measured while the arm moved, at
another pose, or cast from another pose. Prints one row per campaign:

    samples stored, targets rejected, stale and unverified samples, the result's error against
    the hidden truth, the reported sd, trusted or not, the scanner fake's refused views, the
    1-min load average (max), and the campaign's wall time.

A stale sample or a result that is wrong yet trusted (error above 0.05 deg / 0.5 mm) is
flagged with "!" and makes the exit status 1.

Run: python benchmarks/bench_campaign_load.py [--robot abb ur] [--hogs 6] [--pollers 50]
     [--followers 100] [--poses 30] [--repeat 1] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from api.simtruth import run_campaign_under_load  # noqa: E402

ROT_LIMIT_DEG, TRANS_LIMIT_MM = 0.05, 0.5


def _f(x, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--robot", nargs="+", choices=("abb", "ur"), default=["abb", "ur"])
    p.add_argument("--hogs", type=int, default=6, help="busy processes beside the cell (default 6)")
    p.add_argument("--pollers", type=int, default=50)
    p.add_argument("--followers", type=int, default=100)
    p.add_argument("--poses", type=int, default=30)
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timeout", type=float, default=900.0, help="per campaign, s")
    p.add_argument("--json", action="store_true", help="print every run's figures as JSON lines too")
    a = p.parse_args(argv)
    print(f"{os.cpu_count()} cores; {a.hogs} hogs, {a.pollers} pollers, {a.followers} SSE followers, "
          f"{a.poses} poses per campaign", flush=True)
    head = (f"{'robot':5} {'run':>3} {'state':8} {'samples':>7} {'rejected':>8} {'stale':>5} {'unverif':>7} "
            f"{'err_deg':>8} {'err_mm':>7} {'sd_deg':>7} {'sd_mm':>6} {'trusted':>7} {'refused':>7} "
            f"{'load':>5} {'time_s':>6}")
    rows, bad = [], False
    for robot in a.robot:
        for k in range(a.repeat):
            r = run_campaign_under_load(robot, hogs=a.hogs, pollers=a.pollers, followers=a.followers,
                                        n_poses=a.poses, seed=a.seed + k, campaign_timeout_s=a.timeout)
            wrong = (r.get("error_rot_deg") or 0) > ROT_LIMIT_DEG or (r.get("error_trans_mm") or 0) > TRANS_LIMIT_MM
            flag = (r.get("stale") or 0) > 0 or (wrong and r.get("trusted"))
            bad |= bool(flag)
            rows.append((r, flag))
            if a.json:
                print(json.dumps({k2: v for k2, v in r.items() if k2 != "directory"}, default=str), flush=True)
    print(head)
    for r, flag in rows:
        sc = r.get("scanner") or {}
        print(f"{r['robot']:5} {rows.index((r, flag)):>3} {str(r.get('state')):8} {_f(r.get('samples'), 'd'):>7} "
              f"{_f(r.get('rejected'), 'd'):>8} {_f(r.get('stale'), 'd'):>5} {_f(r.get('unverified'), 'd'):>7} "
              f"{_f(r.get('error_rot_deg'), '.4f'):>8} {_f(r.get('error_trans_mm'), '.3f'):>7} "
              f"{_f(r.get('sd_rot_deg'), '.4f'):>7} {_f(r.get('sd_trans_mm'), '.3f'):>6} {str(r.get('trusted')):>7} "
              f"{_f(sc.get('views_refused'), 'd'):>7} {_f(r.get('load_max'), '.1f'):>5} {_f(r.get('campaign_s'), '.0f'):>6}"
              + ("  !" if flag else ""))
    for r, _ in rows:
        for why in r.get("stale_reasons") or []:
            print(f"  {r['robot']}: {why}")
        if r.get("state") != "done":
            print(f"  {r['robot']}: campaign {r.get('state')}: {r.get('error')}")
        if r.get("trusted") is False:
            print(f"  {r['robot']}: untrusted: {r.get('untrusted_reason')}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
