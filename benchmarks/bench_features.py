"""Time cellcal.features.extract_corner per scan on simulated campaigns (a script, not a test).

    python benchmarks/bench_features.py [--poses 50] [--repeat 5] [--seed 2024] [--module FILE]
                                        [--against FILE]

Scenes, each for the inner and the outer corner of cellcal.sim.paper_cell:
  clean    noise-free scans of the bare fixture;
  noise2   U[-2, 2] mm range noise;
  clutter  the cluttered cell (background, posts, mixed edge returns, stray spikes) with 2 mm
           noise, 1 % extra spikes and 2 % dropouts.

For each scene the table gives the median, 90th percentile and largest time of one
extract_corner call (ms; every scan is timed --repeat times and its best time kept, so the
figures show the algorithm rather than the other processes sharing the machine), how many
scans gave a feature (ok) or a FeatureError (rej), and how many the fast pass answered
(fast) or left to the careful pass (fallbk); batch ms: the scene's scans all in one call of
cellcal.features.batch.extract_corners (the solve's path; best of --repeat), per scan.

--module FILE times a single-file features.py on the same scans, e.g. one from a revision
that holds cellcal/features.py as one module (the package cellcal/features/ splits it by pass):
    git show REV:cellcal/features.py > /tmp/features_rev.py
    python benchmarks/bench_features.py --module /tmp/features_rev.py
(its path columns read "-" when it has no fast pass). --against FILE times such a file beside
the module timed, each call alternating with the other's so both see the same load, and adds
its median and the median per-scan time ratio (below 1: the module timed is faster).
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cellcal import features as features_mod
from cellcal.errors import FeatureError
from cellcal.features.batch import extract_corners
from cellcal.features.fast import fast_extract
from cellcal.fixture import FixtureKind
from cellcal.sim import paper_cell, simulate_campaign

SCENES = {
    "clean": {"clutter": False, "noise_mm": 0.0, "dropout": 0.0, "spikes": 0.0},
    "noise2": {"clutter": False, "noise_mm": 2.0, "dropout": 0.0, "spikes": 0.0},
    "clutter": {"clutter": True, "noise_mm": 2.0, "dropout": 0.02, "spikes": 0.01},
}


def load_module(path: str | None, name: str = "cellcal._bench_features_alt"):
    """cellcal.features, or the features.py at path loaded as module ``name`` of the cellcal package."""
    if path is None:
        return features_mod
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "cellcal"  # its relative imports resolve against the installed package
    sys.modules[spec.name] = mod  # dataclasses look their module up while the class is built
    spec.loader.exec_module(mod)
    return mod


def time_scene(mod, scans, kind: str, repeat: int, other=None):
    """Best-of-repeat time (s) of each scan, scans ok / rejected, (fast, fallback) counts (None
    when mod has no fast pass), and the best times of ``other`` (None without one), whose calls
    alternate with mod's so that both see the same load."""
    times = np.empty(len(scans))
    other_times = None if other is None else np.empty(len(scans))
    ok = 0
    for i, scan in enumerate(scans):
        best = best_other = np.inf
        for _ in range(repeat):
            t0 = time.perf_counter()
            try:
                mod.extract_corner(scan, kind, scan_id=i)
                good = True
            except FeatureError:
                good = False
            best = min(best, time.perf_counter() - t0)
            if other is not None:
                t0 = time.perf_counter()
                try:
                    other.extract_corner(scan, kind, scan_id=i)
                except FeatureError:
                    pass
                best_other = min(best_other, time.perf_counter() - t0)
        times[i] = best
        if other is not None:
            other_times[i] = best_other
        ok += good
    if mod is features_mod:
        fast_pass = lambda scan, kind, p: fast_extract(scan, FixtureKind.parse(kind), p)  # noqa: E731
    else:  # a single-file features.py keeps its fast pass beside extract_corner
        fast_pass = getattr(mod, "_fast_extract", None)
    if fast_pass is None:
        return times, ok, len(scans) - ok, None, other_times
    fast = sum(fast_pass(scan, kind, mod.FeatureParams()) is not None for scan in scans)
    return times, ok, len(scans) - ok, (fast, len(scans) - fast), other_times


def time_batch(scans, kind: str, repeat: int) -> float:
    """Best of ``repeat`` wall times (s) of cellcal.features.batch.extract_corners over all
    ``scans`` at once (what the solve runs), per scan."""
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        extract_corners(list(scans), kind)
        best = min(best, time.perf_counter() - t0)
    return best / len(scans)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--poses", type=int, default=50, help="scans per scene (default 50)")
    ap.add_argument("--repeat", type=int, default=5, help="timings per scan, best kept (default 5)")
    ap.add_argument("--seed", type=int, default=2024, help="seed of the simulated campaigns")
    ap.add_argument("--module", default=None, help="time this features.py instead of cellcal.features")
    ap.add_argument("--against", default=None, help="also time this features.py, call for call alternating")
    args = ap.parse_args(argv)
    mod = load_module(args.module)
    other = None if args.against is None else load_module(args.against, "cellcal._bench_features_against")

    print(f"extract_corner of {Path(mod.__file__).resolve()}")
    if other is not None:
        print(f"against {Path(other.__file__).resolve()} (its median ms; ratio = median of per-scan time ratios)")
    print(f"{args.poses} scans per scene, best of {args.repeat} timings per scan")
    head = f"{'kind':6} {'scene':8} {'median ms':>10} {'p90 ms':>8} {'max ms':>8} {'ok':>4} {'rej':>4}"
    head += f" {'fast':>5} {'fallbk':>6} {'batch ms':>9}"
    if other is not None:
        head += f" {'against':>8} {'ratio':>6}"
    print(head)
    print("-" * len(head))
    for kind in ("inner", "outer"):
        for name, sc in SCENES.items():
            camp = simulate_campaign(
                paper_cell(kind, clutter=sc["clutter"]),
                args.poses,
                np.random.default_rng(args.seed),
                noise_mm=sc["noise_mm"],
                dropout=sc["dropout"],
                spikes=sc["spikes"],
            )
            t, ok, rej, path, t_other = time_scene(mod, camp.scans, kind, args.repeat, other)
            fast, fallback = ("-", "-") if path is None else path
            ms = 1e3 * t
            row = (
                f"{kind:6} {name:8} {np.median(ms):10.3f} {np.percentile(ms, 90):8.3f} {ms.max():8.3f}"
                f" {ok:4d} {rej:4d} {fast!s:>5} {fallback!s:>6} {1e3 * time_batch(camp.scans, kind, args.repeat):9.3f}"
            )
            if t_other is not None:
                row += f" {1e3 * np.median(t_other):8.3f} {np.median(t / t_other):6.3f}"
            print(row)


if __name__ == "__main__":
    main()
