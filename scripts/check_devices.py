"""Runs the seeded reference rollout on a device and compares it, substep by substep, with the committed
CPU reference (bench/reference_rollout_cpu.npz, written by ``bench_sim.py --write-reference`` on a CPU).

    python scripts/check_devices.py --device cuda:0 [--out bench]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys

import numpy as np
import warp as wp

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from gaitwarp.files import save_json  # noqa: E402
from gaitwarp.sim.reference_rollout import compare_rollouts, reference_rollout  # noqa: E402
from gaitwarp.sim.usd_asset import load_usd_asset  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None)
    parser.add_argument("--perturbation", type=float, default=0.0,
                        help="raise the start by this much [m] (on the CPU: how fast the dynamics amplify it)")
    parser.add_argument("--out", default=os.path.join(REPO, "bench"))
    args = parser.parse_args()
    device = wp.get_device(args.device)
    here = reference_rollout(load_usd_asset(), device.alias, root_height_perturbation=args.perturbation)
    cpu = dict(np.load(os.path.join(REPO, "bench", "reference_rollout_cpu.npz")))
    # Root position difference [m] after each substep (largest over agents).
    per_substep = np.abs(here["root_trajectory"][..., :3] - cpu["root_trajectory"][..., :3]).max(axis=(1, 2))
    report = {"date": datetime.date.today().isoformat(), "device": device.alias,
              "gpu": device.name if device.is_cuda else None,
              "command": f"python scripts/check_devices.py --device {device.alias}"
                         + (f" --perturbation {args.perturbation:g}" if args.perturbation else ""),
              "perturbation_m": args.perturbation,
              "max_abs_diff": compare_rollouts(here, cpu),
              "root_position_diff_by_substep_m": [float(x) for x in per_substep]}
    print(json.dumps(report, indent=1), flush=True)
    tag = ("cuda" if device.is_cuda else "cpu") + (f"_perturbed_{args.perturbation:g}" if args.perturbation else "")
    path = os.path.join(args.out, f"check_devices_{tag}_{report['date']}.json")
    save_json(path, report)


if __name__ == "__main__":
    main()
