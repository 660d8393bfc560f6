"""Physics-only time of one substep for several SolverMuJoCo options (which stage bounds the full substep).

    python scripts/bench_physics_options.py --device cuda:0 --agents 8192

Each configuration builds the same N-agent model and times ``--substeps`` physics-only substeps in one
CUDA graph (eager on the CPU), ``--reps`` times; writes ``bench/physics_options_<device>_<date>.json``.
"""

from __future__ import annotations

import argparse
import datetime
import os
import sys

import torch
import warp as wp

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)
sys.path.insert(0, os.path.join(REPO, "scripts"))

from bench_sim import _time_block  # noqa: E402

from gaitwarp.files import save_json  # noqa: E402
from gaitwarp.sim.builder import build_model  # noqa: E402
from gaitwarp.sim.simulator import Simulator, SimulatorConfig  # noqa: E402
from gaitwarp.sim.usd_asset import load_usd_asset  # noqa: E402

CONFIGURATIONS = {
    "default": {},
    "iterations_10_ls_5": {"iterations": 10, "ls_iterations": 5},
    "iterations_4_ls_4": {"iterations": 4, "ls_iterations": 4},
    "jacobian_dense": {"jacobian": "dense"},
    "jacobian_sparse": {"jacobian": "sparse"},
    "integrator_euler": {"integrator": "euler"},
    "tolerance_1e-5": {"tolerance": 1e-5},
    "no_contacts": {"disable_contacts": True},
}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None)
    parser.add_argument("--agents", type=int, default=8192)
    parser.add_argument("--substeps", type=int, default=16)
    parser.add_argument("--reps", type=int, default=10)
    parser.add_argument("--out", default=os.path.join(REPO, "bench"))
    args = parser.parse_args(argv)
    device = wp.get_device(args.device)
    spec = load_usd_asset()
    msm = build_model(spec, args.agents, device=device)
    report = {"date": datetime.date.today().isoformat(),
              "gpu": torch.cuda.get_device_name(wp.device_to_torch(device)) if device.is_cuda else None,
              "command": "python " + " ".join(["scripts/bench_physics_options.py"] + (argv or sys.argv[1:])),
              "N": args.agents, "results": {}}
    for name, options in CONFIGURATIONS.items():
        sim = Simulator(msm, SimulatorConfig(solver_options=options))
        seconds = _time_block(lambda: sim.step(muscles=False), device, args.substeps, args.reps)
        # After 0.5 s of standing (limp), how far did the pelvis fall: a sanity check that the options still simulate.
        sim.reset()
        for _ in range(240):
            sim.step(muscles=False)
        pelvis = float(sim.torch("body_q")[:, 0, 1].mean())
        report["results"][name] = {"options": options, "ms_per_substep": 1e3 * seconds,
                                   "agent_substeps_per_s": args.agents / seconds, "pelvis_height_after_0.5s": pelvis}
        print(f"{name:22s} {1e3 * seconds:8.3f} ms  {args.agents / seconds:12.0f} agent-substeps/s  pelvis {pelvis:.3f} m",
              flush=True)
    path = os.path.join(args.out, f"physics_options_{'cuda' if device.is_cuda else 'cpu'}_{report['date']}.json")
    save_json(path, report)
    print("wrote", path)


if __name__ == "__main__":
    main()
