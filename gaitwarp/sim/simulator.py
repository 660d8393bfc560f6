"""The batched musculoskeletal simulator: N agents advanced together by Newton's MuJoCo solver plus our muscles.

One substep (:meth:`Simulator.step`): muscle paths and moment arms (J^T, J^T A, J^T P) from the current
body poses, an optional controller (the muscle-coordination network) that sets the excitations, activation
and Hill tension, the generalized muscle forces J^T tension in ``control.joint_f``, then one solver step.
Every array lives on the model's device; :meth:`Simulator.torch` gives zero-copy torch views. The step
does no host synchronisation, so a loop of steps can be captured in a CUDA graph
(:meth:`Simulator.capture`). Agents that diverge are flagged on the device (:attr:`diverged`) and
reset by :meth:`reset` without touching the others.
"""

from __future__ import annotations

import dataclasses

import newton
import numpy as np
import torch
import warp as wp

from ..kernels import health, moment_arm, muscle_force
from .builder import CONDITION_MODEL_FLAGS, MusculoskeletalModel, MuscleState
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
    solver_options: dict = dataclasses.field(default_factory=dict)
    """Further keyword options of ``newton.solvers.SolverMuJoCo`` (e.g. ``iterations``, ``cone``)."""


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
        A, M = msm.agent_count, msm.muscle_count
        self.solver = newton.solvers.SolverMuJoCo(self.model, njmax=self.config.njmax, nconmax=self.config.nconmax,
                                                  **self.config.solver_options)
        self.state = self.model.state()
        self._state_next = self.model.state()
        self.control = self.model.control()
        self._joint_f_per_agent = self.control.joint_f.reshape((A, msm.dof_count))

        def zeros(shape, dtype=float):
            return wp.zeros(shape, dtype=dtype, device=self.device)

        self.muscle_state = msm.muscle_state()
        self.muscle_excitation = zeros((A, M))
        """Control: muscle excitations in [0, 1], [A, M]; write through :meth:`torch` for zero-copy."""
        self._reset_mask = zeros(A, bool)
        self.diverged = zeros(A, wp.int32)
        """Per-agent ``health.DIVERGED_*`` bits, set on the device during :meth:`step`, cleared by :meth:`reset`."""
        self.reset()

    # --- torch views -------------------------------------------------------------------------------------
    def torch(self, name: str) -> torch.Tensor:
        """Zero-copy torch view of a state/control array by name.

        Names: ``joint_q`` [A, coords], ``joint_qd`` [A, dofs], ``body_q`` [A, bodies, 7], ``body_qd``
        [A, bodies, 6], any :class:`MuscleState` field, ``muscle_excitation`` [A, M], ``joint_f`` [A, dofs]
        (the generalized muscle forces of the last substep [N m], 0 on the root; a reset leaves them),
        ``joint_target_q`` [A, dofs] (PD-actuated models), ``diverged`` [A]. The views stay valid across steps (the
        simulator copies the next state back into the same buffers).
        """
        A = self.msm.agent_count
        if name in ("joint_q", "joint_qd", "body_q", "body_qd"):
            t = wp.to_torch(getattr(self.state, name))
            return t.view(A, -1) if name.startswith("joint") else t.view(A, self.msm.body_count, -1)
        if name == "joint_target_q":
            return wp.to_torch(self.control.joint_target_q).view(A, -1)
        if name == "joint_f":
            return wp.to_torch(self._joint_f_per_agent)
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

    def reset(self, agents=None, *, joint_q: torch.Tensor | None = None, joint_qd: torch.Tensor | None = None) -> None:
        """Puts agents in a given pose (standing zero pose by default) with zero activation, excitation and flags.

        Args:
            agents: Agent indices, a bool mask [A], or None for all. A mask causes no host synchronisation.
            joint_q: Poses [A, coords] whose rows are taken for the reset agents; their standing zero pose if None.
            joint_qd: Velocities [A, dofs] likewise; zero if None.
        """
        A = self.msm.agent_count
        torch_device = wp.device_to_torch(self.device)
        if agents is None:
            mask = torch.ones(A, dtype=torch.bool, device=torch_device)
        else:
            agents = torch.as_tensor(np.asarray(agents) if not torch.is_tensor(agents) else agents, device=torch_device)
            if agents.dtype == torch.bool:
                if agents.shape != (A,):
                    raise ValueError(f"agent mask has shape {tuple(agents.shape)}, expected ({A},)")
                mask = agents
            else:
                mask = torch.zeros(A, dtype=torch.bool, device=torch_device)
                mask[agents.long()] = True
        rows = mask[:, None]
        q, qd = self.torch("joint_q"), self.torch("joint_qd")
        new_q = wp.to_torch(self.model.joint_q).view(A, -1) if joint_q is None else joint_q
        q.copy_(torch.where(rows, new_q, q))
        qd.copy_(torch.where(rows, 0.0 if joint_qd is None else joint_qd, qd))
        wp.to_torch(self._reset_mask).copy_(mask)
        newton.eval_fk(self.model, self.state.joint_q, self.state.joint_qd, self.state, mask=self._reset_mask)
        names = ["activation", "muscle_excitation", "diverged"] + (["joint_target_q"] if self.msm.pd_actuated else [])
        for name in names:
            view = self.torch(name)
            view.masked_fill_(mask.view(-1, *([1] * (view.ndim - 1))), 0)
        self.eval_muscles()
        tension = self.torch("tension")
        tension.copy_(torch.where(rows, self.torch("passive_tension"), tension))

    # --- the substep ----------------------------------------------------------------------------------------
    def eval_muscles(self) -> None:
        """Muscle paths and tensions per unit activation at the current state (no forces, no time passes)."""
        self.msm.eval_muscle_paths(self.state, self.muscle_state, force_velocity=self.config.force_velocity)

    def eval_jacobians(self) -> None:
        """J^T (moment arms), J^T A and J^T P at the current state; call after :meth:`eval_muscles`."""
        msm, ms, mm, m = self.msm, self.muscle_state, self.msm.muscles, self.model
        A = msm.agent_count
        wp.launch(moment_arm.eval_dof_axes, dim=(A, msm.joint_count), device=self.device, inputs=[
            msm.joint_count, msm.dof_count, m.joint_type, m.joint_parent, m.joint_X_p, m.joint_axis, m.joint_q_start,
            m.joint_qd_start, self.state.body_q, self.state.joint_q,
        ], outputs=[ms.dof_axis, ms.dof_origin])
        wp.launch(moment_arm.eval_muscle_jacobians, dim=(A, mm.entry_dof.shape[0]), device=self.device, inputs=[
            mm.muscle_waypoint_start, mm.anchor_body, mm.anchor_weight, mm.body_ancestor_mask, mm.entry_muscle,
            mm.entry_dof, mm.dof_body, ms.anchor_world, ms.waypoint_pull, ms.dof_axis, ms.dof_origin,
            ms.active_tension,
        ], outputs=[ms.moment_arm, ms.jta])
        wp.launch(moment_arm.eval_dof_torque, dim=(A, msm.dof_count), device=self.device, inputs=[
            mm.dof_entry_start, mm.dof_entry, mm.entry_muscle, ms.moment_arm, ms.passive_tension], outputs=[ms.jtp])

    def advance_activation(self) -> None:
        """Activation after one substep of ``muscle_excitation`` (= excitation without activation dynamics), and
        the tension it gives with the tensions per unit activation of :meth:`eval_muscles`."""
        msm, ms, cfg = self.msm, self.muscle_state, self.config
        wp.launch(muscle_force.advance_activation, dim=(msm.agent_count, msm.muscle_count), device=self.device,
                  inputs=[self.muscle_excitation, ms.activation, ms.active_tension, ms.passive_tension, cfg.dt,
                          int(cfg.activation_dynamics)], outputs=[ms.activation, ms.tension])

    def apply_muscle_forces(self) -> None:
        """Writes the generalized muscle forces J^T tension into ``control.joint_f`` [N m] (0 on the root)."""
        msm, ms, mm = self.msm, self.muscle_state, self.msm.muscles
        wp.launch(moment_arm.eval_dof_torque, dim=(msm.agent_count, msm.dof_count), device=self.device,
                  inputs=[mm.dof_entry_start, mm.dof_entry, mm.entry_muscle, ms.moment_arm, ms.tension],
                  outputs=[self._joint_f_per_agent])

    def muscle_body_wrenches(self) -> wp.array:
        """The muscles' pull on every body as world wrenches at the COMs (force, torque), [A * B], for
        inspection: the same forces the step applies through ``joint_f``."""
        msm, ms, mm = self.msm, self.muscle_state, self.msm.muscles
        body_f = wp.zeros(msm.agent_count * msm.body_count, dtype=wp.spatial_vector, device=self.device)
        wp.launch(muscle_force.apply_muscle_tension, dim=(msm.agent_count, msm.muscle_count), device=self.device,
                  inputs=[msm.body_count, self.model.body_com, mm.muscle_waypoint_start, mm.anchor_body, mm.anchor_weight,
                          self.state.body_q, ms.anchor_world, ms.waypoint_pull, ms.tension], outputs=[body_f])
        return body_f

    def step(self, *, muscles: bool = True, controller=None) -> None:
        """Advances all agents by ``config.dt``.

        Muscle paths, J^T, J^T A and J^T P at the current state; then ``controller(self)``, if given, may
        write ``muscle_excitation`` from them (a muscle-coordination network); then activation, tension
        and the generalized muscle forces; then one solver step.

        Args:
            muscles: Apply muscle forces (False: physics only, e.g. PD-actuated tests or benchmarks).
            controller: Called as ``controller(simulator)`` before the activation update; must not sync the host.
        """
        self.state.clear_forces()
        if muscles:
            self.eval_muscles()
            self.eval_jacobians()
            if controller is not None:
                controller(self)
            self.advance_activation()
            self.apply_muscle_forces()
        else:
            self.control.joint_f.zero_()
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

        Kernels are compiled by one eager step first (capture cannot load modules): that step advances the
        simulation by one substep.
        """
        self.step(**step_kwargs)
        with wp.ScopedCapture(device=self.device) as capture:
            for _ in range(substeps):
                self.step(**step_kwargs)
        return capture.graph
