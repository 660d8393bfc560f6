"""The walking environment: shapes, reward terms, falls, resets that re-condition only the reset agents."""

import dataclasses
import math

import newton
import numpy as np
import pytest
import torch
import warp as wp

from gaitwarp.gait.angles import landing_normative_reference, normative_reference, sagittal_coordinates
from gaitwarp.learn.muscle_net import MuscleCoordinationNetwork
from gaitwarp.learn.ppo import Trainer, TrainerConfig
from gaitwarp.learn.samplers import ConditionSampler
from gaitwarp.sim.conditions import FIELDS, ConditionLayout, Conditions
from gaitwarp.sim.balance import GAIN_NAMES, TUNED_GAINS
from gaitwarp.sim.gait_env import HOLDING_OFFSETS, HOLDING_PHASES, GaitEnv, GaitEnvConfig
from gaitwarp.sim.muscle_control import network_input_size, network_mirror_map
from gaitwarp.sim.passive_load import reference_passive_ratio
from gaitwarp.sim.reference_motion import ReferenceMotion, mirror_joint_q
from gaitwarp.sim.rotations import quat_mul, quat_rotate
from gaitwarp.sim.simulator import Simulator


@pytest.fixture(scope="module")
def reference(spec):
    return ReferenceMotion.from_bvh(spec)


def _env(spec, reference, n=3, **config):
    layout = ConditionLayout.from_spec(spec)
    torch.manual_seed(0)
    net = MuscleCoordinationNetwork(network_input_size_for(spec), spec.muscle_count, hidden=(32, 32))
    return GaitEnv(spec, n, reference, net, ConditionSampler(layout), device="cpu",
                   config=GaitEnvConfig(**config), seed=1)


def network_input_size_for(spec):
    from gaitwarp.sim.muscle_layout import compute_anchors, compute_moment_arm_layout

    return len(compute_moment_arm_layout(spec, compute_anchors(spec)).entry_dof) + spec.dof_count - 6


def test_shapes_and_finiteness(spec, reference):
    env = _env(spec, reference)
    assert network_input_size(env.msm.moment_arm_layout) == network_input_size_for(spec)
    obs = env.reset()
    assert obs.shape == (3, env.num_obs) and env.num_actions == spec.dof_count - 6 + 1
    # 23 bodies x (position 3, 6D rotation 6, velocity 3, angular velocity 3) + phase 2 + heading 2 + J^T P 50
    # + C 279
    assert env.num_obs == 23 * 15 + 2 + 2 + 50 + (2 + 9 + 2 + 132 + 134)
    before = _env(spec, reference, heading_observation=False)  # as policies from before Session 37 observe
    assert before.num_obs == env.num_obs - 2
    assert before.mirror_maps()[0].index.shape == (before.num_obs,)
    obs, reward, done, extras = env.step(torch.randn(3, env.num_actions))
    assert torch.isfinite(obs).all() and torch.isfinite(reward).all()
    assert reward.shape == (3,) and done.dtype == torch.bool and extras["time_outs"].shape == (3,)
    for name, term in extras["reward_terms"].items():
        assert torch.all((term > 0) & (term <= 1)), name
    assert torch.all(obs[:, -279:].abs() <= 1.0 + 1e-5)  # conditions normalised to [-1, 1]


def test_reward_is_maximal_on_the_reference_motion(spec, reference):
    env = _env(spec, reference, pose_weight=2.0)
    env.reset()
    q, qd = env._reference_pose()
    env.sim.reset(None, joint_q=q, joint_qd=qd)
    env.average_velocity = env.target_speed()
    terms = env.reward_terms()
    torch.testing.assert_close(terms["step"], torch.ones(3), atol=1e-5, rtol=0)
    torch.testing.assert_close(terms["velocity"], torch.ones(3), atol=1e-6, rtol=0)
    torch.testing.assert_close(terms["pose"], torch.ones(3), atol=1e-6, rtol=0)
    # Moving the feet away from the reference lowers the step term; a wrong speed lowers the velocity term.
    q2 = q.clone()
    q2[:, 7] += 0.3  # FemurR's first angle is the first rotational coordinate: the right hip's flexion
    q2[:, 10] -= 0.2  # TibiaR's, the right knee's (FemurR's joint has 3 coordinates)
    q2[:, 8] += 0.5  # the hip's second angle (rotation), not a sagittal one: the pose term does not read it
    env.sim.reset(None, joint_q=q2, joint_qd=qd)
    env.average_velocity = env.target_speed() + 0.5
    lower = env.reward_terms()
    assert torch.all(lower["step"] < 0.99) and torch.all(lower["velocity"] < 0.2)
    # exp(-w (0.3^2 + 0.2^2)) with w = 2
    torch.testing.assert_close(lower["pose"], torch.full((3,), math.exp(-2.0 * 0.13)), atol=1e-5, rtol=0)


def test_pose_joint_weights_count_the_knees_and_ankles_errors_that_many_times(spec, reference):
    """r_pose = exp(-w (e_hip^2 + k e_knee^2 + a e_ankle^2), summed over both legs): the right knee off by 0.2 rad
    costs k times what the right hip off by 0.2 rad does, the ankle a times, the left leg as the right; k = 0
    drops the knees; a negative or infinite weight is named."""
    env = _env(spec, reference, pose_weight=2.0, pose_knee_weight=4.0, pose_ankle_weight=2.5)
    env.reset()
    q, qd = env._reference_pose()
    right, left = sagittal_coordinates(spec, "R"), sagittal_coordinates(spec, "L")

    def pose_term(env, coordinate):
        bent = q.clone()
        bent[:, coordinate] += 0.2
        env.sim.reset(None, joint_q=bent, joint_qd=qd)
        return env.reward_terms()["pose"]

    for coordinate, weight in [(right["hip"], 1.0), (right["knee"], 4.0), (left["knee"], 4.0),
                               (right["ankle"], 2.5), (left["ankle"], 2.5)]:
        torch.testing.assert_close(pose_term(env, coordinate), torch.full((3,), math.exp(-2.0 * weight * 0.04)),
                                   atol=1e-5, rtol=0)
    blind = _env(spec, reference, pose_weight=2.0, pose_knee_weight=0.0)
    blind.reset()
    torch.testing.assert_close(pose_term(blind, right["knee"]), torch.ones(3), atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match=r"pose_knee_weight must be finite and >= 0 .*got -1.0"):
        _env(spec, reference, pose_knee_weight=-1.0)
    with pytest.raises(ValueError, match=r"pose_ankle_weight must be finite and >= 0 .*got inf"):
        _env(spec, reference, pose_ankle_weight=math.inf)


def test_stance_ankle_feedback_scales_the_ankle_gains_only(spec, reference):
    env = _env(spec, reference, balance_feedback=0.5, stance_ankle_feedback=0.0)
    tuned = 0.5 * torch.tensor(TUNED_GAINS)
    expected = torch.where(torch.tensor([n.startswith("stance_ankle") for n in GAIN_NAMES]), 0.0, tuned)
    assert int((expected == 0).sum()) == 2
    torch.testing.assert_close(env.balance_gains, expected.repeat(3, 1))


def test_reference_velocity_damping_damps_toward_the_reference_velocity(spec, reference):
    """tau_des = kp (q_target - q) - kd (qd - share x qd_reference): at the reference's own pose and velocity,
    with no residual, share 1 asks for no torque at all, share 0 for the damping -kd qd_reference, share 0.5
    for half of it; on the knees only, share 1 asks for none at the knees and the full damping elsewhere; a share
    outside [0, 1], an unknown joint set and a joint set with no share are named."""
    torques = {}
    for share, joints in ((0.0, "all"), (0.5, "all"), (1.0, "all"), (1.0, "knees")):
        env = _env(spec, reference, reference_velocity_damping=share, reference_velocity_damping_joints=joints)
        env.reset()
        q, qd = env._reference_pose()
        env.sim.reset(None, joint_q=q, joint_qd=qd)
        env.sim.eval_jacobians()
        reference_q, lead, residual, feedback = env.pd_target_parts(torch.zeros(3, env.num_actions))
        wp.to_torch(env.controller.target_q).copy_(reference_q[:, 7:] + lead + residual + feedback)
        env.controller.eval_network_input(env.sim)
        torques[share if joints == "all" else joints] = wp.to_torch(env.controller.desired_torque).clone()
        kd = wp.to_torch(env.controller.dof_kd)[6:]
    knee = 3  # TibiaR's DoF among the rotational ones (coordinate 10: FemurR's three come first)
    assert float(qd[:, 6:].abs().max()) > 1.0  # [rad/s]: the cycle moves
    torch.testing.assert_close(torques[1.0], torch.zeros_like(torques[1.0]), atol=1e-3, rtol=0)
    torch.testing.assert_close(torques[0.0], -kd * qd[:, 6:], atol=1e-3, rtol=1e-4)
    torch.testing.assert_close(torques[0.5], 0.5 * torques[0.0], atol=1e-3, rtol=1e-4)
    assert float(torques[0.0][:, knee].abs().max()) > 1.0  # [N m]: the lag the option removes
    knees = torch.zeros(torques[0.0].shape[1], dtype=torch.bool)
    knees[[knee, sagittal_coordinates(spec, "L")["knee"] - 7]] = True
    torch.testing.assert_close(torques["knees"][:, knees], torch.zeros_like(torques[0.0][:, knees]),
                               atol=1e-3, rtol=0)
    torch.testing.assert_close(torques["knees"][:, ~knees], torques[0.0][:, ~knees], atol=1e-3, rtol=1e-4)
    with pytest.raises(ValueError, match=r"reference_velocity_damping must be in \[0, 1\], got 1.5"):
        _env(spec, reference, reference_velocity_damping=1.5)
    with pytest.raises(ValueError, match=r"reference_velocity_damping_joints: 'hips' is not one of"):
        _env(spec, reference, reference_velocity_damping_joints="hips")
    with pytest.raises(ValueError, match=r"reference_velocity_damping_joints='knees' needs reference_velocity_damping "
                                         r"in \(0, 1\]; got 0"):
        _env(spec, reference, reference_velocity_damping_joints="knees")


def test_muscle_refinement_option_refines_the_network_in_the_step(spec, reference):
    """muscle_refinement_steps gives the env's controller that many refinement steps after its network, the
    default none; a negative count is named."""
    assert _env(spec, reference).controller.refinement is None
    env = _env(spec, reference, muscle_refinement_steps=5)
    assert len(env.controller.refinement.momentum) == 5
    env.reset()
    obs, *_ = env.step(torch.zeros(3, env.num_actions))
    assert bool(torch.isfinite(obs).all())
    with pytest.raises(ValueError, match=r"muscle_refinement_steps must be >= 0 \(0: none\), got -1"):
        _env(spec, reference, muscle_refinement_steps=-1)


def test_muscle_refinement_leg_weight_weighs_the_legs_sagittal_dofs(spec, reference):
    """muscle_refinement_leg_weight sets the refinement's weight on the six sagittal hip, knee and ankle DoFs
    (named by the joint DoF names), 1 on the other 44; a weight that is not > 0, or one without refinement steps,
    is named."""
    from gaitwarp.gait.angles import sagittal_coordinates

    env = _env(spec, reference, muscle_refinement_steps=2, muscle_refinement_leg_weight=3.0)
    weight = env.controller.refinement.dof_weight.numpy()
    legs = sorted(c - 7 for side in ("R", "L") for c in sagittal_coordinates(spec, side).values())
    assert np.flatnonzero(weight == 3.0).tolist() == legs and len(legs) == 6
    assert int((weight == 1.0).sum()) == 44
    assert {spec.joint_dof_names[d].split(".")[0] for d in legs} == {"FemurR", "FemurL", "TibiaR", "TibiaL",
                                                                       "TalusR", "TalusL"}
    np.testing.assert_array_equal(_env(spec, reference, muscle_refinement_steps=2).controller.refinement
                                  .dof_weight.numpy(), np.ones(50))
    with pytest.raises(ValueError, match=r"muscle_refinement_leg_weight must be finite and > 0 \(1: all DoFs "
                                         r"alike\), got 0.0"):
        _env(spec, reference, muscle_refinement_steps=2, muscle_refinement_leg_weight=0.0)
    with pytest.raises(ValueError, match=r"muscle_refinement_leg_weight=3.0 needs muscle_refinement_steps > 0"):
        _env(spec, reference, muscle_refinement_leg_weight=3.0)


def test_normative_reference_option_tracks_the_normative_cycle(spec, reference):
    """``reference_sagittal="normative"``: the env's cycle (its targets, rewards and resets) is the normative
    version of the walk it was given; the reward is maximal on it; an unknown value names the valid ones."""
    env = _env(spec, reference, reference_sagittal="normative")
    np.testing.assert_array_equal(env.reference.joint_q, normative_reference(spec, reference).joint_q)
    env.reset()
    q, qd = env._reference_pose()
    env.sim.reset(None, joint_q=q, joint_qd=qd)
    env.average_velocity = env.target_speed()
    torch.testing.assert_close(env.reward_terms()["step"], torch.ones(3), atol=1e-5, rtol=0)
    walk_q, _ = reference.pose(env.phase)
    assert float((q[:, 7:] - walk_q[:, 7:]).abs().max()) > 0.2  # [rad]: not the walk's angles
    landing = _env(spec, reference, reference_sagittal="normative_landing")
    np.testing.assert_array_equal(landing.reference.joint_q, landing_normative_reference(spec, reference).joint_q)
    with pytest.raises(ValueError, match=r"reference_sagittal: 'walk' is not one of \('bvh', 'normative', "
                                         r"'normative_landing'\)"):
        _env(spec, reference, reference_sagittal="walk")


def test_fall_terminates_and_restarts(spec, reference):
    env = _env(spec, reference, alive_reward=0.25, pose_weight=2.0)
    env.reset()
    q = env.sim.torch("joint_q")
    # Agent 1 lies face down: root turned 90 deg about x, pelvis 0.15 m above the ground.
    q[1, 1] = 0.15
    q[1, 3:7] = torch.tensor([math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4)])
    newton.eval_fk(env.sim.model, env.sim.state.joint_q, env.sim.state.joint_qd, env.sim.state)
    assert env.fallen().tolist() == [False, True, False]
    obs, reward, done, extras = env.step(torch.zeros(3, env.num_actions))
    assert bool(done[1]) and not bool(extras["time_outs"][1]) and float(reward[1]) == 0.0
    # The upright agents earn the product of the terms plus the alive reward; the fallen one nothing.
    product = torch.stack(list(extras["reward_terms"].values())).prod(0)
    torch.testing.assert_close(reward[[0, 2]], product[[0, 2]] + 0.25, atol=1e-6, rtol=0)
    assert int(env.episode_step[1]) == 0 and int(env.episode_step[0]) == 1
    assert float(env.sim.torch("body_q")[1, 0, 1]) > 0.8  # restarted standing on the reference cycle
    assert torch.isfinite(obs).all()


def test_time_out_after_the_horizon(spec, reference):
    env = _env(spec, reference, horizon=2)
    env.reset()
    env.step(torch.zeros(3, env.num_actions))
    _, _, done, extras = env.step(torch.zeros(3, env.num_actions))
    assert torch.all(extras["time_outs"][~env.fallen()] | done)
    assert torch.all(done)


def test_reconditioning_round_touches_only_ended_agents(spec, reference):
    env = _env(spec, reference)
    env.reset()
    before = {f: getattr(env.msm.conditions, f).clone() for f in FIELDS}
    mass_before = env.msm.model.body_mass.numpy().copy()
    env._ended_since_round[1] = True
    env._recondition_ended()
    for f in FIELDS:
        after = getattr(env.msm.conditions, f)
        torch.testing.assert_close(after[[0, 2]], before[f][[0, 2]], rtol=0, atol=0)
    assert not torch.equal(env.msm.conditions.skeleton[1], before["skeleton"][1])
    B = env.msm.body_count
    mass = env.msm.model.body_mass.numpy()
    assert (mass[:B] == mass_before[:B]).all() and (mass[2 * B:] == mass_before[2 * B:]).all()
    assert not (mass[B:2 * B] == mass_before[B:2 * B]).all()
    assert not bool(env._ended_since_round.any())


def test_first_and_reconditioned_anatomies_are_drawn_each_at_its_own_level(spec, reference):
    layout = ConditionLayout.from_spec(spec)
    net = MuscleCoordinationNetwork(network_input_size_for(spec), spec.muscle_count, hidden=(32, 32))
    # The last: every agent drawn at the top of its per-agent range, which is the one level for all again.
    for per_agent, top_share, mean_abs_u_times_blend in ((False, 0.0, 0.5 * 0.5), (True, 0.0, 0.5 * 0.25),
                                                         (True, 1.0, 0.5 * 0.5)):
        env = GaitEnv(spec, 64, reference, net, ConditionSampler(layout), device="cpu", seed=1,
                      config=GaitEnvConfig(curriculum_per_agent=per_agent, curriculum_top_share=top_share),
                      curriculum_level=0.5)
        first = env.msm.conditions.torsion.abs()
        env._ended_since_round[:] = True
        env._recondition_ended()
        # Torsion is u x 0.55 rad with u uniform in [-1, 1], blended toward 0: at one level 0.5 for all,
        # E|torsion| = 0.5 x 0.5 x 0.55; per agent, blends uniform in [0, 0.5] halve it.
        for torsion in (first, env.msm.conditions.torsion.abs()):
            assert float(torsion.mean()) == pytest.approx(mean_abs_u_times_blend * 0.55, rel=0.25)


def test_ppo_runs_end_to_end_on_the_gait_env(spec, reference, tmp_path):
    env = _env(spec, reference, n=2)
    cfg = TrainerConfig.from_dict({"steps_per_env": 4, "policy": {"actor_hidden": [32], "critic_hidden": [32]},
                                   "algorithm": {"num_minibatches": 2, "num_epochs": 1}})
    trainer = Trainer(env, cfg, seed=0)
    logs = trainer.learn(2, log_path=str(tmp_path / "log.csv"), checkpoint_path=str(tmp_path / "ckpt.pt"),
                         progress=False)
    assert len(logs) == 2 and math.isfinite(logs[-1]["loss/value"])
    assert (tmp_path / "ckpt.pt").exists() and (tmp_path / "log.csv").read_text().count("\n") == 3
    assert wp.get_device(env.sim.device).is_cpu


def test_reconditioned_agents_are_reported_as_truncated(spec, reference):
    """An agent given a new anatomy in a round loses its running episode: the step reports it done (time-out)."""
    env = _env(spec, reference, recondition_interval=1)
    env.reset()
    env._ended_since_round[1] = True  # agent 1 ended earlier in this round
    _, _, done, extras = env.step(torch.zeros(3, env.num_actions))
    assert bool(done[1]) and bool(extras["time_outs"][1])
    assert not bool(done[0]) and not bool(done[2])
    assert int(env.episode_step[1]) == 0


def test_reference_tuples_are_the_controller_input_at_perturbed_reference_states(spec, reference):
    """Rows equal (J^T A, kp (target - q) - kd qd - J^T P) / 200 at the pose the env was put in, with the
    noise in proportion to the cycle: joints the walk does not move (spine) stay at their reference angle."""
    from gaitwarp.sim.muscle_control import NETWORK_INPUT_SCALE

    env = _env(spec, reference, n=4)
    rows = env.reference_tuples()
    ctl, sim = env.controller, env.sim
    N = sim.msm.moment_arm_layout.entry_dof.shape[0]
    assert rows.shape == (4, N + spec.dof_count - 6) and torch.isfinite(rows).all()
    q, qd = sim.torch("joint_q")[:, 7:], sim.torch("joint_qd")[:, 6:]
    kp, kd = wp.to_torch(ctl.dof_kp)[6:], wp.to_torch(ctl.dof_kd)[6:]
    tau = kp * (wp.to_torch(ctl.target_q) - q) - kd * qd
    torch.testing.assert_close(rows[:, N:] * NETWORK_INPUT_SCALE, tau - sim.torch("jtp")[:, 6:], rtol=1e-4, atol=1e-3)
    torch.testing.assert_close(rows[:, :N] * NETWORK_INPUT_SCALE, sim.torch("jta"), rtol=1e-5, atol=1e-4)
    # Coordinates the cycle holds still (spine, neck, head) get only the 0.01 rad floor.
    cycle_q, _ = reference.pose(torch.linspace(0, 1, 50))
    still = cycle_q[:, 7:].std(0) < 1e-6
    assert int(still.sum()) >= 9
    assert float((q[:, still] - cycle_q[:1, 7:][:, still]).abs().max()) < 0.06  # 6 sigma
    assert float((q[:, ~still] - cycle_q[:1, 7:][:, ~still]).abs().max()) > 0.06  # the moving joints are spread


def test_muscle_warm_start_lowers_the_torque_error(spec, reference):
    """Regression on reference tuples lowers the torque error on fresh reference tuples (held out)."""
    from gaitwarp.learn.muscle_training import MuscleNetworkTrainer, MuscleTrainingConfig

    env = _env(spec, reference, n=8)
    lay = env.msm.moment_arm_layout
    trainer = MuscleNetworkTrainer(env.network, lay.entry_muscle, lay.entry_dof, spec.dof_count,
                                   MuscleTrainingConfig(capacity=64, batch_size=32, epochs=20))
    held_out = trainer.clip_to_reach(torch.cat([env.reference_tuples() for _ in range(4)]))
    before = float(trainer.loss(held_out)[1].detach())
    trainer.warm_start(env.reference_tuples, 4, lr=3e-3, generator=torch.Generator().manual_seed(0))
    after = float(trainer.loss(held_out)[1].detach())
    assert after < 0.8 * before, (before, after)
    assert trainer.optimizer.param_groups[0]["lr"] == trainer.config.lr


def test_balance_feedback_adds_its_offsets_to_the_pd_targets(spec, reference):
    plain, balanced = _env(spec, reference), _env(spec, reference, balance_feedback=1.0)
    for env in (plain, balanced):
        env.reset()
    state = balanced.sim.torch("body_q").clone(), balanced.sim.torch("body_qd").clone()
    torch.testing.assert_close(state[0], plain.sim.torch("body_q"))  # same seed, same start
    expected = balanced.balance.offsets(*state, balanced.body_mass, balanced.phase, balanced.target_speed(),
                                        balanced.balance_gains)
    assert expected.abs().max() > 1e-3
    actions = torch.full((3, plain.num_actions), 0.5)
    for env in (plain, balanced):
        env.step(actions)
    torch.testing.assert_close(wp.to_torch(balanced.controller.target_q) - wp.to_torch(plain.controller.target_q),
                               expected, atol=1e-6, rtol=0)


def test_stance_ankle_offset_from_the_reference_pose(spec, reference):
    """``stance_ankle_offset="reference"``: an agent on its reference pose gets only the speed-error part of the
    stance-ankle feedback (the offset's deviation is 0), the hips' feedback unchanged; a bad value is named."""
    raw = _env(spec, reference, balance_feedback=1.0)
    relative = _env(spec, reference, balance_feedback=1.0, stance_ankle_offset="reference")
    targets = {}
    for name, env in (("raw", raw), ("relative", relative)):
        env.reset()
        reference_q, reference_qd = env._reference_pose()
        env.sim.reset(None, joint_q=reference_q, joint_qd=reference_qd)
        state = env.sim.torch("body_q").clone(), env.sim.torch("body_qd").clone()
        env.step(torch.zeros((3, env.num_actions)))
        targets[name] = wp.to_torch(env.controller.target_q) - reference_q[:, 7:]
    speed_only = torch.where(torch.tensor([n == "stance_ankle_flexion_per_velocity" for n in GAIN_NAMES]),
                             relative.balance_gains, 0.0)
    speed_term = relative.balance.offsets(*state, relative.body_mass, relative.phase, relative.target_speed(),
                                          speed_only)
    ankles = [sagittal_coordinates(spec, side)["ankle"] - 7 for side in ("R", "L")]
    others = [c for c in range(targets["raw"].shape[1]) if c not in ankles]
    torch.testing.assert_close(targets["relative"][:, ankles], speed_term[:, ankles], atol=1e-5, rtol=0)
    torch.testing.assert_close(targets["relative"][:, others], targets["raw"][:, others], atol=1e-6, rtol=0)
    assert float((targets["raw"][:, ankles] - targets["relative"][:, ankles]).abs().max()) > 0.01  # [rad]
    with pytest.raises(ValueError, match=r"stance_ankle_offset: 'com' is not one of \('raw', 'reference'\)"):
        _env(spec, reference, stance_ankle_offset="com")
    with pytest.raises(ValueError, match=r"curriculum_top_share must be in \[0, 1\], got -0.1"):
        _env(spec, reference, curriculum_top_share=-0.1)


def _sided(name):
    """The other side's name by the file's conventions (FemurL / FemurR, L_Soleus / R_Soleus), else the name.
    (The same rule as gaitwarp's ``mirror_name``: the simulated check below tests the physics it implies.)"""
    if name[:2] in ("L_", "R_"):
        return ("R_" if name[0] == "L" else "L_") + name[2:]
    if name[-1:] in ("L", "R"):
        return name[:-1] + ("R" if name[-1] == "L" else "L")
    return name


def _yaw(angle: float) -> np.ndarray:
    """The unit quaternion (x, y, z, w) of a turn by ``angle`` [rad] about +y (up)."""
    return np.array([0.0, math.sin(angle / 2.0), 0.0, math.cos(angle / 2.0)])


def test_heading_observation_is_the_pelvis_yaw_and_the_rest_is_heading_invariant(spec, reference):
    # Agent 1 is agent 0 turned 0.7 rad about +y: only the heading entries tell them apart, by that turn.
    layout = ConditionLayout.from_spec(spec)
    torch.manual_seed(0)
    net = MuscleCoordinationNetwork(network_input_size_for(spec), spec.muscle_count, hidden=(32, 32))
    env = GaitEnv(spec, 2, reference, net, ConditionSampler(layout), device="cpu",
                  conditions=Conditions.healthy(layout, 2, "cpu"))
    q = reference.pose(torch.tensor([0.3]))[0].double().numpy()
    q[:, 3:7] = quat_mul(_yaw(0.2), q[:, 3:7])
    turned = q.copy()
    turned[:, 0:3] = quat_rotate(_yaw(0.7), q[:, 0:3])
    turned[:, 3:7] = quat_mul(_yaw(0.7), q[:, 3:7])
    qd = np.zeros((2, spec.dof_count))
    qd[:, 6:] = np.random.default_rng(1).normal(0.0, 0.5, spec.dof_count - 6)  # joint rates, the same for both
    env.sim.reset(joint_q=torch.tensor(np.concatenate([q, turned]), dtype=torch.float32),
                  joint_qd=torch.tensor(qd, dtype=torch.float32))
    env.sim.eval_jacobians()
    obs = env._observation()
    heading = env.heading_columns
    assert heading == slice(23 * 15 + 2, 23 * 15 + 4)  # after the bodies and the phase
    forward = quat_rotate(np.concatenate([q, turned])[:, 3:7], np.array([0.0, 0.0, 1.0]))
    yaw = np.arctan2(forward[:, 0], forward[:, 2])  # the pelvis +z's direction from world +z
    assert abs(yaw[1] - yaw[0] - 0.7) < 1e-6 and abs(yaw[0]) > 0.1
    torch.testing.assert_close(obs[:, heading], torch.tensor(np.stack([np.sin(yaw), np.cos(yaw)], 1),
                                                             dtype=torch.float32), atol=1e-5, rtol=0)
    rest = torch.ones(env.num_obs, dtype=torch.bool)
    rest[heading] = False
    assert obs[0, rest].abs().max() > 0.5
    torch.testing.assert_close(obs[1, rest], obs[0, rest], atol=1e-4, rtol=0)


def test_a_policy_trained_without_the_heading_continues_with_it_unchanged(spec, reference, tmp_path):
    """train_policy.py --init-from a file trained without the heading, with --env heading_observation=true:
    the widened policy's actions and values on the wider observation are the file's on its own, and the new
    inputs sit where the environment puts the heading (inserted before the phase they change the actions)."""
    from gaitwarp.learn.checkpoint import load_checkpoint
    from gaitwarp.learn.policy_io import insert_observation_inputs, load_policy, save_policy
    from gaitwarp.learn.ppo import ActorCritic, ActorCriticConfig

    narrow_env, wide_env = (_env(spec, reference, heading_observation=h) for h in (False, True))
    assert narrow_env.heading_columns is None
    narrow, wide = narrow_env.reset(), wide_env.reset()
    heading = wide_env.heading_columns
    torch.testing.assert_close(torch.cat([wide[:, :heading.start], wide[:, heading.stop:]], 1), narrow,
                               atol=0, rtol=0)
    torch.manual_seed(2)
    config = ActorCriticConfig(actor_hidden=(64, 64), critic_hidden=(64, 64), actor_output_gain=1.0)
    policy = ActorCritic(narrow_env.num_obs, narrow_env.num_actions, config)
    policy.update_normalization(narrow + 0.3 * torch.randn(50, *narrow.shape))
    path = tmp_path / "policy.pt"
    save_policy(str(path), policy, dataclasses.asdict(config), narrow_env.network, narrow_env.num_obs,
                narrow_env.num_actions)
    payload = load_checkpoint(str(path))
    stored = load_policy(payload, str(path), narrow_env.num_obs, narrow_env.num_actions, "cpu")

    def widened(at):
        return load_policy(insert_observation_inputs(payload, str(path), at, 2), str(path), wide_env.num_obs,
                           wide_env.num_actions, "cpu")

    with torch.no_grad():
        grown = widened(heading.start)
        torch.testing.assert_close(grown.act_inference(wide), stored.act_inference(narrow), atol=1e-5, rtol=0)
        torch.testing.assert_close(grown.value(wide), stored.value(narrow), atol=1e-5, rtol=0)
        shifted = widened(heading.start - 2)  # before the phase instead of after it
        assert (shifted.act_inference(wide) - stored.act_inference(narrow)).abs().max() > 1e-3
    with pytest.raises(ValueError, match="cannot insert 2 observations before column 999"):
        insert_observation_inputs(payload, str(path), 999, 2)


def _mirror_pair(spec, reference, **config):
    """Agent 0: a random anatomy in a perturbed reference pose with random velocities. Agent 1: its mirror image,
    built independently of GaitEnv.mirror_maps (conditions swapped by name, the pose by mirror_joint_q, the
    phase half a cycle on), set in the simulation with J current. Returns the environment."""
    layout = ConditionLayout.from_spec(spec)
    one = ConditionSampler(layout).sample(1, torch.Generator().manual_seed(3), level=1.0)
    both = {}
    for f in FIELDS:
        names = layout.column_names[f]
        value = getattr(one, f)
        both[f] = torch.cat([value, value[:, [names.index(_sided(n)) for n in names]]])
    torch.manual_seed(0)
    net = MuscleCoordinationNetwork(network_input_size_for(spec), spec.muscle_count, hidden=(32, 32))
    env = GaitEnv(spec, 2, reference, net, ConditionSampler(layout), device="cpu", conditions=type(one)(**both),
                  config=GaitEnvConfig(**config))
    rng = np.random.default_rng(0)
    q, qd = (x.double().numpy() for x in reference.pose(torch.tensor([0.3])))
    q[:, 7:] += rng.normal(0.0, 0.1, q[:, 7:].shape)
    q[:, 3:7] = quat_mul(_yaw(0.4), q[:, 3:7])  # turned away from +z: the mirror image turns the other way
    qd += rng.normal(0.0, 0.5, qd.shape)
    joint_velocity = np.zeros_like(q)
    joint_velocity[:, 7:] = qd[:, 6:]  # non-root DoFs are the non-root coordinates' rates
    qd_mirror = np.concatenate([qd[:, :3] * [-1.0, 1.0, 1.0], qd[:, 3:6] * [1.0, -1.0, -1.0],
                                mirror_joint_q(spec, joint_velocity)[:, 7:]], axis=1)
    env.phase = torch.tensor([0.3, 0.8])
    env.sim.reset(joint_q=torch.tensor(np.concatenate([q, mirror_joint_q(spec, q)]), dtype=torch.float32),
                  joint_qd=torch.tensor(np.concatenate([qd, qd_mirror]), dtype=torch.float32))
    env.sim.eval_jacobians()
    return env


def test_mirror_maps_match_the_simulated_mirror_image(spec, reference):
    # Agent 1 is agent 0's mirror image, simulated: its observation must be agent 0's, mapped.
    env = _mirror_pair(spec, reference)
    obs = env._observation()
    observation_mirror, action_mirror = env.mirror_maps()
    assert obs[0].abs().max() > 0.5 and (obs[0] - obs[1]).abs().max() > 0.5  # the two do differ
    # float32 forward kinematics and passive muscle forces: errors up to 2e-6 measured, bound 1e-5.
    torch.testing.assert_close(obs[1], observation_mirror(obs[0]), atol=1e-5, rtol=0)
    x = torch.randn(4, env.num_obs)
    torch.testing.assert_close(observation_mirror(observation_mirror(x)), x, atol=0, rtol=0)
    # The symmetric reference cycle half a cycle on is its own mirror image: residual targets on it mirror with it.
    phase = torch.linspace(0.0, 1.0, 41)[:-1]
    now, later = reference.pose(phase)[0], reference.pose(phase + 0.5)[0]
    phase_speed = torch.linspace(-1.0, 1.0, 40)[:, None]
    target = torch.cat([now[:, 7:], phase_speed], dim=1)
    torch.testing.assert_close(action_mirror(target), torch.cat([later[:, 7:], phase_speed], dim=1), atol=1e-5, rtol=0)
    assert now[:, 7:].abs().max() > 1.0
    env.reference = ReferenceMotion.from_bvh(spec, symmetric=False)  # the capture as it is: no mirror map
    with pytest.raises(ValueError, match="not its own mirror image"):
        env.mirror_maps()


def test_network_mirror_map_matches_the_simulated_mirror_image_and_the_average_is_symmetric(spec, reference):
    """With agent 1 the simulated mirror image of agent 0 and its PD targets mirror_joint_q of agent 0's, its
    network input row is agent 0's under network_mirror_map (J^T A, tau_des - J^T P); the map and its muscle
    permutation are involutions. With muscle_network_mirror_average the excitations are (f(x) + P f(M x)) / 2, by
    hand, and agent 1's are agent 0's mirrored, which the random network alone does not give; a J^T non-zero
    without its mirror entry is named."""
    env = _mirror_pair(spec, reference, muscle_network_mirror_average=True)
    controller, layout = env.controller, env.msm.moment_arm_layout
    q = env.sim.torch("joint_q")[0].double().numpy()
    target = q + np.random.default_rng(1).normal(0.0, 0.2, q.shape)
    wp.to_torch(controller.target_q).copy_(torch.tensor(np.stack([target, mirror_joint_q(spec, target)])[:, 7:]))
    controller.eval_network_input(env.sim)
    x = wp.to_torch(controller.network_input).clone()
    source, sign, muscle = (torch.as_tensor(v) for v in network_mirror_map(spec, layout))
    assert (x[0] - x[1]).abs().max() > 0.1  # the two rows do differ
    # float32 kinematics, moment arms and passive forces (over the input scale): errors ~1e-6, bound 1e-5.
    torch.testing.assert_close(x[1], x[0, source] * sign.float(), atol=1e-5, rtol=0)
    assert torch.equal(source[source], torch.arange(len(source))) and torch.equal(muscle[muscle],
                                                                                 torch.arange(len(muscle)))
    assert torch.equal(sign * sign[source], torch.ones_like(sign))
    controller(env.sim)
    excitation = env.sim.torch("muscle_excitation")
    with torch.no_grad():
        plain = env.network(x)
        expected = 0.5 * (plain + env.network(x[:, source] * sign.float())[:, muscle])
    torch.testing.assert_close(excitation, expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(excitation[1], excitation[0, muscle], atol=1e-5, rtol=0)
    assert (plain[1] - plain[0, muscle]).abs().max() > 1e-2
    kept = np.ones(len(layout.entry_dof), bool)
    kept[0] = False  # the first muscle's first J^T non-zero: its mirror entry stays
    one_sided = dataclasses.replace(layout, entry_muscle=layout.entry_muscle[kept], entry_dof=layout.entry_dof[kept])
    with pytest.raises(ValueError, match=rf"muscle {spec.muscle_name[muscle[0]]} on DoF .* has no mirror entry"):
        network_mirror_map(spec, one_sided)



def test_holding_ratio_bends_only_a_contracted_ankle_into_poses_it_can_hold(spec, reference):
    # Agent 1's right calf muscles at their shortest rest lengths (an equinus): the reference ankle cannot be
    # held anywhere on the cycle (tests/test_passive_load.py), so at each of the holding phases that agent's
    # right ankle reference moves by the smallest offset that brings the ankle's passive load within the ratio
    # (plantar flexion), all of its other coordinates and the healthy agent's staying as they were; the
    # environment restarts agents on the bent cycle.
    layout = ConditionLayout.from_spec(spec)
    conditions = ConditionSampler(layout).sample(2, torch.Generator().manual_seed(0), level=0.0)
    for name in ("Gastrocnemius_Lateral_Head", "Gastrocnemius_Medial_Head", "Soleus", "Soleus1"):
        m = spec.muscle_index(f"R_{name}")
        conditions.muscle_length[1, m] = float(layout.lower["muscle_length"][m])
    torch.manual_seed(0)
    net = MuscleCoordinationNetwork(network_input_size_for(spec), spec.muscle_count, hidden=(32, 32))
    env = GaitEnv(spec, 2, reference, net, ConditionSampler(layout), device="cpu", conditions=conditions,
                  config=GaitEnvConfig(reference_holding_ratio=0.5, reference_sagittal="normative"))
    ankle = sagittal_coordinates(spec, "R")["ankle"]
    offset = torch.stack([env.reference_offset(torch.full((2,), k / HOLDING_PHASES)) for k in range(HOLDING_PHASES)])
    assert torch.count_nonzero(offset[:, 0]) == 0
    assert torch.count_nonzero(offset[:, 1, :ankle]) == 0 and torch.count_nonzero(offset[:, 1, ankle + 1:]) == 0
    bend = offset[:, 1, ankle]
    assert torch.all(bend > 0.0) and torch.all(bend <= max(HOLDING_OFFSETS) + 1e-6)  # plantar flexion everywhere

    def ankle_load(bent):
        ratio = reference_passive_ratio(Simulator(env.msm), env.reference, phases=HOLDING_PHASES, offset_at=bent)
        return ratio[:, 1, ankle - 7]

    held = ankle_load(env.reference_offset)
    assert torch.all((held <= 0.5) | torch.isclose(bend, torch.tensor(max(HOLDING_OFFSETS))))
    assert int((held <= 0.5).sum()) >= HOLDING_PHASES // 2

    def one_step_less(phase):  # the bend 0.1 rad smaller at every holding phase
        less = env.reference_offset(phase).clone()
        less[1, ankle] -= 0.1
        return less

    short = ankle_load(one_step_less)
    assert torch.all(short[held <= 0.5] > 0.5)  # the smallest offset that holds
    # Between the holding phases the bend is linear in the phase.
    half = env.reference_offset(torch.full((2,), 0.5 / HOLDING_PHASES))[1, ankle]
    torch.testing.assert_close(half, 0.5 * (bend[0] + bend[1]))
    env.reset()
    q, _ = env.reference.pose_for_conditions(env.phase, conditions, layout.skeleton_names)
    torch.testing.assert_close(env.sim.torch("joint_q")[:, 7:], (q + env.reference_offset(env.phase))[:, 7:],
                               atol=1e-5, rtol=0.0)
    with pytest.raises(ValueError, match="reference_holding_ratio must be >= 0"):
        _env(spec, reference, n=1, reference_holding_ratio=-0.5)
