"""Peer timings: our model exported to MJCF (gaitwarp.sim.mjcf_export) and stepped natively by MuJoCo Warp and MuJoCo C.

    python scripts/peer_mujoco.py --device cpu --worlds 4 16
    python scripts/peer_mujoco.py --device cuda:0 --worlds 1024 4096 8192

The same bodies, joints, contacts and dt = 1/480 s as our Newton model, with the 304 muscles as MuJoCo
``<muscle>`` actuators on spatial tendons (MuJoCo computes tendon lengths, moment arms, activation and
forces itself). Every world gets the same controls, seeded uniform in [0, 0.2], so the muscles are active.
MuJoCo Warp: one world per agent, per-world capacities as our SolverMuJoCo (64 contacts, 200 constraint
rows); on CUDA ``--substeps`` steps are one CUDA graph replayed ``--reps`` times (as scripts/bench_sim.py), on
CPU they run eagerly. MuJoCo C: one world on one core. Rates are agent-substeps (agent-steps) per second.
The limp model collapses over a few tenths of a second: MuJoCo C restarts from the standing pose every
:data:`RESET_EVERY` steps so both peers time standing-to-crouching states.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import mujoco
import numpy as np
import warp as wp

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from gaitwarp.files import save_json  # noqa: E402
from gaitwarp.sim.mjcf_export import spec_to_mjcf  # noqa: E402
from gaitwarp.sim.usd_asset import load_usd_asset  # noqa: E402

NCONMAX = 64
"""MuJoCo Warp contacts per world (SimulatorConfig.nconmax)."""

NJMAX = 200
"""MuJoCo Warp constraint rows per world (SimulatorConfig.njmax)."""

CONTROL_MAX = 0.2
"""Controls are uniform in [0, CONTROL_MAX] (seeded): moderately active muscles."""

RESET_EVERY = 240
"""MuJoCo C restarts from the standing pose every this many steps (0.5 s)."""


def _controls(model: mujoco.MjModel, seed: int = 0) -> np.ndarray:
    """Fixed controls [nu], seeded uniform in [0, CONTROL_MAX]."""
    return np.random.default_rng(seed).uniform(0.0, CONTROL_MAX, model.nu)


def time_mujoco_warp(mjcf_xml: str, world_count: int, substeps: int = 16, reps: int = 10,
                     device: str | None = None, *, capture: bool | None = None, seed: int = 0) -> dict:
    """Agent-substeps per second of MuJoCo Warp stepping ``world_count`` copies of the model.

    Args:
        mjcf_xml: The MJCF document.
        world_count: Number of worlds (agents).
        substeps: Steps per timed block (one control step); on CUDA one graph.
        reps: Timed blocks.
        device: Warp device ("cpu", "cuda:0"); Warp's default if None.
        capture: Replay a captured graph of ``substeps`` steps; default: on CUDA only (CPU runs eagerly, as
            scripts/bench_sim.py does on CPU).
        seed: Seed of the controls.

    Returns:
        ``agent_substeps_per_s``, ``s_per_substep``, ``world_count``, ``device``, ``nconmax`` and ``njmax``
        (per world), ``graph`` (whether a graph was replayed), ``max_contacts_per_world`` (at the end) and
        ``finite`` (no NaN in qpos at the end).
    """
    import mujoco_warp

    if world_count < 1:
        raise ValueError(f"world_count must be >= 1, got {world_count}")
    dev = wp.get_device(device)
    use_graph = dev.is_cuda if capture is None else capture
    mjm = mujoco.MjModel.from_xml_string(mjcf_xml)
    mjd = mujoco.MjData(mjm)
    mjd.ctrl[:] = _controls(mjm, seed)
    mujoco.mj_forward(mjm, mjd)
    with wp.ScopedDevice(dev):
        m = mujoco_warp.put_model(mjm)
        # nconmax and njmax are per world in MuJoCo Warp 3.17 (naconmax = nworld * nconmax contacts in total).
        d = mujoco_warp.put_data(mjm, mjd, nworld=world_count, nconmax=NCONMAX, njmax=NJMAX)
        mujoco_warp.step(m, d)  # warm-up: compiles and loads the kernels
        wp.synchronize_device(dev)
        if use_graph:
            with wp.ScopedCapture(device=dev) as cap:
                for _ in range(substeps):
                    mujoco_warp.step(m, d)
            graph = cap.graph

            def block():
                wp.capture_launch(graph)
        else:
            def block():
                for _ in range(substeps):
                    mujoco_warp.step(m, d)
        block()  # untimed: first replay / eager pass
        wp.synchronize_device(dev)
        start = time.perf_counter()
        for _ in range(reps):
            block()
        wp.synchronize_device(dev)
        elapsed = time.perf_counter() - start
        qpos = d.qpos.numpy()
        nacon = int(d.nacon.numpy()[0])
        worlds = d.contact.worldid.numpy()[:min(nacon, d.contact.worldid.shape[0])]
    s_per_substep = elapsed / (reps * substeps)
    return {
        "agent_substeps_per_s": world_count / s_per_substep,
        "s_per_substep": s_per_substep,
        "world_count": world_count,
        "device": _device_name(dev),
        "nconmax": NCONMAX,
        "njmax": NJMAX,
        "graph": bool(use_graph),
        "max_contacts_per_world": int(np.bincount(worlds, minlength=world_count).max()) if nacon else 0,
        "finite": bool(np.isfinite(qpos).all()),
    }


def time_mujoco_c(mjcf_xml: str, steps: int = 2000, *, seed: int = 0) -> dict:
    """Steps per second of MuJoCo C (``mj_step``), one world on the calling thread.

    Args:
        mjcf_xml: The MJCF document.
        steps: Timed steps (after 10 untimed ones); the state restarts every :data:`RESET_EVERY` steps.
        seed: Seed of the controls.

    Returns:
        ``steps_per_s`` and ``s_per_step``.
    """
    m = mujoco.MjModel.from_xml_string(mjcf_xml)
    d = mujoco.MjData(m)
    ctrl = _controls(m, seed)
    d.ctrl[:] = ctrl
    for _ in range(10):
        mujoco.mj_step(m, d)
    mujoco.mj_resetData(m, d)
    d.ctrl[:] = ctrl
    start = time.perf_counter()
    for i in range(steps):
        if i and i % RESET_EVERY == 0:
            mujoco.mj_resetData(m, d)
            d.ctrl[:] = ctrl
        mujoco.mj_step(m, d)
    elapsed = time.perf_counter() - start
    return {"steps_per_s": steps / elapsed, "s_per_step": elapsed / steps, "finite": bool(np.isfinite(d.qpos).all())}


def _device_name(dev) -> str:
    if dev.is_cuda:
        return f"{dev.alias} ({dev.name})"
    return f"{dev.alias} ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default=None,
                        help="Warp device for MuJoCo Warp (cpu, cuda:0); Warp's default if omitted")
    parser.add_argument("--worlds", type=int, nargs="+", default=[4, 16], help="MuJoCo Warp world counts")
    parser.add_argument("--substeps", type=int, default=16, help="steps per timed block (one control step)")
    parser.add_argument("--reps", type=int, default=10, help="timed blocks")
    parser.add_argument("--c-steps", type=int, default=2000, help="MuJoCo C timed steps (0 skips it)")
    parser.add_argument("--cpu-graph", action="store_true", help="also replay a captured graph on the Warp CPU device")
    parser.add_argument("--mjcf", default=None, help="MJCF file to time (default: export the packaged asset)")
    parser.add_argument("--out", default=None, help="write the results as JSON to this file")
    args = parser.parse_args(argv)
    wp.config.quiet = True
    if args.mjcf:
        with open(args.mjcf) as f:
            xml = f.read()
    else:
        xml = spec_to_mjcf(load_usd_asset())
    report = {"mujoco": mujoco.__version__, "warp": wp.__version__, "dt": 1.0 / 480.0,
              "substeps_per_block": args.substeps, "mujoco_warp": [], "mujoco_c": None}
    if args.c_steps > 0:
        c = time_mujoco_c(xml, args.c_steps)
        report["mujoco_c"] = c
        print(f"MuJoCo C     1 world, 1 core: {c['steps_per_s']:10.0f} steps/s  ({1e3 * c['s_per_step']:.3f} ms/step)",
              flush=True)
    dev = wp.get_device(args.device)
    for n in args.worlds:
        r = time_mujoco_warp(xml, n, args.substeps, args.reps, args.device,
                             capture=True if (args.cpu_graph and not dev.is_cuda) else None)
        report["mujoco_warp"].append(r)
        print(f"MuJoCo Warp  N={n:6d} on {r['device']}{' (graph)' if r['graph'] else ''}: "
              f"{r['agent_substeps_per_s']:12.0f} agent-substeps/s  ({1e3 * r['s_per_substep']:.3f} ms/substep, "
              f"max {r['max_contacts_per_world']} contacts/world, finite={r['finite']})", flush=True)
    if args.out:
        save_json(args.out, report)
        print("wrote", args.out)


if __name__ == "__main__":
    main()
