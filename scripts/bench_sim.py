"""Benchmark of the batched substep, with MuJoCo Warp's native muscles on the same model as the peer.

    python scripts/bench_sim.py --device cpu --agents 1 4 16
    python scripts/bench_sim.py --device cuda:0 --agents 1024 4096 8192 16384 --peer --check

For each agent count N it reports agent-substeps per second (N x substeps / wall time) of
  full      the GaitNet substep: muscle paths, J^T / J^T A / J^T P, PD desired torques, the muscle
            network (random 256x3 MLP), activation, J^T tension, Newton's MuJoCo solver step
  physics   the solver step alone (no muscle forces)
  muscles   the muscle stages without the network and the solver
the time of each stage alone, device memory per agent, and the time to re-condition (and reset)
min(N, 4096) agents in place. ``--peer`` also times MuJoCo Warp stepping the exported MJCF with its own
muscles (spatial tendons + <muscle> actuators) for the same N, and MuJoCo C on one CPU core.
``--refinement-steps K`` also times the full substep and the network with K steps of
:class:`~gaitwarp.sim.muscle_control.ActivationRefinement` after the network (``refined_agent_substeps_per_s``,
``stage_ms.full_refined``, ``stage_ms.network_refined``), and reports the torque error RMS over all DoFs of the
network's and of the refined activations at one state after the graphs ran (``refined_torque_error``).
``--mirror-average`` also times them with the network averaged with its mirror image
(``stage_ms.full_mirror_averaged``, ``stage_ms.network_mirror_averaged``).
``--check`` runs the seeded reference rollout on the device and on the CPU and reports their largest
difference. On CUDA each timed block is one CUDA graph of ``--substeps`` substeps (one control step),
replayed ``--reps`` times. Writes ``bench/sim_<device>_<date>.json`` (or under ``--out``).
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time

import numpy as np
import torch
import warp as wp

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from gaitwarp.files import save_json  # noqa: E402
from gaitwarp.learn.muscle_net import MuscleCoordinationNetwork  # noqa: E402
from gaitwarp.sim.builder import build_model  # noqa: E402
from gaitwarp.sim.muscle_control import NETWORK_INPUT_SCALE, MuscleNetworkController, network_input_size  # noqa: E402
from gaitwarp.learn.samplers import ConditionSampler  # noqa: E402
from gaitwarp.sim.reference_rollout import compare_rollouts, reference_rollout  # noqa: E402
from gaitwarp.sim.simulator import Simulator  # noqa: E402
from gaitwarp.sim.usd_asset import load_usd_asset  # noqa: E402

RECONDITION_AGENTS = 4096
"""Agents re-conditioned at once in the reset timing (the target: under 10 ms)."""


def _seconds_per_call(fn, device, reps: int) -> float:
    """Seconds per call of fn, after one warm-up call."""
    fn()
    wp.synchronize_device(device)
    start = time.perf_counter()
    for _ in range(reps):
        fn()
    wp.synchronize_device(device)
    return (time.perf_counter() - start) / reps


def _time_block(fn, device, substeps: int, reps: int) -> float:
    """Seconds per substep of fn repeated ``substeps`` times: one CUDA graph on CUDA, eager on the CPU."""
    if device.is_cuda:
        fn()  # modules load before capture
        with wp.ScopedCapture(device=device) as capture:
            for _ in range(substeps):
                fn()
        return _seconds_per_call(lambda: wp.capture_launch(capture.graph), device, reps) / substeps
    return _seconds_per_call(lambda: [fn() for _ in range(substeps)], device, reps) / substeps


def _refined_torque_error(sim, controller, refined) -> dict:
    """Torque error RMS over all DoFs [N m] of the network's and of the refined excitations at the current state."""
    from gaitwarp.learn.muscle_training import muscle_torque_error

    layout = sim.msm.moment_arm_layout
    torch_device = wp.device_to_torch(sim.device)
    muscle = torch.as_tensor(layout.entry_muscle, dtype=torch.long, device=torch_device)
    dof = torch.as_tensor(layout.entry_dof, dtype=torch.long, device=torch_device)
    sim.eval_muscles()
    sim.eval_jacobians()
    out = {}
    for name, ctl in (("network", controller), ("refined", refined)):
        ctl(sim)
        x = wp.to_torch(ctl.network_input)
        error = muscle_torque_error(x, sim.torch("muscle_excitation"), muscle, dof, x.shape[1] - muscle.shape[0])
        out[f"{name}_rms_Nm"] = round(float(NETWORK_INPUT_SCALE * error.pow(2).mean().sqrt()), 2)
    return out


def _command_line(args: list[str]) -> str:
    """The command that reproduces this run (``--out`` only moves the file, so it is left out)."""
    kept, skip = [], False
    for a in args:
        if skip:
            skip = False
        elif a == "--out":
            skip = True
        elif not a.startswith("--out="):
            kept.append(a)
    return " ".join(["python scripts/bench_sim.py", *kept])


def bench_one(spec, agents: int, device, substeps: int, reps: int, refinement_steps: int = 0,
              mirror_average: bool = False) -> dict:
    build_start = time.perf_counter()
    msm = build_model(spec, agents, device=device)
    sim = Simulator(msm)
    torch_device = wp.device_to_torch(device)
    torch.manual_seed(0)
    network = MuscleCoordinationNetwork(network_input_size(sim.msm.moment_arm_layout), spec.muscle_count).to(torch_device)
    controller = MuscleNetworkController(sim, network)
    refined = MuscleNetworkController(sim, network, refinement_steps=refinement_steps) if refinement_steps else None
    mirrored = MuscleNetworkController(sim, network, mirror_average=True) if mirror_average else None
    build_s = time.perf_counter() - build_start
    generator = torch.Generator().manual_seed(0)
    wp.to_torch(controller.target_q).copy_(0.1 * torch.rand(tuple(controller.target_q.shape), generator=generator))
    for other in (refined, mirrored):
        if other is not None:
            wp.to_torch(other.target_q).copy_(wp.to_torch(controller.target_q))

    def muscles_only():
        sim.eval_muscles()
        sim.eval_jacobians()
        sim.advance_activation()
        sim.apply_muscle_forces()

    def activation_and_force():
        sim.advance_activation()
        sim.apply_muscle_forces()

    blocks = {
        "full": lambda: sim.step(controller=controller),
        "physics": lambda: sim.step(muscles=False),
        "muscles": muscles_only,
        "muscle_path": sim.eval_muscles,
        "moment_arms": sim.eval_jacobians,
        "network": lambda: controller(sim),
        "activation_force": activation_and_force,
    }
    if refined is not None:
        blocks["full_refined"] = lambda: sim.step(controller=refined)
        blocks["network_refined"] = lambda: refined(sim)
    if mirrored is not None:
        blocks["full_mirror_averaged"] = lambda: sim.step(controller=mirrored)
        blocks["network_mirror_averaged"] = lambda: mirrored(sim)
    seconds = {}
    for name, fn in blocks.items():
        seconds[name] = _time_block(fn, device, substeps, reps)
        sim.reset()
    result = {
        "N": agents,
        "agent_substeps_per_s": agents / seconds["full"],
        "physics_only_agent_substeps_per_s": agents / seconds["physics"],
        "muscles_only_agent_substeps_per_s": agents / seconds["muscles"],
        "stage_ms": {k: 1e3 * v for k, v in seconds.items()},
        "build_s": round(build_s, 3),
    }
    if refined is not None:
        result["refined_agent_substeps_per_s"] = agents / seconds["full_refined"]
        result["refinement_steps"] = refinement_steps
        result["refined_torque_error"] = _refined_torque_error(sim, controller, refined)
    # Re-conditioning at a reset: write the anatomy of min(N, 4096) agents in place, notify, reset them.
    count = min(agents, RECONDITION_AGENTS)
    ids = torch.randperm(agents, generator=generator)[:count].to(torch_device)
    conditions = ConditionSampler(msm.condition_layout).sample(count, generator).to(torch_device)
    times = []
    for _ in range(3):
        wp.synchronize_device(device)
        start = time.perf_counter()
        sim.set_conditions(conditions, ids)
        wp.synchronize_device(device)
        times.append(time.perf_counter() - start)
    result["recondition_agents"] = count
    result["recondition_ms"] = 1e3 * min(times)
    if device.is_cuda:
        free, total = torch.cuda.mem_get_info(torch_device)
        result["gpu_mem_bytes_per_agent"] = (total - free) / agents
        result["warp_mempool_bytes_per_agent"] = wp.get_mempool_used_mem_current(device) / agents
    result["diverged_agents"] = int((sim.torch("diverged") != 0).sum())
    return result


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None, help="Warp device (cpu, cuda:0); Warp's default if omitted")
    parser.add_argument("--agents", type=int, nargs="+", default=[1, 4, 16], help="agent counts N")
    parser.add_argument("--substeps", type=int, default=16, help="substeps per timed block (one control step)")
    parser.add_argument("--reps", type=int, default=5, help="timed repetitions of each block")
    parser.add_argument("--refinement-steps", type=int, default=0,
                        help="also time the substep with this many ActivationRefinement steps after the network")
    parser.add_argument("--mirror-average", action="store_true",
                        help="also time the substep with the network averaged with its mirror image")
    parser.add_argument("--peer", action="store_true", help="also time MuJoCo Warp (same N) and MuJoCo C (1 core)")
    parser.add_argument("--check", action="store_true", help="compare the reference rollout on this device and the CPU")
    parser.add_argument("--write-reference", action="store_true",
                        help="(re)write bench/reference_rollout_cpu.npz from a CPU run, then exit")
    parser.add_argument("--out", default=os.path.join(REPO, "bench"), help="folder for the JSON result")
    args = parser.parse_args(argv)
    device = wp.get_device(args.device)
    spec = load_usd_asset()
    if args.write_reference:
        path = os.path.join(REPO, "bench", "reference_rollout_cpu.npz")
        np.savez_compressed(path + ".tmp.npz", **reference_rollout(spec, "cpu"))
        os.replace(path + ".tmp.npz", path)
        print("wrote", path)
        return
    name = torch.cuda.get_device_name(wp.device_to_torch(device)) if device.is_cuda else platform.processor() or "cpu"
    report = {
        "date": datetime.date.today().isoformat(),
        "gpu": name if device.is_cuda else None,
        "device": f"{device.alias} ({name})" if device.is_cuda else f"cpu ({name}, {os.cpu_count()} cores)",
        "command": _command_line(argv if argv is not None else sys.argv[1:]),
        "warp": wp.__version__,
        "dt": 1.0 / 480.0,
        "substeps_per_block": args.substeps,
        "results": [],
    }
    peer = None
    if args.peer:
        sys.path.insert(0, os.path.join(REPO, "scripts"))
        import peer_mujoco

        from gaitwarp.sim.mjcf_export import spec_to_mjcf

        peer, mjcf = peer_mujoco, spec_to_mjcf(spec)
        report["peer_mujoco_c_steps_per_s"] = peer.time_mujoco_c(mjcf)["steps_per_s"]
    for n in args.agents:
        r = bench_one(spec, n, device, args.substeps, args.reps, args.refinement_steps, args.mirror_average)
        if peer is not None:
            p = peer.time_mujoco_warp(mjcf, n, substeps=args.substeps, reps=args.reps, device=device.alias)
            r["peer_mujoco_warp_agent_substeps_per_s"] = p["agent_substeps_per_s"]
            r["ratio_ours_to_peer"] = r["agent_substeps_per_s"] / p["agent_substeps_per_s"]
        report["results"].append(r)
        line = (f"N={n:6d}  full {r['agent_substeps_per_s']:11.0f}  physics {r['physics_only_agent_substeps_per_s']:11.0f}  "
                f"muscles {r['muscles_only_agent_substeps_per_s']:11.0f} agent-substeps/s  "
                f"recondition({r['recondition_agents']}) {r['recondition_ms']:.1f} ms")
        if peer is not None:
            line += f"  peer {r['peer_mujoco_warp_agent_substeps_per_s']:11.0f}  ratio {r['ratio_ours_to_peer']:.2f}"
        print(line, flush=True)
        print("   stage ms:", {k: round(v, 4) for k, v in r["stage_ms"].items()}, flush=True)
    if args.check and device.is_cuda:
        here = reference_rollout(spec, device.alias)
        cpu = reference_rollout(spec, "cpu")
        report["cpu_vs_device_max_abs_diff"] = compare_rollouts(here, cpu)
        committed = os.path.join(REPO, "bench", "reference_rollout_cpu.npz")
        if os.path.exists(committed):
            report["device_vs_committed_cpu_reference_max_abs_diff"] = compare_rollouts(here, dict(np.load(committed)))
        print("cpu vs device:", report["cpu_vs_device_max_abs_diff"], flush=True)
    tag = "cuda" if device.is_cuda else "cpu"
    path = os.path.join(args.out, f"sim_{tag}_{report['date']}.json")
    save_json(path, report)
    print("wrote", path)


if __name__ == "__main__":
    main()
