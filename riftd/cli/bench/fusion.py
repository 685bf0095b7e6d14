"""`riftd bench fusion`: orientation error against CPU time, prediction error against horizon, and the
extreme-case table, for riftd's tracker (6D, 9D) and the PyPI peers.

Data: the BROAD trials, found in --broad DIR or $RIFTD_BROAD_DIR (Laidig, Caruso, Cereatti, Seel 2021, CC BY 4.0; movement
phase only, BROAD's metric, frames as in riftd.tracking.evaluation) and synthetic 1 kHz head motion with
exact truth (riftd.sim.motion). Peers (bench extra, imported lazily): vqf used directly,
imufusion (x-io Fusion), ahrs Madgwick and Mahony, with their documented default settings.

Writes to --out (default reports/fusion): fusion.json, fusion.md, accuracy_vs_cpu.png,
prediction_vs_horizon.png, clipped_error_vs_time_NN.png (one per fast-translation trial). Progress goes
to stderr. The parts: fusion_clipped, fusion_estimators (riftd's and the
peers', the peers reached through peers), fusion_accuracy, fusion_prediction, fusion_replay, fusion_report.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from riftd.cli.args import Subparsers
from riftd.cli.bench.fusion_accuracy import bench_broad, bench_extreme, bench_saturation, bench_synthetic
from riftd.cli.bench.fusion_clipped import bench_clipped, clipped_md, plot_clipped
from riftd.cli.bench.fusion_estimators import estimators, progress
from riftd.cli.bench.fusion_prediction import bench_prediction
from riftd.cli.bench.fusion_replay import bench_broad_capture, bench_throughput
from riftd.cli.bench.fusion_report import markdown, plots, summarize
from riftd.core.errors import UserError
from riftd.sim import motion as sy
from riftd.tracking import evaluation as ev

# The BROAD trials are not bundled (licence and size): $RIFTD_BROAD_DIR, else a shared/data/broad
# folder beside the checkout.
DEFAULT_BROAD = Path(
    os.environ.get("RIFTD_BROAD_DIR")
    or Path(__file__).resolve().parents[2].parent / "shared" / "data" / "broad"
)
SECTIONS = ("broad", "synthetic", "prediction", "capture", "extreme", "saturation", "clipped", "throughput")


def _machine() -> str:
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, numpy {np.__version__}"


@dataclass(frozen=True)
class FusionArgs:
    out: Path
    broad: Path
    quick: bool
    peers: bool
    sections: frozenset[str]

    @classmethod
    def read(cls, ns: argparse.Namespace) -> FusionArgs:
        only = str(ns.only)
        sections = {x.strip() for x in only.split(",") if x.strip()} if only else set(SECTIONS)
        if sections - set(SECTIONS):
            raise UserError(
                f"--only: unknown section(s) {sorted(sections - set(SECTIONS))}; choose from {sorted(SECTIONS)}"
            )
        return cls(Path(ns.out), Path(ns.broad), ns.quick, not ns.no_peers, frozenset(sections))


def _measure(args: FusionArgs, have_broad: bool) -> dict[str, Any]:
    """Every section asked for (the BROAD ones only where the trials are)."""
    quick, broad_dir = args.quick, args.broad
    ests = estimators(with_peers=args.peers)
    max_samples = 12000 if quick else None
    results: dict[str, Any] = {"machine": _machine(), "quick": quick}
    if "broad" in args.sections and have_broad:
        results["broad"] = bench_broad(broad_dir, ests, max_samples)
    if "synthetic" in args.sections:
        results["synthetic"] = bench_synthetic(ests, 15.0 if quick else 60.0)
    if "prediction" in args.sections and have_broad:
        results["prediction"] = bench_prediction(broad_dir, 10.0 if quick else 60.0, max_samples)
    if "capture" in args.sections and have_broad:
        results["broad_capture"] = bench_broad_capture(broad_dir, max_samples)
    if "extreme" in args.sections:
        cases = ("baseline", "nan_gyro", "clipped_burst", "gap_long") if quick else sy.EXTREME_CASES
        results["extreme"] = bench_extreme(ests, cases)
    if "saturation" in args.sections:
        results["saturation"] = bench_saturation(
            broad_dir if have_broad else None, args.peers, 20.0 if quick else 60.0, max_samples
        )
    if "clipped" in args.sections and have_broad:
        results["clipped"] = bench_clipped(broad_dir, args.peers, max_samples)
    if "throughput" in args.sections:
        results["throughput"] = bench_throughput(10.0 if quick else 60.0)
    return results


def run(ns: argparse.Namespace) -> int:
    out = Path(ns.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {out}: cannot create the report folder ({exc.strerror})") from exc
    broad_dir = Path(ns.broad)
    have_broad = (broad_dir / f"{ev.BROAD_TRIALS[0]}.hdf5").exists()
    if not have_broad:
        progress(f"BROAD trials not found in {broad_dir}: BROAD sections skipped (--broad DIR)")
    elif importlib.util.find_spec("h5py") is None:
        raise UserError("reading BROAD needs h5py: pip install 'riftd[bench]'")
    args = FusionArgs.read(ns)
    results = _measure(args, have_broad)
    results["summary"] = summarize(results)
    (out / "fusion.json").write_text(json.dumps(results, indent=1, default=float))
    md = markdown(results) + "\n".join(clipped_md(results))
    (out / "fusion.md").write_text(md)
    files = plots(results, out)
    if "clipped" in results and importlib.util.find_spec("matplotlib") is not None:
        files += plot_clipped(results, out)
    print(md)
    print("wrote " + ", ".join([str(out / "fusion.json"), str(out / "fusion.md"), *files]))
    return 0


def add_parser(bsub: Subparsers) -> None:
    p = bsub.add_parser(
        "fusion", help="orientation accuracy vs CPU time, prediction vs horizon, extreme cases"
    )
    p.add_argument("--out", default="reports/fusion", help="report folder (default reports/fusion)")
    p.add_argument("--broad", default=str(DEFAULT_BROAD), help="folder with the BROAD .hdf5 trials")
    p.add_argument("--quick", action="store_true", help="first 12k samples per trial, 4 extreme cases")
    p.add_argument("--no-peers", action="store_true", help="only riftd and vqf (skip imufusion/ahrs)")
    p.add_argument(
        "--only",
        default="",
        help=f"comma list of sections: {','.join(SECTIONS)}",
    )
    p.set_defaults(func=run)
