"""The simulated cell's own truth about a stored campaign: was each sample's scan measured while
the arm stood still at that sample's pose?

The fakes log what really happened: the scanner fake, per scan telegram, when the scan was
measured and from which flange position its view was cast (``--send-log``, drivers/sim/scanner.py);
the robot fakes, per motion segment, when it started and ended and between which poses
(``--motion-log``, drivers/sim/motion.py MotionLog). Both on the host wall clock. A sample names
its scans by ``extra.scan_device_us`` (their ``time_since_startup_us``) or, in campaigns stored without them,
only by ``extra.scan_counters`` (u16, matched nearest to the sample's ``scan_stamp_s``).

A sample is **stale** if any of its scans was measured while the arm moved, or at rest at
another pose than the sample's (before the arm settled at the target, or after the next move
began), or was cast from another pose than the sample's, or from a moving arm. A sample whose
scans are not all in the send log is **unverified** (counted apart, never called fresh).

    python -m drivers.sim.truth CAMPAIGN_DIR --send-log FILE --motion-log FILE [--json]

prints one line per sample (or the report as JSON) and exits 0 when no sample is stale and all
are verified, 1 when one is stale or unverified, 2 on bad input.
"""

from __future__ import annotations

import argparse
import bisect
import json
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from cellcal.dataset import read_campaign
from cellcal.geometry import rotation_error_deg

__all__ = ["ScanTruth", "SampleTruth", "TruthReport", "check_campaign", "load_jsonl", "pose_stamp_lag_s", "scan_stamp_lag_s",
           "true_time_offset_s",
           "main"]

U32 = 1 << 32
#: A u16 scan counter is matched to a send-log row only within this many seconds of the
#: sample's stamp (the counter wraps every 109 s at 600 Hz).
COUNTER_WINDOW_S = 30.0


class TruthError(ValueError):
    """A log or campaign the checker cannot read (file and line named)."""


@dataclass(frozen=True)
class ScanTruth:
    """One scan of a sample as the fakes logged it. ``measured_s``: host wall clock, s;
    ``view_xyz_mm``: flange position (3,) its view was cast from; ``reason``: why it is stale
    (None: fresh); ``lag_after_settle_s``: measured this long after the arm came to rest
    (None when not at rest)."""

    scan_counter: int
    device_us: int | None
    measured_s: float | None
    view_xyz_mm: tuple[float, float, float] | None
    moving: bool | None
    reason: str | None
    lag_after_settle_s: float | None = None


@dataclass(frozen=True)
class SampleTruth:
    index: int
    target_index: int | None
    stale: bool
    verified: bool
    reasons: tuple[str, ...]
    scans: tuple[ScanTruth, ...]
    #: ``extra.settle_device_us`` on the wall clock minus when the arm truly came to rest, s
    #: (positive: the runner's settle point was after the true settle; None if not stored).
    settle_error_s: float | None = None
    #: Distance (mm, deg) of the sample's stored pose from the nearest pose the arm truly came
    #: to rest at: about 0 when the controller reported a true settled pose (a stale or
    #: interpolated pose reading shows here, apart from stale scans).
    pose_offset_mm: float | None = None
    pose_offset_deg: float | None = None


@dataclass(frozen=True)
class TruthReport:
    campaign: str
    samples: tuple[SampleTruth, ...] = field(default_factory=tuple)

    @property
    def stale(self) -> int:
        return sum(s.stale for s in self.samples)

    @property
    def unverified(self) -> int:
        return sum(not s.verified for s in self.samples)

    def to_dict(self) -> dict:
        return {"campaign": self.campaign, "samples_checked": len(self.samples), "stale": self.stale,
                "unverified": self.unverified, "samples": [asdict(s) for s in self.samples]}


def pose_stamp_lag_s(stamps_s, xyz_mm, motion_rows: list[dict]) -> np.ndarray:
    """How late each pose's stamp is against when the arm really was there, s (stamp minus true
    time): (L,) for the poses stamped while a logged segment cruised (at least half its speed,
    where position tells time well). ``stamps_s`` (P,) host wall s and ``xyz_mm`` (P, 3) base
    frame: a sweep's poses.jsonl; ``motion_rows``: the robot fake's motion log (its ``segment``
    time law, drivers/sim/motion.py MotionLog). A sweep's time offset is the scanner's hidden
    clock offset plus this lag: the pose clock is the controller's mapped by the lower envelope
    of its messages' arrival (drivers/clock.py), which keeps the least latency in."""
    from drivers.sim.motion import Segment

    stamps = np.asarray(stamps_s, dtype=float).reshape(-1)
    xyz = np.asarray(xyz_mm, dtype=float).reshape(-1, 3)
    lags = []
    for row in motion_rows:
        seg_d = row.get("segment")
        if not seg_d or seg_d.get("profile") is None:
            continue
        seg = Segment.from_dict(seg_d)
        L2 = float(seg.dp @ seg.dp)
        if L2 < 1.0:
            continue
        wall_minus_mono = float(row["start_s"]) - float(row["start_mono"])
        sel = np.flatnonzero((stamps > float(row["start_s"])) & (stamps < float(row["end_s"])))
        for i in sel:
            t_stamp = stamps[i] - wall_minus_mono
            u, du = seg.profile.at(t_stamp)
            if du < 0.5 * seg.profile.v:
                continue
            u_seen = float((xyz[i] - seg.T0[:3, 3]) @ seg.dp) / L2
            t = t_stamp
            for _ in range(4):  # Newton on the time law: when was the arm at u_seen
                t -= (u - u_seen) / du
                u, du = seg.profile.at(t)
                if du <= 0:
                    break
            lags.append(t_stamp - t)
    return np.asarray(lags, dtype=float)


def scan_stamp_lag_s(scan_stamps_s, send_rows: list[dict], hidden_offset_s: float, rate_hz: float = 600.0) -> np.ndarray:
    """How late each scan's host stamp is against its true first shot once the scanner's hidden
    ``hidden_offset_s`` is taken off, s: (S,) for the scans whose true first shot in the fake's
    send log (``measured_s``, host wall s) lies within a quarter scan period of stamp + offset.
    ``scan_stamps_s`` (S,): a sweep's scans.jsonl ``scan_stamp_s``. What is left is the per-scan
    jitter and the host's mapping of the device clock (cellcal/timesync.py)."""
    stamps = np.asarray(scan_stamps_s, dtype=float).reshape(-1) + float(hidden_offset_s)
    measured = np.sort(np.array([float(r["measured_s"]) for r in send_rows]))
    if measured.size == 0 or stamps.size == 0:
        return np.zeros(0)
    j = np.clip(np.searchsorted(measured, stamps), 1, measured.size - 1)
    j = np.where(np.abs(measured[j - 1] - stamps) < np.abs(measured[j] - stamps), j - 1, j)
    lag = stamps - measured[j]
    return lag[np.abs(lag) < 0.25 / rate_hz]


def true_time_offset_s(sweep, send_log, motion_log, hidden_offset_s: float) -> float:
    """The true time_offset_s of a sweep recorded over the fakes, s: what the scan clock and the
    pose clock really differ by, as the host maps them. That is the scanner's hidden offset plus
    how late the pose stamps are (the least latency the controller clock's lower envelope keeps
    in, drivers/clock.py) less how late the scan stamps are (the device clock's mapping),
    measured against the fakes' motion and send logs. sweep: a cellcal.sweep.Sweep; the logs:
    paths (api.simcell.SimCellProcesses(log_dir=...)). TruthError when the logs match too few
    poses (100) or scans (90 %) to say."""
    lag = pose_stamp_lag_s(sweep.pose_stamps_s, sweep.T_base_tool[:, :3, 3], load_jsonl(motion_log))
    scan_lag = scan_stamp_lag_s([x.scan_stamp_s for x in sweep.scans], load_jsonl(send_log), hidden_offset_s)
    if lag.size < 100 or scan_lag.size < 0.9 * len(sweep.scans):
        raise TruthError(f"the fakes' logs match {lag.size} poses (need 100) and {scan_lag.size} of "
                         f"{len(sweep.scans)} scans (need 90 %): the sweep's true clock offset cannot be told")
    return float(hidden_offset_s) + float(np.median(lag)) - float(np.mean(scan_lag))


def load_jsonl(path) -> list[dict]:
    """The JSON objects of a JSON-lines log; a truncated last line (a fake still writing) is
    ignored, any other bad line raises TruthError naming file and line."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as e:
        raise TruthError(f"{path}: cannot read: {e}") from e
    rows = []
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as e:
            if i == len(lines):
                break
            raise TruthError(f"{path}:{i}: not JSON: {e}") from e
        if not isinstance(obj, dict):
            raise TruthError(f"{path}:{i}: expected a JSON object, got {type(obj).__name__}")
        rows.append(obj)
    return rows


def _need(row: dict, key: str, path, i: int):
    if key not in row:
        raise TruthError(f"{path}: row {i}: missing {key!r}")
    return row[key]


class _Motion:
    """The motion log as intervals: segments [start_s, end_s] and the rests between them."""

    def __init__(self, rows: list[dict], path):
        segs = []
        for i, r in enumerate(rows, 1):
            segs.append((float(_need(r, "start_s", path, i)), float(_need(r, "end_s", path, i)),
                         np.array(_need(r, "T_start", path, i), dtype=float).reshape(4, 4),
                         np.array(_need(r, "T_end", path, i), dtype=float).reshape(4, 4), int(r.get("id", i))))
        segs.sort(key=lambda s: (s[0], s[1]))
        if not segs:
            raise TruthError(f"{path}: no motion segment logged")
        self.segs = segs
        self.starts = [s[0] for s in segs]

    def nearest_rest(self, T: np.ndarray) -> tuple[float, float]:
        """(mm, deg) from T (4, 4) to the nearest pose the arm came to rest at (by position)."""
        ends = [self.segs[0][2]] + [s[3] for s in self.segs]
        d = [float(np.linalg.norm(E[:3, 3] - T[:3, 3])) for E in ends]
        j = int(np.argmin(d))
        return d[j], rotation_error_deg(ends[j][:3, :3], T[:3, :3])

    def state_at(self, t: float):
        """("moving", segment id, start_s) or ("rest", T (4, 4), rest start_s, rest end_s)."""
        i = bisect.bisect_right(self.starts, t) - 1
        if i < 0:
            first = self.segs[0]
            return "rest", first[2], -math.inf, first[0]
        s0, s1, _, T_end, sid = self.segs[i]
        if s0 < t < s1:
            return "moving", sid, s0
        nxt = self.segs[i + 1][0] if i + 1 < len(self.segs) else math.inf
        if t == s0 and s1 > s0:
            return "rest", self.segs[i][2], (self.segs[i - 1][1] if i > 0 else -math.inf), s0
        return "rest", T_end, s1, nxt


class _SendLog:
    def __init__(self, rows: list[dict], path):
        self.by_us: dict[int, list[dict]] = {}
        self.by_counter: dict[int, list[dict]] = {}
        for i, r in enumerate(rows, 1):
            us = int(_need(r, "time_since_startup_us", path, i))
            c = int(_need(r, "scan_counter", path, i))
            float(_need(r, "measured_s", path, i))
            self.by_us.setdefault(us, []).append(r)
            self.by_counter.setdefault(c, []).append(r)
        # device clock -> wall clock, from the logged pairs (the fake's schedule is exact): the
        # device clock at the true first shot (``true_us``), not the stamp, which may carry the
        # fake's hidden clock offset and jitter (drivers/sim/scanner.py)
        if rows:
            us = np.array([int(r.get("true_us", r["time_since_startup_us"])) for r in rows], dtype=np.int64)
            m = np.array([float(r["measured_s"]) for r in rows])
            order = np.argsort(m)
            self._m = m[order]
            self._us_unwrapped = np.concatenate([[us[order][0]], us[order][0] + np.cumsum(
                (np.diff(us[order]) + U32 // 2) % U32 - U32 // 2)])
        else:
            self._m = self._us_unwrapped = np.zeros(0)

    @staticmethod
    def _nearest(rows: list[dict], t: float | None, window: float | None) -> dict | None:
        if not rows:
            return None
        if t is None:
            return rows[0] if len({r["measured_s"] for r in rows}) == 1 else None
        best = min(rows, key=lambda r: abs(float(r["measured_s"]) - t))
        if window is not None and abs(float(best["measured_s"]) - t) > window:
            return None
        return best

    def by_device_us(self, us: int, t: float | None) -> dict | None:
        return self._nearest(self.by_us.get(int(us) % U32, []), t, None)

    def by_scan_counter(self, c: int, t: float | None) -> dict | None:
        return self._nearest(self.by_counter.get(int(c) % (1 << 16), []), t, COUNTER_WINDOW_S)

    def device_to_wall(self, us: int, near_s: float | None) -> float | None:
        """Wall time (s) of device time ``us`` (u32 us), nearest the logged pair around near_s."""
        if self._m.size == 0:
            return None
        j = int(np.clip(np.searchsorted(self._m, near_s if near_s is not None else self._m[0]), 0, self._m.size - 1))
        d = (int(us) - int(self._us_unwrapped[j]) + U32 // 2) % U32 - U32 // 2
        return float(self._m[j] + d * 1e-6)


def _judge(row: dict | None, counter: int, us: int | None, motion: _Motion, T_sample: np.ndarray,
           tol_mm: float, tol_deg: float) -> ScanTruth:
    if row is None:
        return ScanTruth(counter, us, None, None, None, "not in the scanner's send log")
    m = float(row["measured_s"])
    xyz = tuple(float(x) for x in row.get("view_xyz_mm", ())) or None
    moving = row.get("moving")
    reasons = []
    lag = None
    st = motion.state_at(m)
    if st[0] == "moving":
        reasons.append(f"measured while the arm moved (segment {st[1]}, {m - st[2]:.3f} s after its start)")
    else:
        T_rest, rest_from = st[1], st[2]
        d_mm = float(np.linalg.norm(T_rest[:3, 3] - T_sample[:3, 3]))
        d_deg = rotation_error_deg(T_rest[:3, :3], T_sample[:3, :3])
        if d_mm > tol_mm or d_deg > tol_deg:
            reasons.append(f"measured at rest at another pose ({d_mm:.2f} mm, {d_deg:.3f} deg from the sample's)")
        else:
            lag = m - rest_from if math.isfinite(rest_from) else None
    if moving:
        reasons.append("its view was cast from a moving arm")
    if xyz is not None:
        d_view = float(np.linalg.norm(np.array(xyz) - T_sample[:3, 3]))
        if d_view > tol_mm:
            reasons.append(f"its view was cast from another pose ({d_view:.2f} mm from the sample's)")
    return ScanTruth(counter, us, m, xyz, None if moving is None else bool(moving), "; ".join(reasons) or None, lag)


def check_campaign(campaign_dir, send_log, motion_log, *, tol_mm: float = 0.5, tol_deg: float = 0.05) -> TruthReport:
    """Judge every stored sample of ``campaign_dir`` against the fakes' logs (paths).
    ``tol_mm`` / ``tol_deg``: how far a rest pose or view may be from the sample's pose and
    still be the sample's (the fakes report exact poses; moves between targets are far larger)."""
    camp = read_campaign(campaign_dir)
    sends = _SendLog(load_jsonl(send_log), send_log)
    motion = _Motion(load_jsonl(motion_log), motion_log)
    out = []
    for s in camp.samples:
        extra = s.extra or {}
        counters = [int(c) for c in extra.get("scan_counters", [])]
        device_us = extra.get("scan_device_us")
        t_near = s.scan_stamp_s
        scans = []
        if device_us is not None:
            for j, us in enumerate(device_us):
                c = counters[j] if j < len(counters) else -1
                scans.append(_judge(sends.by_device_us(int(us), t_near), c, int(us), motion, s.T_base_tool, tol_mm, tol_deg))
        else:
            for c in counters:
                row = sends.by_scan_counter(c, t_near)
                scans.append(_judge(row, c, None if row is None else int(row["time_since_startup_us"]), motion,
                                    s.T_base_tool, tol_mm, tol_deg))
        reasons = tuple(dict.fromkeys(x.reason for x in scans if x.reason))
        verified = bool(scans) and all(x.measured_s is not None for x in scans)
        stale = any(x.reason and x.measured_s is not None for x in scans)
        if not scans:
            reasons = ("the sample names no scans (no extra.scan_device_us or extra.scan_counters)",)
        settle_err = None
        if extra.get("settle_device_us") is not None and scans and scans[0].measured_s is not None:
            settle_wall = sends.device_to_wall(int(extra["settle_device_us"]), scans[0].measured_s)
            st = motion.state_at(scans[0].measured_s)
            if settle_wall is not None and st[0] == "rest" and math.isfinite(st[2]):
                settle_err = settle_wall - st[2]
        ti = extra.get("target_index")
        off_mm, off_deg = motion.nearest_rest(s.T_base_tool)
        out.append(SampleTruth(s.index, None if ti is None else int(ti), stale, verified, reasons, tuple(scans), settle_err,
                               off_mm, off_deg))
    return TruthReport(str(campaign_dir), tuple(out))


def _line(st: SampleTruth) -> str:
    head = f"sample {st.index} (target {st.target_index}): "
    if st.stale:
        return head + "STALE: " + "; ".join(st.reasons)
    if not st.verified:
        return head + "UNVERIFIED: " + "; ".join(st.reasons)
    lags = [x.lag_after_settle_s for x in st.scans if x.lag_after_settle_s is not None]
    return head + f"fresh, {len(st.scans)} scans measured {min(lags):.3f}-{max(lags):.3f} s after the arm settled" if lags \
        else head + "fresh"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m drivers.sim.truth",
                                description="Check a stored campaign against the simulated cell's own logs.")
    p.add_argument("campaign", help="campaign directory (campaign.json, samples.jsonl)")
    p.add_argument("--send-log", required=True, help="the scanner fake's --send-log FILE")
    p.add_argument("--motion-log", required=True, help="the robot fake's --motion-log FILE")
    p.add_argument("--tol-mm", type=float, default=0.5)
    p.add_argument("--tol-deg", type=float, default=0.05)
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    a = p.parse_args(argv)
    try:
        rep = check_campaign(a.campaign, a.send_log, a.motion_log, tol_mm=a.tol_mm, tol_deg=a.tol_deg)
    except (TruthError, ValueError, OSError) as e:
        print(f"truth: {e}", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps(rep.to_dict(), indent=1))
    else:
        for st in rep.samples:
            print(_line(st))
        print(f"{len(rep.samples)} samples: {rep.stale} stale, {rep.unverified} unverified")
    return 0 if rep.stale == 0 and rep.unverified == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
