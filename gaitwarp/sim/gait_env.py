"""The batched walking environment of the predictive gait simulator (Generative GaitNet), as a VecEnv.

Per control step (30 Hz): the policy's action sets residual PD targets (x 0.04 rad) on top of the
reference cycle at each agent's phase, plus a phase-speed term (x 0.001 per control step); then 16
physics substeps at 480 Hz run the muscle network (PD desired torque -> activations), the muscles, the
virtual assistance on the pelvis where training asks for it (:mod:`gaitwarp.kernels.assistance`) and the
solver (one CUDA graph on the GPU). Observations, rewards and terminations are torch tensors on the
simulation's device. Episodes end on a fall (pelvis or head too low, a diverged agent) or after
``horizon`` control steps (a time-out). Ended agents restart on the reference cycle at a random phase
without any host synchronisation; every ``recondition_interval`` control steps the agents that ended
since the last round also get new anatomies from the sampler (one host synchronisation per round).
"""

from __future__ import annotations

import dataclasses
import math

import newton
import numpy as np
import torch
import warp as wp
from tqdm import tqdm

from ..gait.angles import landing_normative_reference, normative_reference, sagittal_coordinates
from ..kernels import assistance
from ..learn.checkpoint import load_checkpoint
from ..learn.muscle_net import NETWORK_INPUT_SCALE, MuscleCoordinationNetwork
from ..learn.policy_io import load_muscle_network, load_policy
from ..learn.ppo import ActorCritic, SignedPermutation, VecEnv
from ..learn.samplers import ConditionSampler
from .builder import build_model
from .conditions import FIELDS, Conditions
from .balance import GAIN_NAMES, TUNED_GAINS, BalanceFeedback
from .muscle_control import MuscleNetworkController
from .passive_load import holding_offsets
from .reference_motion import ReferenceMotion, leg_scale, mirror_body_map, mirror_dof_map, mirror_index
from .rotations import torch_heading, torch_quat_rotate, torch_quat_to_matrix, torch_to_heading_frame
from .simulator import Simulator, SimulatorConfig
from .spec import MusculoskeletonSpec

FOOT_BODIES = ("TalusR", "TalusL")
HEAD_BODY = "Head"
REFERENCE_SAGITTAL = ("bvh", "normative", "normative_landing")
"""Values of :attr:`GaitEnvConfig.reference_sagittal`."""
STANCE_ANKLE_OFFSETS = ("raw", "reference")
"""Values of :attr:`GaitEnvConfig.stance_ankle_offset`."""
VELOCITY_DAMPING_JOINTS = ("all", "knees")
"""Values of :attr:`GaitEnvConfig.reference_velocity_damping_joints`."""
HOLDING_OFFSETS = tuple(0.1 * k for k in range(-8, 9))
"""Candidate offsets [rad] of :attr:`GaitEnvConfig.reference_holding_ratio`: -0.8 to 0.8 in 0.1 steps."""
HOLDING_PHASES = 10
"""Phases of the cycle at which :attr:`GaitEnvConfig.reference_holding_ratio` finds its offsets."""
STANCE_ANKLE_GAINS = [i for i, name in enumerate(GAIN_NAMES) if name.startswith("stance_ankle")]
"""Columns of the balance gains that :attr:`GaitEnvConfig.stance_ankle_feedback` scales."""


@dataclasses.dataclass
class GaitEnvConfig:
    """Options of :class:`GaitEnv`; every field has a documented default."""

    substeps: int = 16
    """Physics substeps per control step (480 Hz / 30 Hz)."""
    horizon: int = 300
    """Control steps per episode before a time-out (10 s)."""
    residual_scale: float = 0.04
    """Policy action -> residual PD target [rad]."""
    action_clip: float = 10.0
    """Actions are clipped to +-this before scaling (residuals up to +-0.4 rad at the defaults)."""
    pd_stiffness_scale: float = 1.0
    """Multiplier of the skeleton file's PD stiffness kp in tau_des (damping follows, sqrt(2 kp))."""
    balance_feedback: float = 0.0
    """Multiplier of :data:`gaitwarp.sim.balance.TUNED_GAINS` in the balance feedback added to the PD targets
    (0: none, as Generative GaitNet; 1: the tuned feedback, :mod:`gaitwarp.sim.balance`)."""
    stance_ankle_feedback: float = 1.0
    """Multiplier of the feedback's two stance-ankle gains (the ankle strategy), on top of ``balance_feedback``
    (0: the hips' feedback only). The term reads the centre of mass's raw forward offset from the stance
    ankle, which the reference gait itself has (behind it after heel strike, ahead of it in late stance), so
    on run h's healthy walk it moves the ankle target by +33 deg just after heel strike and by -32
    deg at 40-50 % of the cycle (``scripts/diagnose_policy.py``; reports/policy_training.md, Session 26)."""
    reference_velocity_damping: float = 0.0
    """Share in [0, 1] of the reference's joint velocity that the PD damping follows: tau_des = kp (q_target - q)
    - kd (qd - share x qd_reference), given as a lead of the targets by share x (kd / kp) x qd_reference
    (:meth:`GaitEnv.pd_target_parts`). 0: damping toward rest, as Generative GaitNet, which makes a joint
    lag a moving target by (kd / kp) x its velocity, sqrt(2 / kp) = 0.08 s (7 % of the cycle) at the knee's
    kp of 300 N m/rad (reports/policy_training.md, Session 42)."""
    reference_velocity_damping_joints: str = "all"
    """Which joints ``reference_velocity_damping`` applies to: ``"all"`` rotational DoFs, or the two
    ``"knees"`` only. Run h's hip and ankle follow the normative band from initial contact while its
    knee flexes and extends about 4 % of the cycle late; leading every joint also brings the feet down
    earlier, which moves the contacts the band is read from (Session 42)."""
    stance_ankle_offset: str = "raw"
    """What the stance-ankle feedback reads: ``"raw"``, the centre of mass's forward offset from the stance
    ankle (SIMBICON's quantity), or ``"reference"``, that offset less the reference pose's at the agent's phase,
    so the term answers deviations from the cycle and is near 0 on a gait that follows it."""
    muscle_refinement_steps: int = 0
    """Steps of :class:`~gaitwarp.sim.muscle_control.ActivationRefinement` after the muscle network every substep
    (0: the network's activations, as Generative GaitNet). On run h's healthy walk the network misses
    the sagittal leg torques the PD asks by 13 to 25 N m RMS, 30 steps by 4 to 11 (``scripts/muscle_network_gap.py``,
    Session 43)."""
    muscle_refinement_leg_weight: float = 1.0
    """Weight (> 0) of the six sagittal hip, knee and ankle DoFs in the refinement's torque error, the other DoFs'
    being 1 (:class:`~gaitwarp.sim.muscle_control.ActivationRefinement`'s ``dof_weight``; 1: all DoFs alike). The
    unweighted error trades the legs' sagittal DoFs against the others: on hRH3K2's healthy walk 30 steps leave the
    right ankle 9.2 N m RMS from the reachable ask, 4.6 with a weight of 3, the error over all DoFs going from 10.1 to
    10.9 (reports/muscle_network_gap_hRH3K2_leg_weight.json, Session 54). Needs ``muscle_refinement_steps`` > 0."""
    muscle_network_mirror_average: bool = False
    """Average the muscle network with its mirror image every substep (before any refinement), so that mirror
    states get mirror activations (:class:`~gaitwarp.sim.muscle_control.MuscleNetworkController`); False: the
    network as it is, as Generative GaitNet. On run h's healthy walk it takes the network's torque
    error over all DoFs from 16.1 to 14.5 N m RMS (``scripts/muscle_network_gap.py``, Session 45). With live muscles
    the regression still fits the network alone, on the rows of the states visited."""
    phase_speed_scale: float = 0.001
    """Policy action -> extra phase per control step [cycles]."""
    pelvis_fall_ratio: float = 0.6
    """A fall: pelvis lower than this x its standing height."""
    head_fall_ratio: float = 0.7
    """A fall: head lower than this x its standing height."""
    recondition_interval: int = 32
    """Control steps between rounds that give ended agents new anatomies."""
    curriculum_per_agent: bool = True
    """Draw each new anatomy at its own curriculum level, uniform in [0, ``curriculum_level``], so that
    every batch drawn includes bodies near healthy (:meth:`ConditionSampler.sample`'s ``level_per_agent``); False:
    every agent at ``curriculum_level`` (policies trained before Session 22)."""
    curriculum_top_share: float = 0.0
    """With ``curriculum_per_agent``, the share of new anatomies drawn at ``curriculum_level`` itself rather than
    uniform below it (:meth:`ConditionSampler.sample`'s ``top_share``), in [0, 1]: the uniform levels put few
    bodies near the curriculum's, which at level 1 are the full range's."""
    reference_sagittal: str = "bvh"
    """The reference cycle's sagittal hip, knee and ankle angles: ``"bvh"``, the walk's (Generative GaitNet), or
    ``"normative"``, the middle of the normative band (:func:`gaitwarp.gait.angles.normative_reference`; the
    rest of the pose is the walk's), or ``"normative_landing"``, those angles moved inside the band so that each
    foot lands at its heel strike (:func:`gaitwarp.gait.angles.landing_normative_reference`: the middle's swing
    foot reaches the ground 11 % of the cycle early)."""
    reference_holding_ratio: float = 0.0
    """Bend each body's reference cycle into poses its muscles can hold: offsets of the sagittal ankle, knee and
    hip angles (ankles first) at :data:`HOLDING_PHASES` phases, each the smallest of :data:`HOLDING_OFFSETS` at
    which the passive muscle torque at that DoF is within this share of the active torque at full activation
    that opposes it (:func:`gaitwarp.sim.passive_load.holding_offsets`), found for every new anatomy and
    interpolated over the phase (:meth:`GaitEnv.reference_offset`; the reference velocities stay unbent). 0:
    the reference as it is, which a body with contracture near the full range cannot hold still anywhere on
    the cycle (``eval_policy.py``'s ``reference_passive_load``)."""
    velocity_window: float = 1.0
    """Time constant [s] of the running average of forward velocity that the velocity reward reads."""
    heading_observation: bool = True
    """Observe (sin, cos) of the pelvis heading (yaw about +y from +z, the direction the velocity reward asks
    for). The rest of the observation is in the heading frame, so without it a body that turns cannot tell,
    and walks its strides but not the speed along +z (Session 37 of reports/policy_training.md). False:
    policies trained before Session 37."""
    head_acceleration_weight: float = 0.02
    """r_head = exp(-w |head linear acceleration [m/s^2]|^2 ...)."""
    head_orientation_weight: float = 5.0
    """... * exp(-w (head tilt [rad])^2)."""
    velocity_weight: float = 10.0
    """r_velocity = exp(-w (average forward velocity - target [m/s])^2)."""
    step_weight: float = 40.0
    """r_step = exp(-w |foot position - reference foot position|^2 [m^2]), pelvis-relative, both feet."""
    metabolic_weight: float = 8.0
    """r_metabolic = exp(-w mean(|activation|)^2) (Generative GaitNet)."""
    pose_weight: float = 0.0
    """r_pose = exp(-w sum(k (sagittal hip, knee and ankle coordinate - reference [rad])^2)), both legs, k the
    joint's share (1 at the hips, :attr:`pose_knee_weight`, :attr:`pose_ankle_weight`) (0: the term is 1,
    Generative GaitNet has none). What asks the policy for the reference's joint angles: the other
    terms read the feet, the head, the speed and the muscles only."""
    pose_knee_weight: float = 1.0
    """The knees' share of r_pose: their squared errors count this many times the hips' (1: alike). At 1 the
    healthy knee's swing lagged the band by 3 to 4 % of the cycle, the six-coordinate sum hardly moving the
    product of the terms; at 4 it lies in the band for 94 % of the cycle (reports/policy_training.md, Session 55)."""
    pose_ankle_weight: float = 1.0
    """The ankles' share of r_pose, as :attr:`pose_knee_weight` the knees'."""
    alive_reward: float = 0.0
    """Reward per control step that ends upright, added to the product of the terms (0: Generative GaitNet's
    product alone). The product is near 0 once the feet leave the reference's places, and so is then the
    price of a fall; a constant keeps the fall expensive (the ``healthy_reward`` of Gym's locomotion tasks)."""
    assistance_height_stiffness: float = 100.0
    """Virtual assistance (:mod:`gaitwarp.kernels.assistance`) at level 1: pelvis height support [1/s^2 per kg]
    toward the reference pelvis height (10 cm low: the body's weight) ..."""
    assistance_height_damping: float = 20.0
    """... with damping of the pelvis's vertical velocity [1/s per kg];"""
    assistance_tilt_stiffness: float = 4.0
    """pelvis up axis toward the reference's (in the agent's heading) [N m/(rad kg)] ..."""
    assistance_tilt_damping: float = 0.4
    """... with damping of the pelvis's pitch and roll rates [N m s/(rad kg)];"""
    assistance_velocity_gain: float = 2.0
    """whole-body horizontal COM velocity toward the requested forward speed [1/s per kg]."""
    unassisted_every: int = 8
    """Every this-many-th agent walks without assistance whatever the level: the training's measure of the
    policy on its own (``episode/unassisted_falls_per_agent_s``)."""


class GaitEnv(VecEnv):
    """N agents learning to walk at their requested stride and cadence (rsl_rl-style VecEnv).

    Args:
        spec: The reference model.
        num_envs: Number of agents.
        reference: The reference cycle (:meth:`ReferenceMotion.from_bvh`); with ``config.reference_sagittal``
            ``"normative"`` the env tracks :func:`gaitwarp.gait.angles.normative_reference` of it (``reference``
            attribute), with ``"normative_landing"`` :func:`gaitwarp.gait.angles.landing_normative_reference`.
        network: The muscle-coordination network the substeps run (trained elsewhere).
        sampler: Draws the anatomies and gait conditions of (re)started agents.
        device: Warp device.
        config: Options.
        sim_config: Simulator options.
        seed: Seed of the environment's own random numbers (phases, conditions).
        conditions: The agents' first conditions; drawn from ``sampler`` at ``curriculum_level`` (per agent
            up to it, ``config.curriculum_per_agent``) if None.
        curriculum_level: Anatomy curriculum in [0, 1] of the conditions the sampler draws (0 healthy; per
            agent, the highest level drawn).
        assistance_level: Level in [0, 1] of the virtual assistance on the pelvis (0 none; the trainer lowers it).
    """

    def __init__(self, spec: MusculoskeletonSpec, num_envs: int, reference: ReferenceMotion,
                 network: MuscleCoordinationNetwork, sampler: ConditionSampler, *, device: str | None = None,
                 config: GaitEnvConfig | None = None, sim_config: SimulatorConfig | None = None, seed: int = 0,
                 conditions: Conditions | None = None, curriculum_level: float = 1.0,
                 assistance_level: float = 0.0):
        self.config = config or GaitEnvConfig()
        if self.config.reference_sagittal not in REFERENCE_SAGITTAL:
            raise ValueError(f"GaitEnvConfig.reference_sagittal: {self.config.reference_sagittal!r} is not one of "
                             f"{REFERENCE_SAGITTAL}")
        if self.config.stance_ankle_offset not in STANCE_ANKLE_OFFSETS:
            raise ValueError(f"GaitEnvConfig.stance_ankle_offset: {self.config.stance_ankle_offset!r} is not one of "
                             f"{STANCE_ANKLE_OFFSETS}")
        if not 0.0 <= self.config.curriculum_top_share <= 1.0:
            raise ValueError(f"GaitEnvConfig.curriculum_top_share must be in [0, 1], got "
                             f"{self.config.curriculum_top_share}")
        if self.config.reference_velocity_damping_joints not in VELOCITY_DAMPING_JOINTS:
            raise ValueError(f"GaitEnvConfig.reference_velocity_damping_joints: "
                             f"{self.config.reference_velocity_damping_joints!r} is not one of "
                             f"{VELOCITY_DAMPING_JOINTS}")
        if not (math.isfinite(self.config.muscle_refinement_leg_weight) and self.config.muscle_refinement_leg_weight > 0):
            raise ValueError(f"GaitEnvConfig.muscle_refinement_leg_weight must be finite and > 0 (1: all DoFs alike), "
                             f"got {self.config.muscle_refinement_leg_weight}")
        if self.config.muscle_refinement_leg_weight != 1.0 and self.config.muscle_refinement_steps == 0:
            raise ValueError(f"GaitEnvConfig.muscle_refinement_leg_weight={self.config.muscle_refinement_leg_weight} "
                             f"needs muscle_refinement_steps > 0 (it weighs the refinement's error); got 0")
        for joint, weight in (("knee", self.config.pose_knee_weight), ("ankle", self.config.pose_ankle_weight)):
            if not (math.isfinite(weight) and weight >= 0):
                raise ValueError(f"GaitEnvConfig.pose_{joint}_weight must be finite and >= 0 (1: the {joint}s count "
                                 f"as the hips), got {weight}")
        if self.config.muscle_refinement_steps < 0:
            raise ValueError(f"GaitEnvConfig.muscle_refinement_steps must be >= 0 (0: none), got "
                             f"{self.config.muscle_refinement_steps}")
        if not 0.0 <= self.config.reference_velocity_damping <= 1.0:
            raise ValueError(f"GaitEnvConfig.reference_velocity_damping must be in [0, 1], got "
                             f"{self.config.reference_velocity_damping}")
        if self.config.reference_velocity_damping_joints != "all" and self.config.reference_velocity_damping == 0.0:
            # A joint set with no share leads nothing: a run asked for a knee lead would silently train without one.
            raise ValueError(f"GaitEnvConfig.reference_velocity_damping_joints="
                             f"{self.config.reference_velocity_damping_joints!r} needs reference_velocity_damping in "
                             f"(0, 1]; got 0 (no lead)")
        if self.config.reference_holding_ratio < 0.0:
            raise ValueError(f"GaitEnvConfig.reference_holding_ratio must be >= 0 (0: the reference unbent), got "
                             f"{self.config.reference_holding_ratio}")
        sagittal = {"normative": normative_reference, "normative_landing": landing_normative_reference}
        if self.config.reference_sagittal in sagittal:
            # Made once per given reference: evaluations build several environments on one.
            make = sagittal[self.config.reference_sagittal]
            reference = reference.derived(self.config.reference_sagittal, lambda: make(spec, reference))
        self.spec, self.reference, self.sampler = spec, reference, sampler
        self.generator_device = wp.device_to_torch(wp.get_device(device))
        self.generator = torch.Generator(device=self.generator_device).manual_seed(seed)
        self.curriculum_level = curriculum_level
        """Anatomy curriculum in [0, 1] for newly sampled conditions, per agent the highest level drawn (the
        trainer raises it)."""
        if conditions is None:
            conditions = self._draw_conditions(num_envs)
        self.msm = build_model(spec, num_envs, device=device, conditions=conditions)
        self.sim = Simulator(self.msm, sim_config)
        self._sim_config = sim_config
        self._pose_holder = None
        self.device = self.generator_device
        if self.sim.device.is_cuda:
            # All torch work of the environment on Warp's stream: ordered with the kernels, capturable.
            torch.cuda.set_stream(wp.stream_to_torch(wp.get_stream(self.sim.device)))
        self.network = network
        self.controller = MuscleNetworkController(self.sim, network, kp_scale=self.config.pd_stiffness_scale,
                                                  refinement_steps=self.config.muscle_refinement_steps,
                                                  refinement_dof_weight=refinement_dof_weight(
                                                      spec, self.config.muscle_refinement_leg_weight),
                                                  mirror_average=self.config.muscle_network_mirror_average)
        kp, kd = wp.to_torch(self.controller.dof_kp)[6:], wp.to_torch(self.controller.dof_kd)[6:]
        led = kp > 0
        if self.config.reference_velocity_damping_joints == "knees":
            led = torch.zeros_like(led)
            led[[sagittal_coordinates(spec, side)["knee"] - 7 for side in ("R", "L")]] = True
        self._velocity_lead = torch.where(led, kd / kp.clamp(min=1e-9), torch.zeros_like(kp))
        """kd / kp of each led rotational DoF [s], 0 elsewhere, [D - 6]: the target lead per unit of reference
        velocity."""
        self.num_envs = num_envs
        self.num_actions = self.msm.dof_count - 6 + 1
        self.control_dt = self.config.substeps * self.sim.config.dt
        self._head = spec.body_index(HEAD_BODY)
        self._feet = torch.tensor([spec.body_index(n) for n in FOOT_BODIES], device=self.device)
        legs = [sagittal_coordinates(spec, side) for side in ("R", "L")]
        self._sagittal = torch.tensor([c for leg in legs for c in leg.values()], device=self.device)
        pose_joint_weight = {"hip": 1.0, "knee": self.config.pose_knee_weight, "ankle": self.config.pose_ankle_weight}
        self._pose_coordinate_weight = torch.tensor([pose_joint_weight[joint] for leg in legs for joint in leg],
                                                    device=self.device)
        # Constant vectors made once: a torch.tensor(list) per step would be a host-to-device copy per step.
        self._up = torch.tensor([0.0, 1.0, 0.0], device=self.device).expand(num_envs, 3)
        self._horizontal = torch.tensor([1.0, 0.0, 1.0], device=self.device)
        lo = {f: torch.as_tensor(self.msm.condition_layout.lower[f], dtype=torch.float32, device=self.device)
              for f in self.msm.condition_layout.lower}
        hi = {f: torch.as_tensor(self.msm.condition_layout.upper[f], dtype=torch.float32, device=self.device)
              for f in self.msm.condition_layout.upper}
        self._condition_lo, self._condition_hi = lo, hi
        # Integer column indices: indexing with a bool mask would synchronise with the host every step.
        self._muscle_columns = {
            f: torch.as_tensor(np.flatnonzero(mask), dtype=torch.long, device=self.device)
            for f, mask in (("muscle_length", self.msm.condition_layout.muscle_length_conditioned),
                            ("muscle_force", self.msm.condition_layout.muscle_force_conditioned))
        }
        self.phase = torch.zeros(num_envs, device=self.device)
        """Gait phase of each agent in cycles, [A] (the fractional part is the position in the cycle)."""
        self.episode_step = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        self.episode_return = torch.zeros(num_envs, device=self.device)
        self.average_velocity = torch.zeros(num_envs, device=self.device)
        self._head_velocity = torch.zeros((num_envs, 3), device=self.device)
        self._ended_since_round = torch.zeros(num_envs, dtype=torch.bool, device=self.device)
        self._control_steps = 0
        self._reference_state = self.msm.model.state()
        self.balance = BalanceFeedback(spec, reference, self.device)
        gains = torch.tensor(TUNED_GAINS, device=self.device)
        gains[STANCE_ANKLE_GAINS] *= self.config.stance_ankle_feedback
        self.balance_gains = self.config.balance_feedback * gains.repeat(num_envs, 1)
        """Balance-feedback gains of each agent, [A, 10] (:data:`gaitwarp.sim.balance.GAIN_NAMES`)."""
        self.body_mass = wp.to_torch(self.msm.model.body_mass).view(num_envs, self.msm.body_count)
        """Each agent's body masses [kg], [A, bodies] (a view of its model's)."""
        if self.config.unassisted_every < 1:
            raise ValueError(f"GaitEnvConfig.unassisted_every must be >= 1 (1: no agent assisted), "
                             f"got {self.config.unassisted_every}")
        self.assisted = torch.arange(num_envs, device=self.device) % self.config.unassisted_every != 0
        """Agents the virtual assistance acts on at a level above 0, [A] bool (agent 0 never is)."""
        # Counts as device tensors: a Python number from a tensor would synchronise with the host.
        self._unassisted_count = (~self.assisted).sum().float()
        self._assisted_count = self.assisted.sum().float().clamp(min=1.0)
        self._assistance = {name: wp.zeros(num_envs, dtype=dtype, device=self.sim.device) for name, dtype in
                            (("up", wp.vec3), ("height", float), ("velocity", wp.vec3), ("level", float))}
        self.assistance_level = assistance_level
        self._graph = None
        self._cycle_spread = None
        self._holding_offset = None
        """Offsets [rad] of each agent's reference coordinates at :data:`HOLDING_PHASES` phases, [phases, A,
        coords] (``reference_holding_ratio``; None without)."""
        if self.config.reference_holding_ratio > 0.0:
            self._holding_groups = [[sagittal_coordinates(spec, side)[joint] for side in ("R", "L")]
                                    for joint in ("ankle", "knee", "hip")]
            self._holding_candidates = torch.tensor(HOLDING_OFFSETS, device=self.device)
            self._agent_index = torch.arange(num_envs, device=self.device)
            self._holding_offset = self._holding_offsets()
        self.muscle_tuple_sink = None
        """If set, called after every control step with the muscle network's last input rows [A, N + D - 6]
        (the tuples the network is regressed on)."""
        self.num_obs = self._observation().shape[1]

    # --- conditions --------------------------------------------------------------------------------------
    def _gait_scales(self):
        c = self.msm.conditions
        names = self.msm.condition_layout.skeleton_names
        return c.gait[:, 0], c.gait[:, 1], c.skeleton[:, names.index("global")], leg_scale(c.skeleton, names)

    def length_scale(self) -> torch.Tensor:
        """Each agent's leg length over the model's, [A]: its global bone-length scale x its leg scale."""
        _, _, global_scale, leg_scale = self._gait_scales()
        return global_scale * leg_scale

    def target_speed(self) -> torch.Tensor:
        """Forward speed each agent is asked for [m/s], [A]: reference speed x stride x cadence x
        :meth:`length_scale`."""
        # Read the scales once: the control step asks for the speed several times.
        stride, cadence, global_scale, leg_scale = self._gait_scales()
        return self.reference.speed(stride, cadence, global_scale * leg_scale)

    @property
    def pose_holder(self) -> Simulator:
        """A second state of the env's own model (its bodies), to hold poses in without touching the agents'
        own (``reference_holding_ratio``'s offsets, ``eval_policy.py``'s bounds); made on first use."""
        if self._pose_holder is None:
            self._pose_holder = Simulator(self.msm, self._sim_config)
        return self._pose_holder

    def _normalized_conditions(self) -> torch.Tensor:
        c = self.msm.conditions
        parts = []
        for f in ("gait", "skeleton", "torsion", "muscle_length", "muscle_force"):
            value, lo, hi = getattr(c, f), self._condition_lo[f], self._condition_hi[f]
            if f in self._muscle_columns:
                cols = self._muscle_columns[f]
                value, lo, hi = value[:, cols], lo[cols], hi[cols]
            parts.append(2.0 * (value - lo) / (hi - lo) - 1.0)
        return torch.cat(parts, dim=1)

    # --- observation ---------------------------------------------------------------------------------------
    @property
    def heading_columns(self) -> slice | None:
        """The observation's (sin, cos) of the pelvis heading, after the bodies' 15 entries each (position,
        6-D rotation, linear and angular velocity) and the phase's two; None without
        ``config.heading_observation``."""
        if not self.config.heading_observation:
            return None
        start = 15 * self.msm.body_count + 2
        return slice(start, start + 2)

    def _observation(self) -> torch.Tensor:
        body_q, body_qd = self.sim.torch("body_q"), self.sim.torch("body_qd")
        cos, sin = torch_heading(body_q[:, 0, 3:7])
        root = body_q[:, :1, :3] * self._horizontal
        position = torch_to_heading_frame(body_q[:, :, :3] - root, cos, sin)
        rot = torch_quat_to_matrix(body_q[:, :, 3:7])  # [A, B, 3, 3]
        rot = torch_to_heading_frame(rot.transpose(-1, -2), cos, sin).transpose(-1, -2)
        six_d = rot[..., :2].reshape(self.num_envs, -1)
        velocity = torch_to_heading_frame(body_qd[:, :, :3], cos, sin)
        angular = torch_to_heading_frame(body_qd[:, :, 3:], cos, sin)
        phase = 2.0 * math.pi * self.phase
        heading = [torch.stack([sin, cos], dim=1)] if self.config.heading_observation else []
        return torch.cat([
            position.reshape(self.num_envs, -1), six_d, velocity.reshape(self.num_envs, -1),
            0.1 * angular.reshape(self.num_envs, -1), torch.sin(phase)[:, None], torch.cos(phase)[:, None],
            *heading, self.sim.torch("jtp")[:, 6:] / NETWORK_INPUT_SCALE, self._normalized_conditions(),
        ], dim=1)

    def mirror_maps(self) -> tuple[SignedPermutation, SignedPermutation]:
        """The observation and action of the mirror image (x -> -x in the heading frame, left <-> right).

        Each observation block maps body by body onto the mirror body (:func:`mirror_body_map`): positions
        and linear velocities flip x, rotations R -> S R S up to the signs of the body's axes (S = diag(-1,
        1, 1)), angular velocities (axial vectors) flip y and z; the phase moves half a cycle (the reference
        is left/right symmetric, so its mirror image half a cycle on is itself); the heading's sine flips; the
        passive generalized forces and the residual actions map as the joint coordinates
        (:func:`mirror_joint_q`); conditions swap their left and right columns; the phase-speed action stays.
        ``tests/test_gait_env.py`` checks the observation map against the simulated mirror image of a state.
        Raises ``ValueError`` if the reference cycle, a condition's bounds or the conditioned muscles are not
        left/right symmetric (then no such map exists).
        """
        spec, B = self.spec, self.msm.body_count
        body = torch.as_tensor(mirror_body_map(spec), dtype=torch.long)
        s = torch.tensor([-1.0, 1.0, 1.0])

        def per_body(sign):  # a [B, k] block: body b reads its mirror body's entries, times sign [k]
            k = sign.shape[0]
            return (body[:, None] * k + torch.arange(k)).flatten(), sign.repeat(B)

        # Joint coordinates without the root's 7 (= DoFs without the root's 6): a signed permutation.
        source, sign = mirror_dof_map(spec)
        coordinate = SignedPermutation(torch.as_tensor(source), torch.as_tensor(sign, dtype=torch.float32))
        # Body frames: the mirror image of body m's rotation R is S R S C_b, where C_b = S R_m0^T S R_b0 (zero
        # pose) turns the mirror body's reflected frame into this body's (diag(1, -1, -1) for the sided bodies,
        # whose frames are turned half a revolution about x in the file). The 6-D block holds R's first two columns.
        zero_pose = torch_quat_to_matrix(torch.as_tensor(spec.body_xform[:, 3:7], dtype=torch.float32))
        S = torch.diag(s)
        frame = S @ zero_pose[body].transpose(-1, -2) @ S @ zero_pose
        frame_sign = torch.diagonal(frame, dim1=-2, dim2=-1).sign()
        if (frame - torch.diag_embed(frame_sign)).abs().max() > 1e-3:
            raise NotImplementedError("mirror_maps needs body frames that mirror onto each other up to axis signs")
        rotation_sign = (s[None, :, None] * s[None, None, :2] * frame_sign[:, None, :2]).flatten()
        rotation = per_body(torch.ones(6))[0], rotation_sign
        blocks = [per_body(s), rotation, per_body(s), per_body(-s), (torch.tensor([0, 1]), torch.tensor([-1.0, -1.0]))]
        if self.config.heading_observation:  # the mirror image turns the other way: sin(yaw) flips
            blocks.append((torch.tensor([0, 1]), torch.tensor([-1.0, 1.0])))
        blocks.append((coordinate.index, coordinate.sign))
        for f in FIELDS:
            names = self.msm.condition_layout.column_names[f]
            image = mirror_index(names).tolist()
            lo, hi = self._condition_lo[f].cpu(), self._condition_hi[f].cpu()
            # The observed columns (the conditioned muscles of the muscle fields), each read from its image's.
            kept = self._muscle_columns[f].tolist() if f in self._muscle_columns else list(range(len(names)))
            position = {c: i for i, c in enumerate(kept)}
            unpaired = [names[c] for c in kept if image[c] not in position]
            if unpaired or not (torch.equal(lo[image], lo) and torch.equal(hi[image], hi)):
                raise ValueError(f"condition field {f!r} is not left/right symmetric (observed columns without "
                                 f"their counterpart: {unpaired[:5]}, or other bounds for the two sides)")
            blocks.append((torch.tensor([position[image[c]] for c in kept]), torch.ones(len(kept))))
        index, sign, start = [], [], 0
        for block_index, block_sign in blocks:
            index.append(block_index + start)
            sign.append(block_sign)
            start += block_index.shape[0]
        if start != self.num_obs:
            raise RuntimeError(f"mirror_maps covers {start} observation entries of {self.num_obs}")
        observation = SignedPermutation(torch.cat(index), torch.cat(sign).float())
        action = SignedPermutation(torch.cat([coordinate.index, torch.tensor([len(source)])]),
                                   torch.cat([coordinate.sign, torch.ones(1)]))
        phase = torch.linspace(0.0, 1.0, 21, device=self.device)[:-1]
        now, later = (self.reference.pose(p)[0][:, 7:].cpu() for p in (phase, phase + 0.5))
        asymmetry = (later - coordinate(now)).abs().max()
        if asymmetry > 1e-3:
            raise ValueError(f"the reference cycle half a cycle on is not its own mirror image (off by up to "
                             f"{float(asymmetry):.3g} rad): build it with ReferenceMotion.from_bvh(symmetric=True)")
        return observation.to(self.device), action.to(self.device)

    # --- reward and termination ------------------------------------------------------------------------------
    def _reference_pose(self, phase: torch.Tensor | None = None):
        """Each agent's reference pose and velocity at ``phase`` [A] (its own phase if None) on its own skeleton,
        stride and cadence, bent by :meth:`reference_offset`: [A, coords], [A, dofs]."""
        phase = self.phase if phase is None else phase
        q, qd = self.reference.pose(phase, *self._gait_scales())
        if self._holding_offset is not None:
            q = q + self.reference_offset(phase)
        return q, qd

    def reference_offset(self, phase: torch.Tensor) -> torch.Tensor:
        """The bend of each agent's reference cycle at ``phase`` [A] (cycles), [A, coords] [rad]: its
        ``reference_holding_ratio`` offsets, linear between their phases (0 without)."""
        if self._holding_offset is None:
            return torch.zeros_like(wp.to_torch(self.msm.model.joint_q).view(self.num_envs, -1))
        count = self._holding_offset.shape[0]
        position = (phase % 1.0) * count
        below = position.floor()
        weight = (position - below)[:, None]
        below = below.long() % count
        agents = self._agent_index
        return ((1.0 - weight) * self._holding_offset[below, agents]
                + weight * self._holding_offset[(below + 1) % count, agents])

    def _holding_offsets(self) -> torch.Tensor:
        """The ``reference_holding_ratio`` offsets of every agent's current anatomy, [phases, A, coords]."""
        return holding_offsets(self.pose_holder, self.reference, self._holding_groups,
                               threshold=self.config.reference_holding_ratio, candidates=self._holding_candidates,
                               phases=HOLDING_PHASES)

    def _reference_body_q(self, reference_q: torch.Tensor) -> torch.Tensor:
        """Body poses [A, B, 7] of the reference joint coordinates [A, 57] on each agent's own skeleton (a view of
        a buffer the next call overwrites)."""
        wp.to_torch(self._reference_state.joint_q).view(self.num_envs, -1).copy_(reference_q)
        newton.eval_fk(self.msm.model, self._reference_state.joint_q, self.msm.model.joint_qd, self._reference_state)
        return wp.to_torch(self._reference_state.body_q).view(self.num_envs, self.msm.body_count, 7)

    def reward_terms(self) -> dict[str, torch.Tensor]:
        """Each reward term in (0, 1], [A]: head stability, average velocity, step placement, metabolic cost,
        sagittal pose."""
        cfg = self.config
        body_q, body_qd = self.sim.torch("body_q"), self.sim.torch("body_qd")
        head_velocity = body_qd[:, self._head, :3]
        acceleration = (head_velocity - self._head_velocity) / self.control_dt
        up = torch_quat_rotate(body_q[:, self._head, 3:7], self._up)
        tilt = torch.acos(torch.clamp(up[:, 1], -1.0, 1.0))
        r_head = torch.exp(-cfg.head_acceleration_weight * acceleration.pow(2).sum(1)
                           - cfg.head_orientation_weight * tilt.pow(2))
        r_velocity = torch.exp(-cfg.velocity_weight * (self.average_velocity - self.target_speed()).pow(2))
        # Feet relative to the pelvis, in the pelvis heading frame, against the reference pose at this phase.
        reference_q, _ = self._reference_pose()
        reference_body_q = self._reference_body_q(reference_q)
        r_step = torch.exp(-cfg.step_weight * (self._feet_relative(body_q) - self._feet_relative(reference_body_q))
                           .pow(2).sum((1, 2)))
        activation = self.sim.torch("activation")
        r_metabolic = torch.exp(-cfg.metabolic_weight * activation.abs().mean(1).pow(2))
        pose_error = self.sim.torch("joint_q")[:, self._sagittal] - reference_q[:, self._sagittal]
        r_pose = torch.exp(-cfg.pose_weight * (self._pose_coordinate_weight * pose_error.pow(2)).sum(1))
        return {"head": r_head, "velocity": r_velocity, "step": r_step, "metabolic": r_metabolic, "pose": r_pose}

    def _feet_relative(self, body_q):
        cos, sin = torch_heading(body_q[:, 0, 3:7])
        feet = body_q[:, self._feet, :3] - body_q[:, :1, :3]
        return torch_to_heading_frame(feet, cos, sin)

    def fallen(self) -> torch.Tensor:
        """Agents that fell or diverged, [A] bool (:func:`fallen_agents`)."""
        return fallen_agents(self.sim, self.config)

    # --- VecEnv ------------------------------------------------------------------------------------------------
    def reset(self) -> torch.Tensor:
        """Restarts every agent at a random phase of its reference cycle; returns the observations."""
        self._restart(torch.ones(self.num_envs, dtype=torch.bool, device=self.device))
        return self._observation()

    def _restart(self, mask: torch.Tensor) -> None:
        new_phase = torch.rand(self.num_envs, generator=self.generator, device=self.device)
        self.phase = torch.where(mask, new_phase, self.phase)
        q, qd = self._reference_pose()
        self.sim.reset(mask, joint_q=q, joint_qd=qd)
        self.sim.eval_jacobians()
        zero = torch.zeros((), device=self.device)
        self.episode_step = torch.where(mask, zero.long(), self.episode_step)
        self.episode_return = torch.where(mask, zero, self.episode_return)
        self.average_velocity = torch.where(mask, self.target_speed(), self.average_velocity)
        self._head_velocity = torch.where(mask[:, None], self.sim.torch("body_qd")[:, self._head, :3], self._head_velocity)

    def _substep_control(self, sim: Simulator) -> None:
        """The muscle network, then the virtual assistance's pelvis wrenches (a no-op at level 0)."""
        self.controller(sim)
        cfg, a = self.config, self._assistance
        wp.launch(assistance.apply_pelvis_assistance, dim=self.num_envs, device=sim.device, inputs=[
            self.msm.body_count, cfg.assistance_height_stiffness, cfg.assistance_height_damping,
            cfg.assistance_tilt_stiffness, cfg.assistance_tilt_damping, cfg.assistance_velocity_gain,
            sim.state.body_q, sim.state.body_qd, self.msm.model.body_mass, a["up"], a["height"], a["velocity"],
            a["level"]], outputs=[sim.state.body_f])

    @property
    def assistance_level(self) -> float:
        """Virtual assistance in [0, 1] on the assisted agents' pelvises (the trainer lowers it)."""
        return self._assistance_level

    @assistance_level.setter
    def assistance_level(self, level: float) -> None:
        # Written once per change (the trainer's, once an iteration), not once a control step.
        self._assistance_level = float(level)
        wp.to_torch(self._assistance["level"]).copy_(self.assisted * self._assistance_level)

    def _set_assistance(self, reference_q: torch.Tensor) -> None:
        """The assistance's targets for this control step from the reference pose [A, coords] at the phase:
        its pelvis height, its pelvis up axis turned into the agent's heading, the requested speed along it."""
        if self.assistance_level == 0.0:
            return
        pelvis = self.sim.torch("body_q")[:, 0, 3:7]
        cos, sin = torch_heading(pelvis)
        reference_pelvis = reference_q[:, 3:7]
        up = torch_to_heading_frame(torch_quat_rotate(reference_pelvis, self._up), *torch_heading(reference_pelvis))
        # Back from the heading frame to the world: the inverse rotation is the one by -yaw.
        wp.to_torch(self._assistance["up"]).copy_(torch_to_heading_frame(up, cos, -sin))
        wp.to_torch(self._assistance["height"]).copy_(reference_q[:, 1])
        forward = torch.stack([sin, torch.zeros_like(sin), cos], dim=1)
        wp.to_torch(self._assistance["velocity"]).copy_(self.target_speed()[:, None] * forward)

    def _substeps(self) -> None:
        for _ in range(self.config.substeps):
            self.sim.step(controller=self._substep_control)

    def _advance(self) -> None:
        if not self.sim.device.is_cuda:
            self._substeps()
            return
        if self._graph is None:
            self._substeps()  # loads every module before the capture
            with wp.ScopedCapture(device=self.sim.device) as capture:
                self._substeps()
            self._graph = capture.graph
        else:
            wp.capture_launch(self._graph)

    def clip_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """``actions`` [A, actions] clipped to +-``action_clip``, as :meth:`step` applies them."""
        return torch.clamp(actions, -self.config.action_clip, self.config.action_clip)

    def pd_target_parts(self, actions: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """What :meth:`step` adds up into the PD targets for ``actions`` [A, actions] (:meth:`clip_actions`'s) in
        the agents' current state: the reference pose at their phase [A, 57], the lead of its last 50 by
        ``reference_velocity_damping`` [A, 50] [rad] (0 without), the policy's residual [A, 50] [rad] and the
        balance feedback [A, 50] [rad] (0 without)."""
        cfg = self.config
        reference_q, reference_qd = self._reference_pose()
        residual = cfg.residual_scale * actions[:, :-1]
        feedback = torch.zeros_like(residual)
        if cfg.balance_feedback:
            # The feedback reads the reference pose at the phase, not the led targets.
            reference_body_q = self._reference_body_q(reference_q) if cfg.stance_ankle_offset == "reference" else None
            feedback = self.balance.offsets(self.sim.torch("body_q"), self.sim.torch("body_qd"), self.body_mass,
                                            self.phase, self.target_speed(), self.balance_gains, reference_body_q)
        lead = cfg.reference_velocity_damping * self._velocity_lead * reference_qd[:, 6:]
        return reference_q, lead, residual, feedback

    def step(self, actions: torch.Tensor):
        """One control step for all agents; returns (obs, rewards [A], dones [A], extras)."""
        cfg = self.config
        actions = self.clip_actions(actions)
        reference_q, lead, residual, feedback = self.pd_target_parts(actions)
        wp.to_torch(self.controller.target_q).copy_(reference_q[:, 7:] + lead + residual + feedback)
        self._set_assistance(reference_q)
        self._head_velocity = self.sim.torch("body_qd")[:, self._head, :3].clone()
        self._advance()
        if self.muscle_tuple_sink is not None:
            self.muscle_tuple_sink(wp.to_torch(self.controller.network_input))
        _, cadence, _, _ = self._gait_scales()
        self.phase = self.phase + self.control_dt / self.reference.cycle_duration(cadence) + cfg.phase_speed_scale * actions[:, -1]
        forward = self.sim.torch("body_qd")[:, 0, 2]
        blend = self.control_dt / cfg.velocity_window
        self.average_velocity = (1.0 - blend) * self.average_velocity + blend * forward
        terms = self.reward_terms()
        fallen = self.fallen()
        # A fall earns nothing: the product of the terms on a falling body would still reward its last pose.
        reward = torch.where(fallen, torch.zeros_like(fallen, dtype=torch.float32),
                             torch.stack(list(terms.values())).prod(0) + cfg.alive_reward)
        self.episode_step += 1
        self.episode_return += reward
        time_out = (self.episode_step >= cfg.horizon) & ~fallen
        done = fallen | time_out
        self._ended_since_round |= done
        self._restart(done)
        self._control_steps += 1
        if self._control_steps % cfg.recondition_interval == 0:
            # Agents re-conditioned now also lose the episode they started after their last end: a truncation.
            reconditioned = self._recondition_ended()
            time_out = time_out | (reconditioned & ~done)
            done = done | reconditioned
        # Falls per agent and second: the survival measure while episodes are shorter than a re-conditioning
        # round (then every agent is also truncated once a round, and the trainer's mean episode length
        # reads half the round whatever the policy does).
        episode = {"falls_per_agent_s": fallen.float().mean() / self.control_dt,
                   "assisted_falls_per_agent_s": (fallen & self.assisted).float().sum() / self._assisted_count
                   / self.control_dt,
                   "unassisted_falls_per_agent_s": (fallen & ~self.assisted).float().sum() / self._unassisted_count
                   / self.control_dt,
                   **{f"reward_{k}": v.mean() for k, v in terms.items()}}
        extras = {"time_outs": time_out, "reward_terms": terms, "episode": episode}
        return self._observation(), reward, done, extras

    def reference_tuples(self, spread: float = 0.3, pose_floor: float = 0.01, velocity_floor: float = 0.1,
                         target_noise: float = 0.02) -> torch.Tensor:
        """Muscle-network input rows [A, N + D - 6] near each agent's reference cycle, without simulating.

        Each agent is put at a random phase of its reference cycle, with Gaussian noise on each rotational
        coordinate and velocity of ``spread`` x that coordinate's standard deviation over the cycle plus
        ``pose_floor`` [rad] / ``velocity_floor`` [rad/s]; its PD target is the unperturbed reference pose
        plus ``target_noise`` [rad] (a policy residual): the states a rollout visits while tracking the
        cycle. Noise in proportion to the cycle keeps joints the walk hardly moves (spine, neck) near their
        pose: 0.1 rad there stretches the short spinal muscles into kN of passive force no muscle can
        answer, and such rows would dominate the regression. Regressing the network on these rows before
        the first rollout (``scripts/train_policy.py --muscle-warmup``) starts the rollouts with muscles
        that roughly realise the PD torques, instead of an untrained network that drops every agent. The
        agents are left in those poses: call :meth:`reset` before stepping.
        """
        A = self.num_envs
        if self._cycle_spread is None:
            q, qd = self.reference.pose(torch.linspace(0.0, 1.0, 101, device=self.device)[:-1])
            self._cycle_spread = q[:, 7:].std(0), qd[:, 6:].std(0)
        q_spread, qd_spread = self._cycle_spread
        phase = torch.rand(A, generator=self.generator, device=self.device)
        q, qd = self._reference_pose(phase)
        cadence = self._gait_scales()[1]

        def noise(scale):
            return scale * torch.randn((A, scale.shape[-1]), generator=self.generator, device=self.device)

        target = q[:, 7:] + noise(torch.full_like(q_spread, target_noise))
        q = torch.cat([q[:, :7], q[:, 7:] + noise(spread * q_spread + pose_floor)], dim=1)
        qd = torch.cat([qd[:, :6], qd[:, 6:] + noise(spread * cadence[:, None] * qd_spread + velocity_floor)], dim=1)
        self.sim.reset(joint_q=q, joint_qd=qd)
        self.sim.eval_jacobians()
        wp.to_torch(self.controller.target_q).copy_(target)
        self.controller.eval_network_input(self.sim)
        return wp.to_torch(self.controller.network_input).clone()

    def _draw_conditions(self, count: int) -> Conditions:
        """``count`` new conditions from the sampler at the curriculum level (per agent up to it, or all at it)."""
        return self.sampler.sample(count, self.generator, level=self.curriculum_level,
                                   level_per_agent=self.config.curriculum_per_agent,
                                   top_share=self.config.curriculum_top_share)

    def _recondition_ended(self) -> torch.Tensor:
        """Gives the agents that ended since the last round new conditions and restarts them; returns their
        mask [A] (one host synchronisation: the number of agents to re-condition)."""
        mask = self._ended_since_round.clone()
        self._ended_since_round.zero_()
        ids = torch.nonzero(mask).flatten()
        if ids.numel() == 0:
            return mask
        conditions = self._draw_conditions(ids.numel())
        self.sim.set_conditions(conditions.to(self.device), ids)
        if self.config.reference_holding_ratio > 0.0:
            self._holding_offset = torch.where(mask[None, :, None], self._holding_offsets(), self._holding_offset)
        self._restart(mask)
        return mask


def heel_bodies(spec: MusculoskeletonSpec) -> dict[str, int]:
    """The body index of each foot's heel (:data:`FOOT_BODIES`), keyed "right" and "left", as
    :func:`gaitwarp.gait.strides.measure_strides` takes the heels."""
    return {side: spec.body_index(name) for side, name in zip(("right", "left"), FOOT_BODIES)}


def fallen_agents(sim: Simulator, config: GaitEnvConfig) -> torch.Tensor:
    """Agents of ``sim`` that fell or diverged, [A] bool: the pelvis below ``config.pelvis_fall_ratio`` x its
    standing height, the head below ``config.head_fall_ratio`` x its own, a divergence flag or a non-finite
    pose."""
    msm, spec = sim.msm, sim.msm.spec
    body_q = sim.torch("body_q")
    head = spec.body_index(HEAD_BODY)
    stand = wp.to_torch(msm.model.joint_q).view(msm.agent_count, -1)[:, 1]  # standing pelvis height
    global_scale = msm.conditions.skeleton[:, msm.condition_layout.skeleton_names.index("global")]
    head_stand = stand + (spec.body_xform[head, 1] - spec.body_xform[0, 1]) * global_scale
    low = (body_q[:, 0, 1] < config.pelvis_fall_ratio * stand) | (body_q[:, head, 1] < config.head_fall_ratio * head_stand)
    return low | (sim.torch("diverged") != 0) | ~torch.isfinite(body_q).all(dim=(1, 2))


def env_options_from(options: list[str]) -> dict:
    """:class:`GaitEnvConfig` options from ``KEY=VALUE`` strings (the scripts' ``--env``), each value of its
    field's type; a bad one raises ValueError naming it and what it takes."""
    defaults = GaitEnvConfig()
    names = sorted(f.name for f in dataclasses.fields(GaitEnvConfig))
    values = {}
    for option in options:
        key, _, value = option.partition("=")
        if key not in names or not value:
            raise ValueError(f"--env {option!r}: expected KEY=VALUE with KEY one of {names}")
        kind = type(getattr(defaults, key))
        if kind is bool:  # bool("0") would be True
            if value.lower() not in ("0", "1", "false", "true"):
                raise ValueError(f"--env {option!r}: {key} takes 0, 1, false or true")
            values[key] = value.lower() in ("1", "true")
            continue
        try:
            values[key] = kind(value)
        except ValueError:
            raise ValueError(f"--env {option!r}: {key} takes a {kind.__name__}") from None
    return values


def refinement_dof_weight(spec: MusculoskeletonSpec, leg_weight: float) -> np.ndarray:
    """Per rotational DoF weight of the refinement's torque error, [D - 6]: ``leg_weight`` on the legs' sagittal
    hip, knee and ankle (:attr:`GaitEnvConfig.muscle_refinement_leg_weight`), 1 elsewhere."""
    weight = np.ones(int(spec.joint_dof_count.sum()) - 6)
    for side in ("R", "L"):
        # joint_q index -> rotational DoF: the root's 7 coordinates (position, quaternion) hold its 6 DoFs.
        weight[[c - 7 for c in sagittal_coordinates(spec, side).values()]] = leg_weight
    return weight


def trained_env_options(env_config: dict) -> dict:
    """The :class:`GaitEnvConfig` options a run was trained with, from the ``env_config`` its export or
    checkpoint recorded: options added since read as their defaults, except those whose default changed
    what a run did."""
    # Runs from before the options drew every agent at the curriculum level and did not observe the heading.
    return {"curriculum_per_agent": False, "heading_observation": False, **env_config}


def fresh_policy_env_options(env_config: dict) -> dict:
    """The :class:`GaitEnvConfig` options of a fresh policy trained on a recorded run's (its ``env_config``,
    e.g. ``train_policy.py --init-muscles-only``): that run's (:func:`trained_env_options`), but the observation
    new policies have, as none of the run's policy is kept."""
    options = trained_env_options(env_config)
    del options["heading_observation"]
    return options


def trained_conditions(payload: dict, sampler: ConditionSampler, count: int,
                       generator: torch.Generator) -> Conditions:
    """``count`` conditions drawn as an exported policy's (its loaded payload) training drew them at the
    curriculum level it reached, at one level or per agent; the anatomy as the sampler's mode draws it (the
    export does not record the training's)."""
    config = GaitEnvConfig(**trained_env_options(payload.get("env_config", {})))
    return sampler.sample(count, generator, level=float(payload.get("curriculum_level", 1.0)),
                          level_per_agent=config.curriculum_per_agent, top_share=config.curriculum_top_share)


def policy_environment(policy_path: str, spec: MusculoskeletonSpec, reference: ReferenceMotion, conditions: Conditions,
                       sampler: ConditionSampler, *, device: str | None = None, seed: int = 1, as_trained: bool = False,
                       env_options: dict | None = None) -> tuple[GaitEnv, ActorCritic]:
    """An environment for running an exported policy (``scripts/train_policy.py``'s ``policy.pt``): its muscle
    network in the substeps, the env options it was trained with, the given conditions (kept: no
    re-conditioning rounds), no time-outs; and the policy, checked against it.

    ``as_trained=True`` keeps the training's time-outs and re-conditioning rounds (ended agents get new
    anatomies at the export's curriculum level): the episodes whose statistics the training log shows.
    ``env_options`` (:class:`GaitEnvConfig` fields) replace the trained ones, e.g. ``{"balance_feedback": 1.0}``.
    """
    payload = load_checkpoint(policy_path, map_location="cpu")
    torch_device = wp.device_to_torch(wp.get_device(device))
    config = trained_env_options(payload.get("env_config", {}))
    if not as_trained:
        # The options the policy was trained with, but episodes that neither time out nor change anatomy.
        config = {**config, "horizon": 10 ** 9, "recondition_interval": 10 ** 9}
    config = {**config, **(env_options or {})}
    env = GaitEnv(spec, conditions.agent_count, reference, load_muscle_network(payload, torch_device), sampler,
                  device=device, config=GaitEnvConfig(**config), seed=seed, conditions=conditions,
                  curriculum_level=float(payload.get("curriculum_level", 1.0)),
                  assistance_level=payload.get("assistance_level", 0.0) if as_trained else 0.0)
    return env, load_policy(payload, policy_path, env.num_obs, env.num_actions, torch_device)


def steps_to_first_fall(env: GaitEnv, obs: torch.Tensor, act, steps: int, on_step=None,
                        progress: str | None = None) -> torch.Tensor:
    """Runs ``steps`` control steps from observations ``obs`` with actions ``act(obs)`` and no gradients;
    returns each agent's control steps before its first fall, [A] (``steps`` if it never fell).

    For a :func:`policy_environment` env, where every done is a fall (a fallen agent restarts, which is no
    longer its first episode). After each step ``on_step(upright)`` sees the agents not fallen yet, [A]
    bool, with the env in that step's state; a True return stops the run there. ``progress`` labels a
    progress bar over the control steps (None: no bar).
    """
    upright = torch.ones(env.num_envs, dtype=torch.bool, device=env.device)
    count = torch.zeros(env.num_envs, dtype=torch.long, device=env.device)
    with torch.no_grad(), tqdm(total=steps, desc=progress, unit="step", disable=progress is None) as bar:
        for _ in range(steps):
            obs, _, done, _ = env.step(act(obs))
            upright &= ~done
            count += upright
            bar.update(1)
            if on_step is not None and on_step(upright):
                break
    return count


def ideal_pd_steps_to_first_fall(spec: MusculoskeletonSpec, reference: ReferenceMotion, phase: torch.Tensor, steps: int,
                                 *, device: str | None = None, balance_gains: torch.Tensor | None = None) -> torch.Tensor:
    """The muscles' yardstick: healthy agents started at ``phase`` [A] of the reference cycle whose joints track
    it with Newton's implicit PD actuators (the skeleton file's kp) instead of muscles, plus the balance
    feedback if ``balance_gains`` [A, 10] are given; returns each agent's control steps before its first fall
    (:func:`fallen_agents`), [A] (``steps`` if it never fell)."""
    config, agents = GaitEnvConfig(), phase.shape[0]
    sim = Simulator(build_model(spec, agents, device=device, pd_gain_scale=1.0))
    torch_device = wp.device_to_torch(sim.device)
    q, qd = reference.pose(phase)
    sim.reset(joint_q=q, joint_qd=qd)
    control_dt = config.substeps * sim.config.dt
    if balance_gains is not None:
        feedback = BalanceFeedback(spec, reference, torch_device)
        mass = wp.to_torch(sim.msm.model.body_mass).view(agents, -1)
        speed = torch.full((agents,), reference.speed(), device=torch_device)
    upright = torch.ones(agents, dtype=torch.bool, device=torch_device)
    count = torch.zeros(agents, dtype=torch.long, device=torch_device)
    for _ in range(steps):
        phase = phase + control_dt / reference.cycle_duration()
        target = reference.pose(phase)[0][:, 7:]  # the pose at the step's end
        if balance_gains is not None:
            target = target + feedback.offsets(sim.torch("body_q"), sim.torch("body_qd"), mass, phase, speed, balance_gains)
        sim.torch("joint_target_q")[:, 7:] = target
        for _ in range(config.substeps):
            sim.step(muscles=False)
        upright &= ~fallen_agents(sim, config)
        count += upright
        if not upright.any():
            break
    return count
