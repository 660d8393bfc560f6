"""Where the time of re-conditioning goes: validation, our kernels, the solver's notify, the reset.

    python scripts/profile_recondition.py --device cuda:0 --agents 8192 --count 4096
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import torch
import warp as wp

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from gaitwarp.sim.builder import CONDITION_MODEL_FLAGS, build_model  # noqa: E402
from gaitwarp.learn.samplers import ConditionSampler  # noqa: E402
from gaitwarp.sim.simulator import Simulator  # noqa: E402
from gaitwarp.sim.usd_asset import load_usd_asset  # noqa: E402
import newton  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--device", default=None)
    parser.add_argument("--agents", type=int, default=8192)
    parser.add_argument("--count", type=int, default=4096)
    parser.add_argument("--reps", type=int, default=5)
    args = parser.parse_args()
    device = wp.get_device(args.device)
    sim = Simulator(build_model(load_usd_asset(), args.agents, device=device))
    td = wp.device_to_torch(device)
    g = torch.Generator().manual_seed(0)
    ids = torch.randperm(args.agents, generator=g)[:args.count].to(td)
    c = ConditionSampler(sim.msm.condition_layout).sample(args.count, g).to(td)
    parts = {
        "validate": lambda: c.validate(sim.msm.condition_layout),
        "write_conditions": lambda: sim.msm.write_conditions(c, ids),
        "notify_body_inertial": lambda: sim.solver.notify_model_changed(newton.ModelFlags.BODY_INERTIAL_PROPERTIES),
        "notify_joint": lambda: sim.solver.notify_model_changed(newton.ModelFlags.JOINT_PROPERTIES),
        "notify_shape": lambda: sim.solver.notify_model_changed(newton.ModelFlags.SHAPE_PROPERTIES),
        "notify_all_three": lambda: sim.solver.notify_model_changed(CONDITION_MODEL_FLAGS),
        "reset": lambda: sim.reset(ids),
        "set_conditions_total": lambda: sim.set_conditions(c, ids),
    }
    out = {}
    for name, fn in parts.items():
        fn()
        wp.synchronize_device(device)
        best = float("inf")
        for _ in range(args.reps):
            t = time.perf_counter()
            fn()
            wp.synchronize_device(device)
            best = min(best, time.perf_counter() - t)
        out[name] = 1e3 * best
        print(f"{name:24s} {1e3 * best:8.2f} ms", flush=True)
    print(json.dumps({"N": args.agents, "count": args.count, "ms": out}))


if __name__ == "__main__":
    main()
