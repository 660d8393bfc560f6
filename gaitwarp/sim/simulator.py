"""The batched musculoskeletal simulator: N agents advanced together by Newton's MuJoCo solver plus our muscles.

One substep (:meth:`Simulator.step`): activation dynamics, muscle paths from the current body poses, Hill
tension, tension applied to the bodies as world wrenches in ``body_f``, then one solver step.
Every array lives on the model's device; :meth:`Simulator.torch` gives zero-copy torch views. The step
does no host synchronisation, so a loop of steps can be captured in a CUDA graph
(:meth:`Simulator.capture`). Agents that diverge are flagged on the device (:attr:`diverged`) and
reset by :meth:`reset` without touching the others.
"""

from __future__ import annotations

import dataclasses

import newton
import torch
import warp as wp

from ..kernels import health, moment_arm, muscle_force
from .builder import CONDITION_MODEL_FLAGS, MusculoskeletalModel
from .conditions import Conditions


@dataclasses.dataclass
class SimulatorConfig:
    """Options of :class:`Simulator`; every field has a documented default."""

    dt: float = 1.0 / 480.0
    """Physics substep [s] (480 Hz as in Generative GaitNet)."""
    activation_dynamics: bool = False
    """Integrate first-order activation dynamics from the excitations; if False activation = excitation."""
    force_velocity: bool = True
    """Use the Hill force-velocity curve; if False tension depends on length only."""
    max_linear_speed: float = 50.0
    """A body faster than this [m/s] marks its agent diverged."""
    max_angular_speed: float = 500.0
    """A body spinning faster than this [rad/s] marks its agent diverged."""
    max_distance: float = 1000.0
    """A body farther than this from the origin [m] marks its agent diverged."""
    njmax: int = 200
    """MuJoCo constraint rows per world (contacts and joint limits)."""
    nconmax: int = 64
    """MuJoCo contacts per world."""


@dataclasses.dataclass
class MuscleState:
    """Time-varying muscle quantities of all agents: A = agents, M = muscles, W = waypoints, D = DoF,
    N = non-zeros of J^T."""

    activation: wp.array
    """Muscle activation in [0, 1], [A, M]."""
    waypoint_world: wp.array
    """Waypoint positions in world [m], [A, W], vec3."""
    waypoint_velocity: wp.array
    """Waypoint velocities in world [m/s], [A, W], vec3."""
    length: wp.array
    """Musculotendon path length [m], [A, M]."""
    velocity: wp.array
    """Path lengthening velocity [m/s], [A, M]."""
    active_tension: wp.array
    """Tension per unit activation [N], [A, M]."""
    passive_tension: wp.array
    """Passive tension [N], [A, M]."""
    tension: wp.array
    """Total tendon tension [N], [A, M]."""
    dof_axis: wp.array
    """World axis of each rotational DoF (zero for the root), [A, D], vec3."""
    dof_origin: wp.array
    """A world point on each DoF axis [m], [A, D], vec3."""
    moment_arm: wp.array
    """J^T non-zeros: torque per newton of tension [m], [A, N]."""
    jta: wp.array
    """J^T A non-zeros: torque per unit activation [N m], [A, N]."""
    jtp: wp.array
    """J^T P: passive muscle torque per DoF [N m], [A, D]."""


class Simulator:
    """Advances the agents of a :class:`~gaitwarp.sim.builder.MusculoskeletalModel` one substep at a time.

    Args:
        msm: The model of N agents (:func:`~gaitwarp.sim.builder.build_model`).
        config: Options; defaults if None.
    """

    def __init__(self, msm: MusculoskeletalModel, config: SimulatorConfig | None = None):
        self.msm = msm
        self.config = config or SimulatorConfig()
        self.model = msm.model
        self.device = msm.device
        A, M, W, D = msm.agent_count, msm.muscle_count, msm.waypoint_count, msm.dof_count
        N = msm.moment_arm_layout.entry_dof.shape[0]
        self.solver = newton.solvers.SolverMuJoCo(self.model, njmax=self.config.njmax, nconmax=self.config.nconmax)
        self.state = self.model.state()
        self._state_next = self.model.state()
        self.control = self.model.control()

        def zeros(shape, dtype=float):
            return wp.zeros(shape, dtype=dtype, device=self.device)

        self.muscle_state = MuscleState(
            activation=zeros((A, M)), waypoint_world=zeros((A, W), wp.vec3), waypoint_velocity=zeros((A, W), wp.vec3),
            length=zeros((A, M)), velocity=zeros((A, M)), active_tension=zeros((A, M)),
            passive_tension=zeros((A, M)), tension=zeros((A, M)), dof_axis=zeros((A, D), wp.vec3),
            dof_origin=zeros((A, D), wp.vec3), moment_arm=zeros((A, N)), jta=zeros((A, N)), jtp=zeros((A, D)),
        )
        self.muscle_excitation = zeros((A, M))
        """Control: muscle excitations in [0, 1], [A, M]; write through :meth:`torch` for zero-copy."""
        self.diverged = zeros(A, wp.int32)
        """Per-agent ``health.DIVERGED_*`` bits, set on the device during :meth:`step`, cleared by :meth:`reset`."""
        self.reset()

    # --- torch views -------------------------------------------------------------------------------------
    def torch(self, name: str) -> torch.Tensor:
        """Zero-copy torch view of a state/control array by name.

        Names: ``joint_q`` [A, coords], ``joint_qd`` [A, dofs], ``body_q`` [A, bodies, 7], ``body_qd``
        [A, bodies, 6], any :class:`MuscleState` field, ``muscle_excitation`` [A, M], ``joint_target_q``
        [A, dofs] (PD-actuated models), ``diverged`` [A]. The views stay valid across steps (the
        simulator copies the next state back into the same buffers).
        """
        A = self.msm.agent_count
        if name in ("joint_q", "joint_qd", "body_q", "body_qd"):
            t = wp.to_torch(getattr(self.state, name))
            return t.view(A, -1) if name.startswith("joint") else t.view(A, self.msm.body_count, -1)
        if name == "joint_target_q":
            return wp.to_torch(self.control.joint_target_q).view(A, -1)
        if name in ("muscle_excitation", "diverged"):
            return wp.to_torch(getattr(self, name))
        if name in MuscleState.__dataclass_fields__:
            return wp.to_torch(getattr(self.muscle_state, name))
        raise KeyError(f"unknown array {name!r}")

    # --- conditions and resets ----------------------------------------------------------------------------
    def set_conditions(self, conditions: Conditions, agents=None) -> None:
        """Re-conditions ``agents`` (all if None) in place, tells the solver, and resets those agents."""
        self.msm.write_conditions(conditions, agents)
        self.solver.notify_model_changed(CONDITION_MODEL_FLAGS)
        self.reset(agents)

    def reset(self, agents=None) -> None:
        """Puts ``agents`` (all if None) back in their standing zero pose at rest with zero activation."""
        A = self.msm.agent_count
        torch_device = wp.device_to_torch(self.device)
        if agents is None:
            ids = torch.arange(A, device=torch_device)
        else:
            ids = torch.as_tensor(agents, device=torch_device).long()
        q, qd = self.torch("joint_q"), self.torch("joint_qd")
        q[ids] = wp.to_torch(self.model.joint_q).view(A, -1)[ids]
        qd[ids] = 0.0
        mask = wp.zeros(A, dtype=bool, device=self.device)
        wp.to_torch(mask)[ids] = True
        newton.eval_fk(self.model, self.state.joint_q, self.state.joint_qd, self.state, mask=mask)
        for name in ("activation", "tension", "active_tension", "passive_tension"):
            self.torch(name)[ids] = 0.0
        self.torch("muscle_excitation")[ids] = 0.0
        if self.msm.pd_actuated:
            self.torch("joint_target_q")[ids] = 0.0
        self.torch("diverged")[ids] = 0
        self.eval_muscles()

    # --- the substep ----------------------------------------------------------------------------------------
    def advance_activation(self) -> None:
        """Activation after one substep of ``muscle_excitation`` (or = excitation without activation dynamics)."""
        msm, ms, cfg = self.msm, self.muscle_state, self.config
        wp.launch(muscle_force.advance_activation, dim=(msm.agent_count, msm.muscle_count), device=self.device,
                  inputs=[self.muscle_excitation, ms.activation, cfg.dt, int(cfg.activation_dynamics)],
                  outputs=[ms.activation])

    def eval_muscles(self) -> None:
        """Muscle paths and tensions at the current state and activation (no forces applied, no time passes)."""
        msm, ms, mm, cfg = self.msm, self.muscle_state, self.msm.muscles, self.config
        msm.eval_paths(self.state, ms.waypoint_world, ms.waypoint_velocity, ms.length, ms.velocity)
        wp.launch(muscle_force.eval_muscle_tension, dim=(msm.agent_count, msm.muscle_count), device=self.device, inputs=[
            mm.muscle_l_mt0, mm.muscle_f0, mm.muscle_lm, mm.muscle_lt, mm.muscle_pennation, int(cfg.force_velocity),
            ms.activation, ms.length, ms.velocity,
        ], outputs=[ms.active_tension, ms.passive_tension, ms.tension])

    def eval_jacobians(self) -> None:
        """J^T (moment arms), J^T A and J^T P for the current state; call after :meth:`eval_muscles`."""
        msm, ms, mm, m = self.msm, self.muscle_state, self.msm.muscles, self.model
        wp.launch(moment_arm.eval_dof_axes, dim=(msm.agent_count, msm.joint_count), device=self.device, inputs=[
            msm.body_count, msm.joint_count, msm.dof_count, msm.coord_count, m.joint_type, m.joint_parent, m.joint_X_p,
            m.joint_axis, m.joint_q_start, m.joint_qd_start, self.state.body_q, self.state.joint_q,
        ], outputs=[ms.dof_axis, ms.dof_origin])
        ms.jtp.zero_()
        wp.launch(moment_arm.eval_muscle_jacobians, dim=(msm.agent_count, mm.entry_dof.shape[0]), device=self.device,
                  inputs=[msm.body_count, mm.muscle_waypoint_start, mm.anchor_body, mm.anchor_weight, mm.anchor_local,
                          mm.body_ancestor_mask, mm.entry_muscle, mm.entry_dof, mm.dof_body, self.state.body_q,
                          ms.waypoint_world, ms.dof_axis, ms.dof_origin,
                          ms.active_tension, ms.passive_tension],
                  outputs=[ms.moment_arm, ms.jta, ms.jtp])

    def apply_muscle_forces(self) -> None:
        """Adds the current tensions to ``state.body_f`` (world wrenches at the body COMs)."""
        msm, ms, mm = self.msm, self.muscle_state, self.msm.muscles
        wp.launch(muscle_force.apply_muscle_tension, dim=(msm.agent_count, msm.muscle_count), device=self.device,
                  inputs=[msm.body_count, self.model.body_com, mm.muscle_waypoint_start, mm.anchor_body, mm.anchor_weight,
                          mm.anchor_local, self.state.body_q, ms.waypoint_world, ms.tension],
                  outputs=[self.state.body_f])

    def step(self, *, muscles: bool = True, jacobians: bool = False) -> None:
        """Advances all agents by ``config.dt``: muscle forces from ``muscle_excitation``, then the solver.

        Args:
            muscles: Apply muscle forces (False: physics only, e.g. PD-actuated tests or benchmarks).
            jacobians: Also evaluate J^T, J^T A and J^T P before the solver step.
        """
        self.state.clear_forces()
        if muscles:
            self.advance_activation()
            self.eval_muscles()
            if jacobians:
                self.eval_jacobians()
            self.apply_muscle_forces()
        self.solver.step(self.state, self._state_next, self.control, None, self.config.dt)
        # Copy back rather than swap, so torch views and captured graphs keep pointing at one buffer.
        self.state.assign(self._state_next)
        cfg = self.config
        wp.launch(health.check_divergence, dim=self.msm.agent_count, device=self.device,
                  inputs=[self.msm.body_count, cfg.max_linear_speed, cfg.max_angular_speed, cfg.max_distance,
                          self.state.body_q, self.state.body_qd], outputs=[self.diverged])

    def diverged_agents(self) -> torch.Tensor:
        """Indices of agents flagged as diverged (one host sync: call between control steps, not inside)."""
        return torch.nonzero(self.torch("diverged")).flatten()

    def reset_diverged(self) -> torch.Tensor:
        """Resets every diverged agent (reported back as indices); the other agents are untouched."""
        bad = self.diverged_agents()
        if bad.numel():
            self.reset(bad)
        return bad

    def capture(self, substeps: int, **step_kwargs):
        """Captures ``substeps`` calls of :meth:`step` in a CUDA graph; replay with ``wp.capture_launch``.

        Kernels are compiled by one eager step first (capture cannot load modules).
        """
        self.step(**step_kwargs)
        with wp.ScopedCapture(device=self.device) as capture:
            for _ in range(substeps):
                self.step(**step_kwargs)
        return capture.graph
