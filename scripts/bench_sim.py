"""Benchmark of the batched substep: physics only, muscles only, and both, for several agent counts.

    python scripts/bench_sim.py --device cpu --agents 1 4 16
    python scripts/bench_sim.py --device cuda:0 --agents 1024 4096 8192 16384

Reports agent-substeps per second (agents x substeps / wall time) of each mode, the time of
re-conditioning every agent in place, and device memory per agent; writes a JSON under ``bench/``.
On CUDA each timed block is one CUDA graph of ``--substeps`` substeps, replayed ``--reps`` times.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time

import torch
import warp as wp

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from gaitwarp.sim.builder import build_model  # noqa: E402
from gaitwarp.sim.conditions import Conditions  # noqa: E402
from gaitwarp.sim.simulator import Simulator  # noqa: E402
from gaitwarp.sim.usd_asset import load_usd_asset  # noqa: E402


def _uniform_conditions(layout, count, generator, device):
    """Conditions drawn uniformly in the valid ranges."""
    fields = {}
    for field in ("gait", "skeleton", "torsion", "muscle_length", "muscle_force"):
        lo = torch.as_tensor(layout.lower[field], dtype=torch.float32)
        hi = torch.as_tensor(layout.upper[field], dtype=torch.float32)
        u = torch.rand((count, lo.shape[0]), generator=generator)
        fields[field] = (lo + u * (hi - lo)).to(device)
    return Conditions(**fields)


def _time(fn, device, reps: int) -> float:
    """Seconds per call of fn, after one warm-up call."""
    fn()
    wp.synchronize_device(device)
    start = time.perf_counter()
    for _ in range(reps):
        fn()
    wp.synchronize_device(device)
    return (time.perf_counter() - start) / reps


def bench_one(spec, agents: int, device, substeps: int, reps: int) -> dict:
    build_start = time.perf_counter()
    msm = build_model(spec, agents, device=device)
    sim = Simulator(msm)
    build_s = time.perf_counter() - build_start
    generator = torch.Generator().manual_seed(0)
    torch_device = wp.device_to_torch(device)
    sim.torch("muscle_excitation")[:] = torch.rand((agents, msm.muscle_count), generator=generator).to(torch_device) * 0.1

    def muscles_only():
        sim.state.clear_forces()
        sim.eval_muscles()
        sim.eval_jacobians()
        sim.apply_muscle_forces()

    modes = {
        "physics": lambda: sim.step(muscles=False),
        "muscles": muscles_only,
        "full": lambda: sim.step(jacobians=True),
    }
    # Per-stage times: the same calls, each alone, in a graph (CUDA) or eagerly (CPU).
    stages = {
        "muscle_path": lambda: msm.eval_paths(sim.state, sim.muscle_state.waypoint_world, sim.muscle_state.waypoint_velocity,
                                              sim.muscle_state.length, sim.muscle_state.velocity),
        "muscle_force": sim.eval_muscles,
        "moment_arms": sim.eval_jacobians,
        "apply_forces": sim.apply_muscle_forces,
    }
    result = {"N": agents, "build_s": round(build_s, 3)}
    per_block = {}
    for name, fn in {**modes, **stages}.items():
        if device.is_cuda:
            fn()  # load modules before capture
            with wp.ScopedCapture(device=device) as capture:
                for _ in range(substeps):
                    fn()
            seconds = _time(lambda: wp.capture_launch(capture.graph), device, reps)
        else:
            seconds = _time(lambda: [fn() for _ in range(substeps)], device, reps)
        per_block[name] = seconds
        sim.reset()
    rate = {k: agents * substeps / per_block[k] for k in modes}
    result["agent_substeps_per_s"] = rate["full"]
    result["physics_only_agent_substeps_per_s"] = rate["physics"]
    result["muscles_only_agent_substeps_per_s"] = rate["muscles"]
    result["stage_ms"] = {k: 1e3 * per_block[k] / substeps for k in per_block}
    # The muscle-path stage is inside "muscle_force" (eval_muscles evaluates paths first).
    conditions = _uniform_conditions(msm.condition_layout, agents, generator, torch_device)
    wp.synchronize_device(device)
    start = time.perf_counter()
    sim.set_conditions(conditions)
    wp.synchronize_device(device)
    result["recondition_all_ms"] = 1e3 * (time.perf_counter() - start)
    if device.is_cuda:
        free, total = torch.cuda.mem_get_info(torch_device)
        result["gpu_mem_bytes_per_agent"] = (total - free) / agents
        result["warp_mempool_bytes_per_agent"] = wp.get_mempool_used_mem_current(device) / agents
    diverged = int((sim.torch("diverged") != 0).sum())
    result["diverged_agents_after_bench"] = diverged
    return result


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None, help="Warp device (cpu, cuda:0); Warp's default if omitted")
    parser.add_argument("--agents", type=int, nargs="+", default=[1, 4, 16], help="agent counts N")
    parser.add_argument("--substeps", type=int, default=16, help="substeps per timed block (one control step)")
    parser.add_argument("--reps", type=int, default=5, help="timed repetitions of each block")
    parser.add_argument("--out", default=os.path.join(REPO, "bench"), help="folder for the JSON result")
    args = parser.parse_args(argv)
    device = wp.get_device(args.device)
    spec = load_usd_asset()
    name = torch.cuda.get_device_name(wp.device_to_torch(device)) if device.is_cuda else platform.processor() or "cpu"
    report = {
        "date": datetime.date.today().isoformat(),
        "gpu": name if device.is_cuda else None,
        "device": f"{device.alias} ({name}, {os.cpu_count()} cores)" if not device.is_cuda else f"{device.alias} ({name})",
        "command": "python " + " ".join([os.path.relpath(__file__, REPO)] + (argv if argv is not None else sys.argv[1:])),
        "warp": wp.__version__,
        "dt": 1.0 / 480.0,
        "substeps_per_block": args.substeps,
        "results": [],
    }
    for n in args.agents:
        r = bench_one(spec, n, device, args.substeps, args.reps)
        report["results"].append(r)
        print(f"N={n:6d}  full {r['agent_substeps_per_s']:12.0f}  physics {r['physics_only_agent_substeps_per_s']:12.0f}  "
              f"muscles {r['muscles_only_agent_substeps_per_s']:12.0f} agent-substeps/s  "
              f"recondition {r['recondition_all_ms']:.1f} ms", flush=True)
    os.makedirs(args.out, exist_ok=True)
    tag = "cuda" if device.is_cuda else "cpu"
    path = os.path.join(args.out, f"sim_{tag}_{report['date']}.json")
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(report, f, indent=2)
    os.replace(tmp, path)
    print("wrote", path)


if __name__ == "__main__":
    main()
