"""The gaitwarp command line: help, import of the shipped trial, the demo, clear errors."""

import csv
import json
import math

import numpy as np
import pytest
import torch
from pxr import Usd, UsdSkel

from gaitwarp import cli

from .conftest import load_script


def test_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for name in ("import", "export-usd", "simulate", "demo", "bench", "train", "evaluate"):
        assert name in out


def test_import_writes_the_gait_and_plot(tmp_path):
    cli.main(["import", str(cli.SHIPPED_TRIAL), "--static", str(cli.SHIPPED_STATIC), "--out", str(tmp_path)])
    summary = json.loads((tmp_path / "gait.json").read_text())
    assert 0.75 <= summary["stride"] <= 1.25 and 0.75 <= summary["cadence"] <= 1.25
    assert np.load(tmp_path / "gait_M.npy").shape == (60, 101)
    assert (tmp_path / "joint_angles.png").stat().st_size > 10_000
    # The real trial's knee is inside the normative band for most of the cycle.
    assert summary["normative_band_fraction"]["knee"] > 0.6


def test_demo_writes_plots_usd_and_report(tmp_path):
    cli.main(["demo", "--out", str(tmp_path)])
    report = json.loads((tmp_path / "demo.json").read_text())
    rms = report["joint_rms_difference_deg"]
    assert set(rms["trial_vs_reference"]) == {"hip", "knee", "ankle"}
    assert all(v < 20.0 for v in rms["trial_vs_reference"].values())
    stage = Usd.Stage.Open(str(tmp_path / "walks.usda"))
    skeletons = [p for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton)]
    # The real trial, the reference walk and the shipped policy's simulated walk side by side.
    assert len(skeletons) == 3
    simulated = report["simulated"]
    assert simulated["policy"] == "assets/policy/policy.pt"
    assert 0.0 < simulated["walked_s"] <= cli.DEMO_WALK_SECONDS
    assert set(simulated["normative_band_fraction"]) == {"hip", "knee", "ankle"}
    # The simulated walk is compared with the trial over the part of the cycle it covered before any fall.
    assert 0.0 < simulated["cycle_covered_fraction"] <= 1.0
    for joint in ("hip", "knee", "ankle"):
        assert 0.0 < rms["trial_vs_simulated"][joint] < 90.0
    assert (tmp_path / "joint_angles.png").exists()
    assert (tmp_path / "activations.png").stat().st_size > 10_000  # the simulated walk's muscles over the cycle


def test_missing_trial_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match=r"trial '.*nope\.c3d': file not found"):
        cli.main(["import", str(tmp_path / "nope.c3d"), "--static", str(cli.SHIPPED_STATIC), "--out", str(tmp_path)])


def test_simulate_walks_a_policy_file_and_writes_usd_and_activations(tmp_path):
    """`simulate --policy` loads an exported policy (tiny random nets here) and records agent 0."""
    from gaitwarp.learn.muscle_net import MuscleCoordinationNetwork
    from gaitwarp.learn.policy_io import save_policy
    from gaitwarp.learn.ppo import ActorCritic, ActorCriticConfig

    cfg = ActorCriticConfig(actor_hidden=(16,), critic_hidden=(16,))
    num_obs, num_actions = 23 * 15 + 2 + 50 + 279, 51
    save_policy(str(tmp_path / "policy.pt"), ActorCritic(num_obs, num_actions, cfg),
                {"actor_hidden": [16], "critic_hidden": [16]}, MuscleCoordinationNetwork(1230 + 50, 304, hidden=(16,)),
                num_obs, num_actions)
    cli.main(["simulate", "--agents", "2", "--seconds", "0.2", "--policy", str(tmp_path / "policy.pt"),
              "--device", "cpu", "--out", str(tmp_path / "sim")])
    stage = Usd.Stage.Open(str(tmp_path / "sim" / "agent0.usda"))
    assert stage.GetEndTimeCode() > stage.GetStartTimeCode()
    assert (tmp_path / "sim" / "activations.png").stat().st_size > 5_000
    assert (tmp_path / "sim" / "joint_angles.png").stat().st_size > 5_000


def test_export_usd_of_the_reference_walk_and_of_a_trial(tmp_path):
    cli.main(["export-usd", "--reference", "--stride", "1.1", "--cadence", "0.9", "--cycles", "1",
              "--out", str(tmp_path / "ref.usda")])
    cli.main(["export-usd", str(cli.SHIPPED_TRIAL), "--static", str(cli.SHIPPED_STATIC),
              "--out", str(tmp_path / "trial.usdc")])
    for name in ("ref.usda", "trial.usdc"):
        stage = Usd.Stage.Open(str(tmp_path / name))
        assert any(p.IsA(UsdSkel.Animation) for p in stage.Traverse()), name
    for wrong in ([], [str(cli.SHIPPED_TRIAL), "--static", str(cli.SHIPPED_STATIC), "--reference"]):
        with pytest.raises(SystemExit, match=r"give a TRIAL \(.c3d with --static, or .bvh\) or --reference"):
            cli.main(["export-usd", *wrong, "--out", str(tmp_path / "x.usda")])
    with pytest.raises(SystemExit, match="--cycles is for --reference or a --cyclic BVH walk"):
        cli.main(["export-usd", str(cli.SHIPPED_TRIAL), "--static", str(cli.SHIPPED_STATIC), "--cycles", "3",
                  "--out", str(tmp_path / "x.usda")])


def test_import_and_export_of_a_bvh_walk(tmp_path, capsys):
    """The animator's path: a BVH walk in, its gait and plot out, and the walk as USD."""
    walk = str(cli.REPO / "assets" / "motion" / "walk.bvh")
    cli.main(["import", walk, "--cyclic", "--out", str(tmp_path)])
    summary = json.loads((tmp_path / "gait.json").read_text())
    # The shipped walk is the reference cycle itself: cadence 1, stride 1 at its own leg length (within 1 %).
    assert summary["cadence"] == pytest.approx(1.0, abs=1e-6) and summary["stride"] == pytest.approx(1.0, abs=0.01)
    assert "marker_rms_mm" not in summary and len(summary["heel_strike_s"]["left"]) == 4  # one per copy: 2 cycles + 2
    assert np.load(tmp_path / "gait_M.npy").shape == (60, 101)
    assert (tmp_path / "joint_angles.png").stat().st_size > 10_000
    cli.main(["export-usd", walk, "--cyclic", "--cycles", "3", "--out", str(tmp_path / "walk.usda")])
    stage = Usd.Stage.Open(str(tmp_path / "walk.usda"))
    # Three copies of the 132-frame cycle at the file's 120 Hz.
    assert stage.GetEndTimeCode() - stage.GetStartTimeCode() == 3 * 132 - 1
    assert stage.GetTimeCodesPerSecond() == pytest.approx(120.0)
    with pytest.raises(SystemExit, match="1 left heel strike.*--cyclic"):
        cli.main(["import", walk, "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="needs --static"):
        cli.main(["import", str(cli.SHIPPED_TRIAL), "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="--static is for C3D trials"):
        cli.main(["import", walk, "--static", str(cli.SHIPPED_STATIC), "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="--cyclic is for a BVH walk"):
        cli.main(["import", str(cli.SHIPPED_TRIAL), "--static", str(cli.SHIPPED_STATIC), "--cyclic", "--out",
                  str(tmp_path)])
    with pytest.raises(SystemExit, match=r"expected a \.c3d marker trial or a \.bvh walk"):
        cli.main(["import", str(tmp_path / "gait.json"), "--out", str(tmp_path)])


def test_train_then_evaluate_from_the_command_line(tmp_path, capsys):
    """The ML engineer's path: a (tiny) training chunk, resumed once, then the evaluation report."""
    run = tmp_path / "run"
    args = ["train", "--device", "cpu", "--envs", "2", "--minutes", "0.02", "--steps-per-env", "2",
            "--muscle-buffer", "100", "--muscle-warmup", "2", "--no-progress", "--env", "pd_stiffness_scale=2"]
    cli.main(args + ["--run", str(run)])
    first = (run / "log.csv").read_text().count("\n")
    cli.main(args + ["--run", str(run)])  # resumes from the checkpoint and appends
    assert (run / "log.csv").read_text().count("\n") > first
    with pytest.raises(SystemExit, match="other env options.*pd_stiffness_scale"):
        cli.main(args[:-1] + ["pd_stiffness_scale=3", "--run", str(run)])
    from gaitwarp.learn.checkpoint import load_checkpoint, save_checkpoint

    export = load_checkpoint(str(run / "policy.pt"))
    assert export["env_config"]["pd_stiffness_scale"] == 2.0 and export["iteration"] >= 2
    # A new run from the exported weights continues their iteration count and env options.
    cli.main(args[:-2] + ["--init-from", str(run / "policy.pt"), "--run", str(tmp_path / "run2")])
    second = load_checkpoint(str(tmp_path / "run2" / "policy.pt"))
    assert second["iteration"] > export["iteration"] and second["env_config"]["pd_stiffness_scale"] == 2.0
    # ... and the anatomy level stored in the export, whatever its iteration count says.
    save_checkpoint(str(tmp_path / "wide.pt"), {**export, "curriculum_level": 0.5})
    cli.main(args[:-2] + ["--init-from", str(tmp_path / "wide.pt"), "--run", str(tmp_path / "wide")])
    with open(tmp_path / "wide" / "log.csv") as f:
        assert float(next(csv.DictReader(f))["curriculum_level"]) == pytest.approx(0.5 + 1 / 2000)
    # Only the muscle network: the iterations count from 1 again.
    cli.main(args[:-2] + ["--init-from", str(run / "policy.pt"), "--init-muscles-only", "--run", str(tmp_path / "run3")])
    first_row = (tmp_path / "run3" / "log.csv").read_text().splitlines()[1]
    assert first_row.split(",")[0] == "1"
    # A frozen muscle network leaves training as it came, its error on the rollout tuples still logged.
    frozen = tmp_path / "frozen"
    cli.main(args[:-2] + ["--init-from", str(run / "policy.pt"), "--freeze-muscles", "--run", str(frozen)])
    for name, value in load_checkpoint(str(frozen / "policy.pt"))["muscle_network"].items():
        assert torch.equal(value, export["muscle_network"][name]), name
    with open(frozen / "log.csv") as f:
        assert float(next(csv.DictReader(f))["muscle_torque_rms_Nm"]) > 0.0
    with pytest.raises(SystemExit, match="other muscle-network option.*--freeze-muscles"):
        cli.main(args[:-2] + ["--run", str(frozen)])
    changed = load_checkpoint(str(tmp_path / "run2" / "policy.pt"))["muscle_network"]
    assert any(not torch.equal(v, export["muscle_network"][k]) for k, v in changed.items())
    capsys.readouterr()
    with pytest.raises(SystemExit):
        cli.main(args + ["--init-muscles-only", "--run", str(tmp_path / "run4")])
    assert "--init-muscles-only needs --init-from" in capsys.readouterr().err
    capsys.readouterr()
    with pytest.raises(SystemExit):
        cli.main(["evaluate", "--policy", str(run / "policy.pt"), "--env", "pose_weight=heavy"])
    assert "--env 'pose_weight=heavy': pose_weight takes a float" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["evaluate", "--policy", str(run / "policy.pt"), "--levels", "0.5", "1.5"])
    assert "--levels 1.5: a curriculum level must be in [0, 1]" in capsys.readouterr().err
    cli.main(["evaluate", "--policy", str(run / "policy.pt"), "--device", "cpu", "--agents", "1", "--seconds", "0.2",
              "--out", str(tmp_path / "reports"), "--env", "stance_ankle_feedback=0.5", "--levels", "0.5"])
    report = json.loads((tmp_path / "reports" / "policy_eval.json").read_text())
    assert report["env_options"] == {"stance_ankle_feedback": 0.5}
    for key in ("healthy_fall_rate", "full_range_fall_rate", "speed_rel_error", "normative_band_fraction", "checkpoint"):
        assert key in report
    assert report["torch_threads"] == torch.get_num_threads()
    assert set(report["normative_band_fraction"]) == set(report["normative_band_fraction_reference_phase"]) == set(
        report["normative_band_fraction_initial_contact"]) == {"hip", "knee", "ankle", "mean"}
    # 0.2 s holds no stride (two strikes of one foot are at least 0.5 s apart): no error, yet all 9 cells.
    assert report["stride_rel_error"] is None and report["cadence_rel_error"] is None
    assert report["strides_before_first_fall"]["strides"] == 0 and len(report["strides_before_first_fall"]["grid"]) == 9
    # Nor a gait cycle from one right heel strike to the next: no point of the curves, none inside the band.
    assert report["normative_band_fraction"]["mean"] == report["normative_band_fraction_initial_contact"]["mean"] == 0.0
    assert report["heel_strike_to_initial_contact_s"] == {"median": None, "strikes": 0}
    assert report["stance_share"] == {"median": None, "strides": 0}
    assert set(report["healthy_joint_angles_initial_contact_deg"]) == {"hip", "knee", "ankle"}
    assert 0.0 < report["mean_activation"] < 1.0  # over the healthy agents' upright steps
    trained = report["trained_range"]  # this run's export records per-agent draws at its level
    assert trained["level_per_agent"] is True
    assert trained["curriculum_level"] == load_checkpoint(str(run / "policy.pt"))["curriculum_level"]
    assert 0.0 <= trained["fall_rate"] <= 1.0 and 0.0 < trained["mean_time_to_fall_s"] <= 0.2 + 1e-6
    (swept,) = report["level_sweep"]  # 9 agents, every one at level 0.5
    assert swept["curriculum_level"] == 0.5
    assert swept["fall_rate"] * 9 == pytest.approx(round(swept["fall_rate"] * 9))
    assert 0.0 < swept["mean_time_to_fall_s"] <= 0.2 + 1e-6
    # Over the full range every body carries contracture beyond what its muscles hold somewhere on the cycle
    # (gaitwarp.sim.passive_load); halfway from healthy, none does. The split's fall rates add up to the set's.
    full = report["full_range_reference_passive_load"]
    assert full["unholdable_share"] == 1.0 and full["fall_rate_holdable"] is None
    assert full["fall_rate_unholdable"] == report["full_range_fall_rate"] and full["median_worst_passive_to_active"] > 1.0
    half = swept["reference_passive_load"]
    assert half["unholdable_share"] == 0.0 and half["fall_rate_unholdable"] is None
    assert half["fall_rate_holdable"] == swept["fall_rate"] and 0.0 < half["median_worst_passive_to_active"] < 1.0


def test_diagnose_policy_compares_the_shipped_policy_with_zero_residuals(capsys):
    """scripts/diagnose_policy.py on the shipped policy: times upright within the run, actions measured."""
    from gaitwarp.learn.checkpoint import load_checkpoint

    module = load_script("diagnose_policy")
    module.main(["--policy", str(cli.SHIPPED_POLICY), "--device", "cpu", "--agents", "2", "--seconds", "0.2",
                 "--env", "balance_feedback=1", "--env", "reference_sagittal=bvh",
                 "--env", "stance_ankle_feedback=0.5"])
    captured = capsys.readouterr()
    out = captured.out
    report = json.loads(out[out.index("{"):out.rindex("}") + 1])
    assert "diagnose: 100%" in captured.err and "8/8" in captured.err  # the progress bar, over every set
    full_range = ["full_range", "full_range_skeleton_only", "full_range_torsion_only", "full_range_muscle_length_only",
                  "full_range_muscle_force_only"]
    for key in ["policy_mean_upright_s", "zero_residuals_mean_upright_s", "trained_anatomies_mean_upright_s",
                "ideal_pd_mean_upright_s", *(f"{name}_mean_upright_s" for name in full_range)]:
        assert 0.0 <= report[key] <= 0.2 + 1e-6
    assert report["balance_feedback"] == 1.0 and report["stance_ankle_feedback"] == 0.5
    assert report["env_options"] == {"balance_feedback": 1.0, "reference_sagittal": "bvh",
                                     "stance_ankle_feedback": 0.5}
    # The shipped policy tracks the normative cycle; the option runs it on the walk's.
    assert load_checkpoint(str(cli.SHIPPED_POLICY))["env_config"]["reference_sagittal"] == "normative"
    assert report["reference_sagittal"] == "bvh"
    for key in ["policy_falls", "zero_residuals_falls", "trained_anatomies_falls",  # every agent counted once
                *(f"{name}_falls" for name in full_range)]:
        assert set(report[key]) == {"forward", "backward", "sideways", "upright"} and sum(report[key].values()) == 2
    assert report["mean_abs_action"] > 0.0
    # The shipped policy's layers all have live units (run f's and g's last one had none).
    live = report["policy_live_units"]
    assert len(live["actor"]) == len(live["critic"]) == 3
    assert all(0.0 < x <= 1.0 for x in live["actor"] + live["critic"])
    for name in ["policy", "trained_anatomies", *full_range]:
        assert 0.0 <= report[f"{name}_residuals_at_clip_share"] <= 1.0
        top = report[f"{name}_residuals_at_clip_top_dofs"]  # the largest shares first, the mean at most the top
        assert len(top) == 3 and list(top.values()) == sorted(top.values(), reverse=True)
        assert report[f"{name}_residuals_at_clip_share"] <= max(top.values()) + 5e-4  # rounded to 3 places
    assert "zero_residuals_residuals_at_clip_share" not in report  # zero actions: nothing to clip
    # Markov's inequality per action: the share with |a| >= clip is at most mean |a| / clip.
    clip = load_checkpoint(str(cli.SHIPPED_POLICY))["env_config"]["action_clip"]
    assert report["policy_residuals_at_clip_share"] <= report["mean_abs_action"] / clip + 1e-6
    # The same start poses: contracture stretches the shortened fibres into their passive range (J^T P, N m;
    # measured with 24 agents: 276 against 1.3 healthy).
    passive = {name: report[f"{name}_start_passive_torque"]["mean_largest_Nm"] for name in ["policy", *full_range]}
    assert passive["full_range_muscle_length_only"] > 10.0 * passive["policy"] > 0.0
    assert len(report["policy_start_passive_torque"]["largest_dofs_Nm"]) == 3
    leg = report["right_leg_deg_by_cycle_twentieth"]
    assert set(leg) == {"hip", "knee", "ankle"}
    for parts in leg.values():
        assert set(parts) == {"reference", "lead", "residual", "feedback", "actual"}
        assert all(len(v) == 20 for v in parts.values())
    torque = report["right_leg_torque_Nm_by_cycle_twentieth"]
    assert set(torque) == {"hip", "knee", "ankle"}
    for parts in torque.values():
        assert set(parts) == {"desired", "muscles", "muscles_least", "muscles_most"}
        assert all(len(v) == 20 for v in parts.values())
        # NaN in bins of the cycle no upright agent reached in this short run, in both ends alike.
        assert all(low <= high or math.isnan(low) and math.isnan(high)
                   for low, high in zip(parts["muscles_least"], parts["muscles_most"]))
        assert not all(math.isnan(low) for low in parts["muscles_least"])
    assert 0.0 <= report["training_episodes_falls_per_agent_s"] <= 30.0  # at most every agent every step
    residual_scale = load_checkpoint(str(cli.SHIPPED_POLICY))["env_config"]["residual_scale"]
    assert report["mean_abs_residual_rad"] == pytest.approx(residual_scale * report["mean_abs_action"])


def test_muscle_network_gap_reports_the_network_against_refined_activations(capsys, spec):
    """muscle_network_gap's figures for the shipped policy: refinement lowers the torque error over all DoFs, every
    figure is finite and a root-mean-square is at least the |mean|, the DoFs the refinement moves most are named
    largest first, the shipped network is not mirror-symmetric; a non-positive step count is named."""

    module = load_script("muscle_network_gap")
    report = module.main(["--policy", str(cli.SHIPPED_POLICY), "--device", "cpu", "--agents", "2", "--seconds", "0.2",
                          "--steps", "5", "50", "--leg-weights", "1", "3"])
    assert report["rows"] == 2 * 6  # 6 control steps of 2 agents
    network, refined = report["network"], report["refined_50_steps"]
    assert refined["all_dofs_rms_Nm"] < report["refined_5_steps"]["all_dofs_rms_Nm"] < network["all_dofs_rms_Nm"]
    legs = ("hip_R", "knee_R", "ankle_R", "hip_L", "knee_L", "ankle_L")
    weighted = report["refined_50_steps_leg_weight_3"]
    # Weighing the legs trades the other DoFs' error for theirs.
    assert sum(weighted[n]["rms_Nm"] ** 2 for n in legs) < sum(refined[n]["rms_Nm"] ** 2 for n in legs)
    assert weighted["all_dofs_rms_Nm"] > refined["all_dofs_rms_Nm"]
    assert report["activation_mirror_difference"] > 0.01
    for figures in (network, refined, report["network_mirror_averaged"]):
        assert 0.0 < figures["mean_activation"] < 1.0
        for name in ("hip_R", "knee_R", "ankle_R", "hip_L", "knee_L", "ankle_L"):
            dof = figures[name]
            assert all(math.isfinite(v) for v in dof.values())
            assert dof["rms_Nm"] + 0.01 >= abs(dof["mean_Nm"]) and dof["mean_abs_asked_Nm"] > 0.0
    for changes in (refined["largest_mean_torque_changes_Nm"],
                    report["network_mirror_averaged"]["largest_mean_torque_changes_Nm"]):
        assert len(changes) == 6 and set(changes) <= set(spec.joint_dof_names)
        assert list(changes.values()) == sorted(changes.values(), key=abs, reverse=True)
    with pytest.raises(SystemExit):
        module.main(["--policy", str(cli.SHIPPED_POLICY), "--steps", "0"])
    assert "--steps must be positive, got [0]" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        module.main(["--policy", str(cli.SHIPPED_POLICY), "--leg-weights", "0"])
    assert "--leg-weights must be finite and positive, got [0.0]" in capsys.readouterr().err


def test_muscle_network_gap_largest_mean_changes_by_hand():
    """Three non-zeros of J^T A over three DoFs: from all activations 0 to all 1 each DoF's torque moves by its
    row's sum times the input scale, averaged over the rows, and the DoFs come largest |change| first."""
    from gaitwarp.learn.muscle_net import NETWORK_INPUT_SCALE

    module = load_script("muscle_network_gap")
    entry_muscle, entry_dof = torch.tensor([0, 1, 1]), torch.tensor([6, 6, 8])  # DoFs after the root's 6
    rows = torch.tensor([[1.0, 2.0, -5.0, 0.3, 0.1, 0.2],
                         [3.0, 0.0, -2.0, 0.0, 0.4, 0.0]])  # 3 J^T A entries, then 3 targets (cancel out)
    changes = module.largest_mean_changes(rows, torch.zeros(2, 2), torch.ones(2, 2), entry_muscle, entry_dof,
                                          ["a", "b", "c"], count=2)
    assert list(changes) == ["c", "a"]
    assert changes["c"] == pytest.approx(round(-3.5 * NETWORK_INPUT_SCALE, 2))
    assert changes["a"] == pytest.approx(round(3.0 * NETWORK_INPUT_SCALE, 2))


def test_bench_sim_times_the_refined_substep(spec):
    """bench_sim's --refinement-steps and --mirror-average: the refined and the mirror-averaged substeps are timed
    beside the plain one, and the refined excitations leave a smaller torque error than the network's at the same
    state."""
    module = load_script("bench_sim")
    import warp as wp

    result = module.bench_one(spec, 2, wp.get_device("cpu"), substeps=1, reps=1, refinement_steps=20,
                              mirror_average=True)
    assert result["refinement_steps"] == 20
    assert result["stage_ms"]["full_mirror_averaged"] > 0.0 and result["stage_ms"]["network_mirror_averaged"] > 0.0
    assert result["diverged_agents"] == 0
    assert 0.0 < result["refined_agent_substeps_per_s"] and result["stage_ms"]["network_refined"] > 0.0
    error = result["refined_torque_error"]
    assert 0.0 < error["refined_rms_Nm"] < error["network_rms_Nm"]


def test_percent_of_cycle_behind_reads_a_known_shift_of_a_cyclic_curve():
    """A curve sampled at twentieths of the cycle and shifted by a known fraction: the lag between the bins is
    found to the upsampling's resolution, signed (a lead is negative), and across the cycle's wrap."""

    module = load_script("diagnose_policy")

    def curve(shift):  # a gait-like curve with two harmonics, delayed by ``shift`` of the cycle
        return [math.sin(2 * math.pi * (i / 20 - shift)) + 0.5 * math.cos(4 * math.pi * (i / 20 - shift))
                for i in range(20)]

    for shift in (0.0, 0.075, 0.23, -0.12):
        assert module.percent_of_cycle_behind(curve(shift), curve(0.0)) == pytest.approx(100 * shift, abs=0.3)
        assert module.percent_of_cycle_behind(curve(0.0), curve(shift)) == pytest.approx(-100 * shift, abs=0.3)
    assert module.percent_of_cycle_behind(curve(0.95), curve(0.0)) == pytest.approx(-5.0, abs=0.3)


def test_right_leg_parts_add_up_to_the_targets_the_step_sets():
    """reference + lead + residual + feedback of diagnose_policy's split of the right hip, knee and ankle is the PD
    target GaitEnv.step sets, and ``actual`` the joint's angle before the step."""

    import warp as wp

    from gaitwarp.gait.angles import SAGITTAL, sagittal_coordinates
    from gaitwarp.learn.samplers import ConditionSampler
    from gaitwarp.sim.conditions import ConditionLayout, Conditions
    from gaitwarp.sim.gait_env import policy_environment
    from gaitwarp.sim.reference_motion import ReferenceMotion
    from gaitwarp.sim.usd_asset import load_usd_asset

    module = load_script("diagnose_policy")
    spec = load_usd_asset()
    layout = ConditionLayout.from_spec(spec)
    # The shipped policy trained without the stance-ankle term (stance_ankle_feedback=0): with it and the knees'
    # lead the feedback and lead parts are not zero, so the sum checks all four parts.
    env, policy = policy_environment(str(cli.SHIPPED_POLICY), spec, ReferenceMotion.from_bvh(spec),
                                     Conditions.healthy(layout, 2, torch.device("cpu")), ConditionSampler(layout),
                                     device="cpu", env_options={"stance_ankle_feedback": 1.0,
                                                                   "reference_velocity_damping": 0.5,
                                                                   "reference_velocity_damping_joints": "knees"})
    obs = env.reset()
    with torch.no_grad():
        actions = policy.act_inference(obs)
    parts = module.right_leg_parts(env, actions)
    q = env.sim.torch("joint_q").clone()
    _, reference_qd = env._reference_pose()
    env.step(actions)
    assert parts.shape == (2, 3, 5)
    # The lead on the knee only: half the reference's velocity times kd / kp (the PD's lag of a moving target).
    kp, kd = wp.to_torch(env.controller.dof_kp), wp.to_torch(env.controller.dof_kd)
    knee = sagittal_coordinates(spec, "R")["knee"]
    knee_lead = 0.5 * kd[knee - 1] / kp[knee - 1] * reference_qd[:, knee - 1]
    torch.testing.assert_close(parts[:, 1, 1], SAGITTAL["knee"][1] * torch.rad2deg(knee_lead), atol=1e-4, rtol=1e-4)
    assert float(parts[:, 1, 1].abs().max()) > 0.1 and float(parts[:, [0, 2], 1].abs().max()) == 0.0
    for j, (joint, column) in enumerate((joint, sagittal_coordinates(spec, "R")[joint]) for joint in SAGITTAL):
        sign = SAGITTAL[joint][1]
        target = sign * torch.rad2deg(wp.to_torch(env.controller.target_q)[:, column - 7])
        torch.testing.assert_close(parts[:, j, :4].sum(1), target, atol=1e-3, rtol=0)
        torch.testing.assert_close(parts[:, j, 4], sign * torch.rad2deg(q[:, column]), atol=1e-4, rtol=0)
    # The torques of that step: tau_des as the controller holds it, the muscles' J^T A a + J^T P at its last substep.
    torques = module.right_leg_torques(env)
    assert torques.shape == (2, 3, 4)
    # J^T A a + J^T P entry by entry (each entry: one muscle's active torque per unit activation about one DoF).
    # The step ends by restarting its fallen agents, which re-evaluates every agent's muscles in the state after
    # the last substep, so J^T A and J^T P are one substep (2 ms) newer than the applied torque: close, not equal.
    entries = env.sim.msm.muscles
    entry_muscle, entry_dof = (torch.as_tensor(a.numpy()).long() for a in (entries.entry_muscle, entries.entry_dof))
    muscles = env.sim.torch("jtp").clone()
    muscles.index_add_(1, entry_dof, env.sim.torch("jta") * env.sim.torch("activation")[:, entry_muscle])
    for j, (joint, column) in enumerate((joint, sagittal_coordinates(spec, "R")[joint]) for joint in SAGITTAL):
        sign = SAGITTAL[joint][1]
        torch.testing.assert_close(torques[:, j, 0], sign * wp.to_torch(env.controller.desired_torque)[:, column - 7])
        torch.testing.assert_close(torques[:, j, 1], sign * muscles[:, column - 1], atol=3.0, rtol=0.05)
        # The reach of that newer state holds its torque at any activation in [0, 1]: at its own activations,
        # with every muscle that turns the joint one way fully on and the rest off, and not beyond.
        least, most = torques[:, j, 2], torques[:, j, 3]
        assert bool((least <= sign * muscles[:, column - 1] + 1e-3).all())
        assert bool((sign * muscles[:, column - 1] <= most + 1e-3).all())
        one_way = torch.zeros_like(muscles).index_add_(1, entry_dof, env.sim.torch("jta").clamp(min=0.0))
        extreme = sign * (env.sim.torch("jtp") + one_way)[:, column - 1]
        torch.testing.assert_close(extreme, most if sign > 0 else least)
        assert bool((least < most).all())  # muscles turn each of these joints both ways
    assert float(torques.abs().max()) > 1.0  # [N m]: a walking step asks something of these joints
    ankle_feedback = parts[:, 2, 3].abs().max()
    assert float(ankle_feedback) > 0.1 and float(ankle_feedback) <= math.degrees(0.6) + 1e-3


def test_fall_directions_reads_the_head_offset_of_fallen_agents():
    """Forward / backward / sideways by the larger horizontal component of the head's offset; the upright are
    counted apart whatever their offset."""
    module = load_script("diagnose_policy")
    offset = torch.tensor([[0.1, 0.9, 0.8], [0.2, 0.5, -0.6], [-0.7, 0.4, 0.3], [0.6, 0.4, -0.2], [0.0, 1.6, 0.9]])
    fell = torch.tensor([True, True, True, True, False])
    assert module.fall_directions(offset, fell) == {"forward": 1, "backward": 1, "sideways": 2, "upright": 1}


def test_resume_reads_env_options_newer_than_the_checkpoint_as_defaults():
    import dataclasses

    from gaitwarp.sim.gait_env import GaitEnvConfig

    module = load_script("train_policy")
    options = module._EnvOptions(GaitEnvConfig())
    older = {k: v for k, v in dataclasses.asdict(GaitEnvConfig()).items() if k != "balance_feedback"}
    options.load_state_dict(older)  # a checkpoint written before the option existed
    with pytest.raises(SystemExit, match="balance_feedback"):
        module._EnvOptions(GaitEnvConfig(balance_feedback=1.0)).load_state_dict(older)


def test_env_options_parse_booleans_and_policies_from_before_the_per_agent_curriculum():
    from gaitwarp.sim.gait_env import GaitEnvConfig, trained_env_options

    module = load_script("train_policy")
    assert module.env_config_from(["curriculum_per_agent=0"]).curriculum_per_agent is False
    assert module.env_config_from(["curriculum_per_agent=true"]).curriculum_per_agent is True
    assert module.env_config_from(["reference_sagittal=normative"]).reference_sagittal == "normative"
    config = module.env_config_from(["stance_ankle_feedback=0", "pose_weight=2"])
    assert (config.stance_ankle_feedback, config.pose_weight) == (0.0, 2.0)
    with pytest.raises(SystemExit, match="curriculum_per_agent takes 0, 1, false or true"):
        module.env_config_from(["curriculum_per_agent=yes"])
    with pytest.raises(SystemExit, match="expected KEY=VALUE with KEY one of"):
        module.env_config_from(["stance_ankle=0"])
    # A run recorded without the options drew every agent at one level and did not observe its heading:
    # resumed, it still does (and asking for per-agent draws is an error); a new run takes them by --env.
    assert trained_env_options({"alive_reward": 0.2}) == {"curriculum_per_agent": False,
                                                          "heading_observation": False, "alive_reward": 0.2}
    assert trained_env_options({"curriculum_per_agent": True})["curriculum_per_agent"] is True
    assert trained_env_options({"heading_observation": True})["heading_observation"] is True
    older = {"alive_reward": 0.2}
    module._EnvOptions(module.env_config_from([], trained_env_options(older))).load_state_dict(older)
    with pytest.raises(SystemExit, match="curriculum_per_agent"):
        module._EnvOptions(module.env_config_from([], {"alive_reward": 0.2})).load_state_dict(older)
    fresh = module.env_config_from(["heading_observation=1"], trained_env_options(older))
    assert fresh.heading_observation is True and fresh.curriculum_per_agent is False
    assert GaitEnvConfig().heading_observation is True  # a run from the defaults observes it


def test_a_run_from_a_policy_file_keeps_its_observation_and_options_unless_told_to_observe_the_heading(tmp_path):
    """A run from a file's weights observes what that file's run did, with its options; from a file trained
    without the heading, ``--env heading_observation=true`` widens its first layers by two zero columns; a fresh
    policy on a file's muscle network observes the heading, as new policies do. The narrow file is made here (a
    fresh policy told not to observe the heading), so the test holds whichever observation the shipped file has."""
    from gaitwarp.learn.checkpoint import load_checkpoint

    args = ["train", "--device", "cpu", "--envs", "2", "--minutes", "0.02", "--steps-per-env", "2",
            "--muscle-buffer", "100", "--muscle-warmup", "2", "--no-progress", "--freeze-muscles"]
    # The shipped file continued from its weights keeps its observation and options: the next test.
    cli.main(args + ["--init-from", str(cli.SHIPPED_POLICY), "--init-muscles-only", "--env", "heading_observation=false",
                     "--env", "pose_weight=3", "--run", str(tmp_path / "narrow")])
    narrow_path = str(tmp_path / "narrow" / "policy.pt")
    narrow = load_checkpoint(narrow_path)
    assert narrow["env_config"]["heading_observation"] is False and narrow["env_config"]["pose_weight"] == 3
    cli.main(args + ["--init-from", narrow_path, "--run", str(tmp_path / "narrow_continued")])
    narrow_continued = load_checkpoint(str(tmp_path / "narrow_continued" / "policy.pt"))
    assert narrow_continued["num_obs"] == narrow["num_obs"] and narrow_continued["iteration"] > narrow["iteration"]
    assert narrow_continued["env_config"]["heading_observation"] is False
    # Continued with the heading observed: the weights widened by two zero columns, then a few updates at a
    # fixed small learning rate (a fresh policy's first updates at the adaptive one move it by a sixth of its size).
    cli.main(args + ["--init-from", narrow_path, "--env", "heading_observation=true", "--learning-rate", "1e-6",
                     "--desired-kl", "0", "--run", str(tmp_path / "heading")])
    heading = load_checkpoint(str(tmp_path / "heading" / "policy.pt"))
    assert heading["num_obs"] == narrow["num_obs"] + 2 and heading["env_config"]["heading_observation"] is True
    assert heading["iteration"] > narrow["iteration"] and heading["env_config"]["pose_weight"] == 3
    columns = 23 * 15 + 2  # the heading's place in the observation, after the bodies and the phase
    before, after = narrow["policy"]["actor.0.weight"].float(), heading["policy"]["actor.0.weight"].float()
    kept = torch.cat([after[:, :columns], after[:, columns + 2:]], 1)
    assert (kept - before).abs().max() < 0.1 * before.abs().max()
    assert after[:, columns:columns + 2].abs().max() < 0.1 * before.abs().max()
    cli.main(args + ["--init-from", narrow_path, "--init-muscles-only", "--run", str(tmp_path / "fresh")])
    fresh = load_checkpoint(str(tmp_path / "fresh" / "policy.pt"))
    assert fresh["num_obs"] == narrow["num_obs"] + 2 and fresh["env_config"]["heading_observation"] is True
    assert fresh["env_config"]["pose_weight"] == 3  # the file's other options


def test_a_run_continues_the_shipped_run_hRH3WKA2_from_its_weights(tmp_path):
    """The shipped file, run hRH3WKA2's, is what a later session continues that run from (its checkpoint does not outlast
    a session): a run from it observes the heading, refines the muscles with the legs' sagittal DoFs weighted 3,
    counts the knees 4 times and the ankles 3 times in the pose term and leads the knees' PD targets by half the
    reference's velocity as hRH3WKA2 did, at its iteration count and anatomy level."""
    from gaitwarp.learn.checkpoint import load_checkpoint

    seed_path = cli.SHIPPED_POLICY
    seed = load_checkpoint(str(seed_path))
    assert seed["env_config"]["heading_observation"] is True and seed["iteration"] == 6196
    assert seed["env_config"]["muscle_refinement_steps"] == 30
    assert seed["env_config"]["muscle_refinement_leg_weight"] == 3.0
    assert seed["env_config"]["pose_knee_weight"] == 4.0
    assert seed["env_config"]["pose_ankle_weight"] == 3.0
    assert seed["env_config"]["reference_velocity_damping"] == 0.5
    assert seed["env_config"]["reference_velocity_damping_joints"] == "knees"
    cli.main(["train", "--device", "cpu", "--envs", "2", "--minutes", "0.02", "--steps-per-env", "2",
              "--muscle-buffer", "100", "--no-progress", "--freeze-muscles", "--learning-rate", "1e-4",
              "--init-from", str(seed_path), "--run", str(tmp_path / "hRH3WKA2")])
    continued = load_checkpoint(str(tmp_path / "hRH3WKA2" / "policy.pt"))
    assert continued["num_obs"] == seed["num_obs"]
    assert all(continued["env_config"][key] == value for key, value in seed["env_config"].items())
    assert continued["iteration"] > seed["iteration"]
    assert continued["curriculum_level"] >= seed["curriculum_level"]
    # Its weights, moved by a couple of small updates (a fresh layer's would differ by their whole size).
    first_layer = [file["policy"]["actor.0.weight"].float() for file in (seed, continued)]
    assert (first_layer[0] - first_layer[1]).abs().max() < 0.1 * first_layer[0].abs().max()


def test_train_policy_refuses_a_learning_rate_above_the_schedules_cap(tmp_path, capsys):
    module = load_script("train_policy")
    with pytest.raises(SystemExit):
        module.main(["--run", str(tmp_path / "run"), "--learning-rate", "3e-3", "--learning-rate-max", "1e-3"])
    assert "--learning-rate 0.003 must be in (0, --learning-rate-max 0.001]" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_probe_first_update_runs_each_schedule_from_the_same_weights(tmp_path):
    module = load_script("probe_first_update")
    out = tmp_path / "probe.json"
    module.main(["--device", "cpu", "--envs", "4", "--steps-per-env", "8", "--out", str(out)])
    report = json.loads(out.read_text())
    assert report["samples"] == 32 and list(report["schedules"]) == list(module.SCHEDULES)
    runs = report["schedules"]
    # The fixed rates stay put, the adaptive ones within their caps; from one start, a step 33 times larger
    # moves the policy further.
    assert runs["fixed 3e-4"]["learning_rate_at_end"] == 3e-4 and runs["fixed 1e-2"]["learning_rate_at_end"] == 1e-2
    assert runs["adaptive, cap 1e-3"]["learning_rate_at_end"] <= 1e-3
    assert runs["fixed 1e-2"]["kl"] > runs["fixed 3e-4"]["kl"]
    for shares in (report["before"], *runs.values()):
        assert len(shares["actor_live_units"]) == 3 and all(0.0 <= x <= 1.0 for x in shares["actor_live_units"])
    assert all(len(run["actor_live_units_normalized"]) == len(run["critic_live_units_normalized"]) == 3
               for run in runs.values())


def test_a_run_names_the_options_it_took_from_its_init_file():
    module = load_script("train_policy")
    inherited = module.env_config_from(["pose_weight=2"], {"reference_holding_ratio": 0.5})
    note = module.options_note(inherited, "policy.pt, then --env")
    assert note.startswith("env options other than the defaults (policy.pt, then --env): ")
    assert "reference_holding_ratio=0.5" in note and "pose_weight=2.0" in note and "action_clip" not in note
    assert module.options_note(module.env_config_from([]), "--env").endswith(": none")


def test_gated_curriculum_widens_only_in_iterations_with_few_falls():
    import types

    module = load_script("train_policy")
    env = types.SimpleNamespace(curriculum_level=0.0, assistance_level=0.0)
    gated, log = module._Curriculum(env, 4, gate=0.2, assistance_iterations=2), {}
    for falls in (0.5, 0.1, 0.3, 0.1, 0.1, 0.1, 0.1, 0.1):
        log = {"episode/falls_per_agent_s": falls}
        gated(None, log)
    # Six of the eight iterations fell less than 0.2 times per agent and second; four steps of 1/4 reach the top.
    assert env.curriculum_level == 1.0 and log["curriculum_level"] == 1.0
    env.curriculum_level = 0.0
    gated(None, {"episode/falls_per_agent_s": 0.1})
    assert env.curriculum_level == pytest.approx(0.25)
    with pytest.raises(KeyError, match="falls_per_agent_s"):
        gated(None, {})  # an env that does not report falls cannot gate
    ungated = module._Curriculum(env, 4, gate=0.0, assistance_iterations=2)
    ungated(None, {"episode/falls_per_agent_s": 9.0})
    assert env.curriculum_level == pytest.approx(0.5)
    # The gate is part of the run: resuming with another one is an error naming it; older checkpoints had none.
    ungated.load_state_dict({"level": 0.75})
    assert env.curriculum_level == 0.75
    with pytest.raises(SystemExit, match="curriculum gate"):
        gated.load_state_dict({"level": 0.75})


def test_assistance_goes_before_the_anatomies_widen_gated_by_the_assisted_falls():
    import types

    module = load_script("train_policy")
    env = types.SimpleNamespace(curriculum_level=0.0, assistance_level=1.0)
    curriculum = module._Curriculum(env, 4, gate=0.2, assistance_iterations=2)
    levels = []
    # While assisted, the assisted agents' falls gate (the unassisted ones fall often, and do not count);
    # once the assistance is gone, all agents' falls.
    for assisted_falls, falls in ((0.1, 0.9), (0.5, 0.9), (0.1, 0.9), (0.9, 0.1)):
        log = {"episode/assisted_falls_per_agent_s": assisted_falls, "episode/falls_per_agent_s": falls}
        curriculum(None, log)
        levels.append((log["assistance_level"], log["curriculum_level"]))
    assert levels == [(0.5, 0.0), (0.5, 0.0), (0.0, 0.0), (0.0, 0.25)]
    assert curriculum.state_dict() == {"level": 0.25, "gate": 0.2, "assistance": 0.0}
    curriculum.load_state_dict({"level": 0.5, "gate": 0.2, "assistance": 0.75})
    assert (env.curriculum_level, env.assistance_level) == (0.5, 0.75)
    curriculum.load_state_dict({"level": 0.5, "gate": 0.2})  # from before the assistance: none
    assert env.assistance_level == 0.0
