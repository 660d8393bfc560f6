"""The ``gaitwarp`` command: one subcommand per workflow.

    gaitwarp import TRIAL.c3d --static STATIC.c3d --out out/trial     # real gait in: M, conditions, plots
    gaitwarp import WALK.bvh --out out/walk                           # a BVH walk (--cyclic: one cycle)
    gaitwarp export-usd TRIAL.c3d --static STATIC.c3d --out walk.usda           # or WALK.bvh
    gaitwarp export-usd --reference --stride 1.1 --cadence 0.9 --out ref.usda
    gaitwarp simulate --agents 8 --seconds 2 --out out/sim            # PD-held standing, or --policy
    gaitwarp demo --out out/demo                                      # the shipped trial, end to end
    gaitwarp bench | train | evaluate ...                              # the scripts under scripts/

A later stage adds its subcommand with :func:`subcommand` (name, help) on a function taking the parsed
arguments; its ``configure(parser)`` attribute adds the options.
"""

from __future__ import annotations

import argparse
import json
import os
import runpy
import sys
import time
from pathlib import Path

import numpy as np

from .files import save_json

REPO = Path(__file__).resolve().parents[1]
SHIPPED_TRIAL = REPO / "assets" / "data" / "walk_markers_dynamic.c3d"
SHIPPED_STATIC = REPO / "assets" / "data" / "walk_markers_static.c3d"
SHIPPED_POLICY = REPO / "assets" / "policy" / "policy.pt"

_SUBCOMMANDS: dict[str, tuple[str, object]] = {}


def subcommand(name: str, help: str):
    """Registers ``fn(args)`` as ``gaitwarp <name>``; ``fn.configure(parser)`` adds its options."""
    def register(fn):
        _SUBCOMMANDS[name] = (help, fn)
        return fn
    return register


def _options(configure):
    def attach(fn):
        fn.configure = configure
        return fn
    return attach


def _spec():
    from .sim.usd_asset import load_usd_asset

    return load_usd_asset()


def _import(trial: str, static: str | None = None, cyclic: bool = False):
    """A C3D trial (with its static trial) or a BVH walk as an :class:`~gaitwarp.gait.ImportedGait`."""
    from .gait import import_bvh, import_trial

    kind = Path(trial).suffix.lower()
    if kind not in (".c3d", ".bvh"):
        raise SystemExit(f"gaitwarp: trial {trial!r}: expected a .c3d marker trial or a .bvh walk")
    if kind == ".c3d" and static is None:
        raise SystemExit(f"gaitwarp: trial {trial!r}: a C3D trial needs --static STATIC.c3d (the standing trial)")
    if kind == ".c3d" and cyclic:
        raise SystemExit(f"gaitwarp: trial {trial!r}: --cyclic is for a BVH walk of one cycle, not a C3D trial")
    if kind == ".bvh" and static is not None:
        raise SystemExit(f"gaitwarp: trial {trial!r}: --static is for C3D trials; a BVH walk has no static trial")
    for path, what in ((trial, "trial"), (static, "static trial")):
        if path is not None and not os.path.isfile(path):
            raise SystemExit(f"gaitwarp: {what} {path!r}: file not found")
    try:
        if kind == ".bvh":
            return import_bvh(trial, _spec(), cyclic=cyclic)
        return import_trial(trial, static, _spec())
    except ValueError as e:
        raise SystemExit(f"gaitwarp: {e}") from None


def _trial_curves(spec, gait, side: str):
    """Sagittal angles [51] of the trial's first measured cycle of the start foot."""
    from .gait.angles import cycle_curve, sagittal_angles

    angles = sagittal_angles(spec, gait.joint_q, side)
    t0, t1 = float(gait.cycle_time[0]), float(gait.cycle_time[1])
    return {j: cycle_curve(v, gait.frame_time, t0, t1) for j, v in angles.items()}


def _reference_curves(spec, reference, stride: float, cadence: float, side: str):
    """Sagittal angles [51] of the reference cycle of one leg, from its heel strike."""
    import torch

    from .gait.angles import CYCLE_POINTS, sagittal_angles

    phase = reference.heel_strike_phase(spec, side) + torch.linspace(0.0, 1.0, CYCLE_POINTS)
    q, _ = reference.pose(phase, torch.full((CYCLE_POINTS,), stride), torch.full((CYCLE_POINTS,), cadence))
    return sagittal_angles(spec, q.numpy(), side)


@subcommand("import", "read a C3D walking trial or a BVH walk, fit the model, write the gait representation and plots")
@_options(lambda p: (p.add_argument("trial", help="dynamic (walking) C3D trial, or a BVH walk in the skeleton's joint names"),
                     p.add_argument("--static", help="static (standing) calibration trial (C3D only)"),
                     p.add_argument("--cyclic", action="store_true",
                                    help="the BVH file holds exactly one gait cycle (as assets/motion/walk.bvh)"),
                     p.add_argument("--out", default="out/trial", help="output folder")))
def cmd_import(args) -> None:
    from .gait.angles import band_fraction, plot_sagittal

    start = time.perf_counter()
    gait = _import(args.trial, args.static, args.cyclic)
    spec = _spec()
    os.makedirs(args.out, exist_ok=True)
    side = "L" if gait.start_foot == "left" else "R"
    curves = _trial_curves(spec, gait, side)
    np.save(os.path.join(args.out, "gait_M.npy"), gait.M)
    summary = {"trial": args.trial, "stride": gait.stride, "cadence": gait.cadence, "stride_length_m": gait.stride_length,
               "cycle_duration_s": gait.cycle_duration, "skeleton_scales": gait.skeleton_scales,
               "heel_strike_s": {k: v.tolist() for k, v in gait.heel_strike_time.items()},
               "normative_band_fraction": {j: band_fraction(c, j) for j, c in curves.items()}, "notes": gait.notes}
    if gait.marker_rms_mm:
        summary["marker_rms_mm"] = gait.marker_rms_mm
    summary["seconds"] = time.perf_counter() - start
    save_json(os.path.join(args.out, "gait.json"), summary)
    plot_sagittal({f"trial ({gait.start_foot} leg)": curves}, os.path.join(args.out, "joint_angles.png"),
                  title=os.path.basename(args.trial))
    fit = (f", mean marker RMS {np.mean(list(gait.marker_rms_mm.values())):.1f} mm" if gait.marker_rms_mm else "")
    print(f"stride {gait.stride:.3f}, cadence {gait.cadence:.3f}{fit}; wrote {args.out}/gait.json, gait_M.npy, "
          "joint_angles.png")


@subcommand("export-usd", "write an imported trial or the reference walk as animated USD (UsdSkel + muscles)")
@_options(lambda p: (p.add_argument("trial", nargs="?", help="C3D trial (with --static) or BVH walk to export"),
                     p.add_argument("--static", help="static (standing) calibration trial (C3D only)"),
                     p.add_argument("--cyclic", action="store_true", help="the BVH file holds exactly one gait cycle"),
                     p.add_argument("--reference", action="store_true", help="export the reference cycle instead"),
                     p.add_argument("--stride", type=float, default=1.0, help="stride ratio of the reference"),
                     p.add_argument("--cadence", type=float, default=1.0, help="cadence ratio of the reference"),
                     p.add_argument("--cycles", type=int, default=None,
                                    help="cycles of the reference or of a --cyclic BVH walk (default 2)"),
                     p.add_argument("--out", default="out/walk.usda")))
def cmd_export_usd(args) -> None:
    from .export import GaitRecording, write_gait_usd

    if (args.trial is None) == (not args.reference):
        raise SystemExit("gaitwarp export-usd: give a TRIAL (.c3d with --static, or .bvh) or --reference")
    if args.cycles is not None and not (args.reference or args.cyclic):
        raise SystemExit("gaitwarp export-usd: --cycles is for --reference or a --cyclic BVH walk; a trial is "
                         "exported as recorded")
    cycles = 2 if args.cycles is None else args.cycles
    if cycles < 1:
        raise SystemExit(f"gaitwarp export-usd: --cycles must be at least 1, got {cycles}")
    spec = _spec()
    if args.reference:
        recording = _reference_recording(spec, args.stride, args.cadence, cycles)
    else:
        gait = _import(args.trial, args.static, args.cyclic)
        fps = 1.0 / float(np.median(np.diff(gait.frame_time)))
        joint_q = gait.joint_q
        if args.cyclic:
            # The import repeats the cycle more often than asked: the walk as recorded over `cycles` cycles.
            joint_q = joint_q[:int(round(cycles * gait.cycle_duration * fps))]
        recording = GaitRecording.from_joint_q(spec, joint_q, fps, name="trial")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    write_gait_usd(args.out, spec, [recording])
    print(f"wrote {args.out} ({recording.frame_count} frames at {recording.fps:g} fps)")


def _reference_recording(spec, stride: float, cadence: float, cycles: int, fps: float = 60.0):
    import torch

    from .export import GaitRecording
    from .sim.reference_motion import ReferenceMotion

    reference = ReferenceMotion.from_bvh(spec)
    frames = int(round(cycles * float(reference.cycle_duration(cadence)) * fps))
    phase = torch.arange(frames, dtype=torch.float32) / fps / float(reference.cycle_duration(cadence))
    q, _ = reference.pose(phase, torch.full((frames,), stride), torch.full((frames,), cadence))
    return GaitRecording.from_joint_q(spec, q.numpy(), fps, name="reference")


@subcommand("simulate", "simulate agents with sampled anatomies: walking with a trained --policy, else PD-held standing")
@_options(lambda p: (p.add_argument("--agents", type=int, default=8), p.add_argument("--seconds", type=float, default=2.0),
                     p.add_argument("--policy", help="policy.pt from scripts/train_policy.py (walk); none: stand"),
                     p.add_argument("--device", default=None), p.add_argument("--seed", type=int, default=0),
                     p.add_argument("--out", default="out/sim")))
def cmd_simulate(args) -> None:
    import torch
    from tqdm import tqdm

    from .export import GaitRecorder, write_gait_usd
    from .learn.samplers import ConditionSampler
    from .sim.conditions import ConditionLayout

    spec = _spec()
    layout = ConditionLayout.from_spec(spec)
    conditions = ConditionSampler(layout).sample(args.agents, torch.Generator().manual_seed(args.seed))
    os.makedirs(args.out, exist_ok=True)
    if args.policy:
        walk = _walk(spec, layout, args.policy, conditions, args.seconds, args.device, args.seed)
        sim, recorder = walk["sim"], walk["recorder"]
        if walk["fell_after_s"] is not None:
            print(f"agent 0 fell after {walk['fell_after_s']:.2f} s: the recording ends there")
    else:
        from .sim.builder import build_model
        from .sim.simulator import Simulator

        sim = Simulator(build_model(spec, args.agents, device=args.device, pd_gain_scale=10.0))
        sim.set_conditions(conditions)
        recorder, walk = GaitRecorder(sim, 0), None
        for i in tqdm(range(int(round(args.seconds / sim.config.dt))), desc="simulate (standing)", unit="substep"):
            sim.step()
            if i % 16 == 0:
                recorder.capture()
    path = os.path.join(args.out, "agent0.usda")
    write_gait_usd(path, spec, [recorder.recording(fps=30.0, name="agent0")])
    if walk is not None and walk["phases"]:
        from .gait.angles import plot_sagittal
        from .gait.strides import stride_cycle_angles

        phases = np.array(walk["phases"])
        _plot_activations(spec, np.array(walk["activations"]), phases, os.path.join(args.out, "activations.png"))
        curves = stride_cycle_angles(spec, [(walk["joint_q"], walk["heel_strike"]["right"])], walk["frame_rate"], "R")
        plot_sagittal({"simulated agent 0 (right leg)": curves}, os.path.join(args.out, "joint_angles.png"),
                      title="gaitwarp simulate")
    pelvis = sim.torch("body_q")[:, 0, 1]
    seconds = walk["walked_s"] if walk is not None else args.seconds
    print(f"{args.agents} agents, {seconds:.2f} s: pelvis height {float(pelvis.min()):.3f}-{float(pelvis.max()):.3f} m, "
          f"diverged {sim.diverged_agents().numel()}; wrote {args.out}")


def _walk(spec, layout, policy_path: str, conditions, seconds: float, device, seed: int) -> dict:
    """Rolls out a trained policy until ``seconds`` pass or agent 0 falls (a fall restarts an agent, which a
    recording should not show); returns the simulator, agent 0's recorder, activations, phases and joint_q
    ([frames, 57]) per recorded control step, the control rate ``frame_rate`` [Hz], its ``heel_strike`` times
    (:attr:`gaitwarp.gait.strides.Strides.heel_strike`), ``walked_s`` (the time recorded) and ``fell_after_s``
    (the time of the fall, one control step after the last recorded state; None if agent 0 stayed up)."""
    import warp as wp

    from .export import GaitRecorder
    from .learn.samplers import ConditionSampler
    from .gait.strides import measure_strides
    from .sim.gait_env import heel_bodies, policy_environment, steps_to_first_fall
    from .sim.reference_motion import ReferenceMotion

    if not os.path.isfile(policy_path):
        raise SystemExit(f"gaitwarp: --policy {policy_path!r}: file not found")
    torch_device = wp.device_to_torch(wp.get_device(device))
    env, policy = policy_environment(policy_path, spec, ReferenceMotion.from_bvh(spec), conditions.to(torch_device),
                                     ConditionSampler(layout, device=torch_device), device=device, seed=seed)
    recorder = GaitRecorder(env.sim, 0)
    obs = env.reset()
    out = {"sim": env.sim, "recorder": recorder, "frame_rate": 1.0 / env.control_dt, "activations": [], "phases": [],
           "joint_q": [], "fell_after_s": None}
    heel_body = heel_bodies(env.spec)
    heels = {side: [] for side in heel_body}
    recorder.capture()
    steps = int(round(seconds / env.control_dt))

    def record(upright) -> bool:
        if not bool(upright[0]):
            return True  # agent 0 fell (and restarted): the recording ends
        recorder.capture()
        # Copies: on the CPU, .cpu().numpy() would alias the simulator's live buffers.
        out["activations"].append(env.sim.torch("activation")[0].cpu().numpy().copy())
        out["joint_q"].append(env.sim.torch("joint_q")[0].cpu().numpy().copy())
        for side, body in heel_body.items():
            heels[side].append(env.sim.torch("body_q")[0, body, :3].cpu().numpy().copy())
        out["phases"].append(float(env.phase[0]) % 1.0)
        return False

    upright_steps = int(steps_to_first_fall(env, obs, policy.act_inference, steps, record, "simulate (walking)")[0])
    if upright_steps < steps:
        out["fell_after_s"] = (upright_steps + 1) * env.control_dt
    out["joint_q"] = np.array(out["joint_q"]).reshape(len(out["joint_q"]), env.sim.torch("joint_q").shape[1])
    out["heel_strike"] = measure_strides(out["joint_q"][:, :7], {s: np.reshape(h, (-1, 3)) for s, h in heels.items()},
                                         out["frame_rate"]).heel_strike
    out["walked_s"] = len(out["phases"]) * env.control_dt
    return out


def _plot_activations(spec, activations: np.ndarray, phases: np.ndarray, path: str) -> None:
    """PNG: mean activation of each muscle over the gait cycle (muscles x phase bins), agent 0. Bins of 2 %
    of the cycle, wider for short walks so that each bin holds about two samples; grey where none does."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    count = int(np.clip(len(phases) // 2, 10, 50))
    bins = np.clip((phases * count).astype(int), 0, count - 1)
    image = np.full((activations.shape[1], count), np.nan)
    for b in range(count):
        if np.any(bins == b):
            image[:, b] = activations[bins == b].mean(0)
    fig, ax = plt.subplots(figsize=(8, 10))
    cmap = plt.get_cmap("magma").copy()
    cmap.set_bad("0.8")
    shown = ax.imshow(image, aspect="auto", cmap=cmap, vmin=0.0, vmax=1.0, extent=(0, 100, len(image), 0),
                      interpolation="nearest")
    ax.set_xlabel("reference cycle phase [%]")
    ax.set_ylabel("muscle")
    step = max(1, len(image) // 38)
    ax.set_yticks(np.arange(0, len(image), step) + 0.5, [spec.muscle_name[i] for i in range(0, len(image), step)],
                  fontsize=5)
    fig.colorbar(shown, label="activation")
    fig.tight_layout()
    fig.savefig(path + ".tmp.png", dpi=100)
    plt.close(fig)
    os.replace(path + ".tmp.png", path)


DEMO_WALK_SECONDS = 4.0
"""Simulated time of the demo's walk with the shipped policy (most of the demo's 80 s on 2 CPU cores)."""


def _demo_walk(spec, gait, side: str, device) -> dict:
    """The shipped policy walking a healthy model at the trial's stride and cadence (clipped to the
    conditions' range): agent 0's recording, its sagittal curves and how long it walked."""
    import torch

    from .gait.strides import stride_cycle_angles
    from .sim.conditions import ConditionLayout, Conditions

    layout = ConditionLayout.from_spec(spec)
    conditions = Conditions.healthy(layout, 1, torch.device("cpu"))
    for i, value in enumerate((gait.stride, gait.cadence)):
        conditions.gait[:, i] = float(np.clip(value, layout.lower["gait"][i], layout.upper["gait"][i]))
    walk = _walk(spec, layout, str(SHIPPED_POLICY), conditions, DEMO_WALK_SECONDS, device, seed=0)
    foot = {"L": "left", "R": "right"}[side]
    curves = stride_cycle_angles(spec, [(walk["joint_q"], walk["heel_strike"][foot])], walk["frame_rate"], side)
    return {"recording": walk["recorder"].recording(fps=30.0, name="simulated"), "curves": curves,
            "walked_s": walk["walked_s"], "fell_after_s": walk["fell_after_s"],
            "activations": np.array(walk["activations"]), "phases": np.array(walk["phases"])}


@subcommand("demo", "the shipped real trial: import, simulate it with the shipped policy, compare, plots and USD")
@_options(lambda p: (p.add_argument("--out", default="out/demo"), p.add_argument("--device", default="cpu")))
def cmd_demo(args) -> None:
    from .export import GaitRecording, write_gait_usd
    from .gait.angles import band_fraction, plot_sagittal
    from .sim.reference_motion import ReferenceMotion

    start = time.perf_counter()
    spec = _spec()
    gait = _import(str(SHIPPED_TRIAL), str(SHIPPED_STATIC))
    side = "L" if gait.start_foot == "left" else "R"
    trial = _trial_curves(spec, gait, side)
    reference = ReferenceMotion.from_bvh(spec)
    walk = _reference_curves(spec, reference, gait.stride, gait.cadence, side)
    curves = {f"real trial ({gait.start_foot} leg)": trial,
              f"reference walk at stride {gait.stride:.2f}, cadence {gait.cadence:.2f}": walk}
    simulated = _demo_walk(spec, gait, side, args.device) if SHIPPED_POLICY.exists() else None
    if simulated is None:
        print("no trained walking policy is shipped (scripts/train_policy.py trains one): the walk compared is "
              "the reference cycle at the trial's stride and cadence")
    else:
        fell = simulated["fell_after_s"]
        label = (f"simulated, shipped policy (fell after {fell:.2f} s)" if fell is not None
                 else f"simulated, shipped policy ({simulated['walked_s']:.1f} s)")
        curves[label] = simulated["curves"]
    os.makedirs(args.out, exist_ok=True)
    plot_sagittal(curves, os.path.join(args.out, "joint_angles.png"), title="gaitwarp demo")
    plots = ["joint_angles.png"]
    if simulated is not None and len(simulated["phases"]):
        plots.append("activations.png")
        _plot_activations(spec, simulated["activations"], simulated["phases"], os.path.join(args.out, "activations.png"))
    fps = 1.0 / float(np.median(np.diff(gait.frame_time)))
    recordings = [GaitRecording.from_joint_q(spec, gait.joint_q, fps, name="trial"),
                  _reference_recording(spec, gait.stride, gait.cadence, 2)]
    if simulated is not None:
        recordings.append(simulated["recording"])
    write_gait_usd(os.path.join(args.out, "walks.usda"), spec, recordings)
    comparison = {j: float(np.sqrt(np.mean((trial[j] - walk[j]) ** 2))) for j in trial}
    if simulated is not None:
        # The simulated walk covers the phases its agent walked before any fall: compared where it has samples.
        sim_curves = simulated["curves"]
        covered = np.isfinite(sim_curves["knee"])  # every joint's curve has samples at the same phases
        simulated["rms_vs_trial"] = {j: float(np.sqrt(np.mean((trial[j] - sim_curves[j])[covered] ** 2)))
                                     if covered.any() else None for j in trial}
        simulated["cycle_covered"] = float(covered.mean())
    report = {"stride": gait.stride, "cadence": gait.cadence, "skeleton_scales": gait.skeleton_scales,
              "joint_rms_difference_deg": {"trial_vs_reference": comparison, "trial_vs_simulated":
                                           None if simulated is None else simulated["rms_vs_trial"]},
              "normative_band_fraction": {"trial": {j: band_fraction(c, j) for j, c in trial.items()},
                                          "reference": {j: band_fraction(c, j) for j, c in walk.items()}},
              "simulated": None if simulated is None else {
                  "policy": os.path.relpath(SHIPPED_POLICY, REPO), "walked_s": simulated["walked_s"],
                  "fell_after_s": simulated["fell_after_s"],
                  "cycle_covered_fraction": simulated["cycle_covered"],
                  "normative_band_fraction": {j: band_fraction(c, j) for j, c in simulated["curves"].items()}},
              "seconds": time.perf_counter() - start}
    save_json(os.path.join(args.out, "demo.json"), report)
    print(json.dumps(report, indent=1))
    print(f"wrote {args.out}/{', '.join(plots)}, walks.usda, demo.json in {report['seconds']:.1f} s")


def _script(name: str):
    def run(args) -> None:
        path = REPO / "scripts" / f"{name}.py"
        if not path.exists():
            raise SystemExit(f"gaitwarp: {path} not found (these commands run from a source checkout)")
        sys.argv = [str(path), *args.rest]
        runpy.run_path(str(path), run_name="__main__")
    return run


for _name, _file, _help in (("bench", "bench_sim", "benchmark the substep (scripts/bench_sim.py; --help there)"),
                            ("train", "train_policy", "train the walking policy (scripts/train_policy.py)"),
                            ("evaluate", "eval_policy", "evaluate a trained policy (scripts/eval_policy.py)")):
    _fn = _script(_file)
    _fn.passes_options_through = True
    subcommand(_name, _help)(_fn)


def main(argv=None) -> None:
    import warp as wp

    wp.config.quiet = True  # no per-module load lines in user-facing output
    parser = argparse.ArgumentParser(prog="gaitwarp", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (help_text, fn) in _SUBCOMMANDS.items():
        # Script commands leave --help to the script, which lists its own options.
        p = sub.add_parser(name, help=help_text, description=help_text,
                           add_help=not getattr(fn, "passes_options_through", False))
        getattr(fn, "configure", lambda _: None)(p)
        p.set_defaults(run=fn)
    args, rest = parser.parse_known_args(argv)
    if getattr(args.run, "passes_options_through", False):
        args.rest = rest  # everything after the subcommand goes to the script
    elif rest:
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    args.run(args)


if __name__ == "__main__":
    main()
