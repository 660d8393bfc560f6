"""Muscle-network control inside the substep: PD desired torques, then the network sets the excitations.

:class:`MuscleNetworkController` is a ``controller`` for :meth:`gaitwarp.sim.simulator.Simulator.step`:
per substep it computes tau_des = kp (q_target - q) - kd qd, assembles the network input
(J^T A, tau_des - J^T P) / 200 in Warp, runs the network with torch on Warp's stream into preallocated
buffers and copies the activations into ``muscle_excitation``: no host synchronisation and no
allocation, so the whole control step can be captured in one CUDA graph. :class:`ActivationRefinement` can
move the network's activations toward the bounded least-squares optimum of the torque it regresses on; the
controller can average the network with its mirror image (:func:`network_mirror_map`).
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from ..kernels import activation_refinement as refinement
from ..kernels import pd
from ..learn.muscle_net import NETWORK_INPUT_SCALE, MuscleCoordinationNetwork
from .builder import pd_damping
from .muscle_layout import MomentArmLayout
from .reference_motion import mirror_dof_map, mirror_index
from .spec import JointType, MusculoskeletonSpec


def network_input_size(layout: MomentArmLayout) -> int:
    """Length of the network input row: J^T non-zeros plus rotational DoF (all but the root's 6)."""
    return int(layout.entry_dof.shape[0]) + int(layout.dof_body.shape[0]) - 6


def entry_rotational_dof(layout: MomentArmLayout) -> np.ndarray:
    """Each J^T non-zero's DoF among the rotational ones (``entry_dof`` less the root's 6), [N] int32.
    Raises ``ValueError`` for an entry on the free root's DoFs."""
    dof = np.asarray(layout.entry_dof, np.int32) - 6
    if dof.size and dof.min() < 0:
        raise ValueError("MomentArmLayout.entry_dof: a muscle entry on the free root's DoF (0 to 5); "
                         "muscles act on rotational DoFs only")
    return dof


def network_mirror_map(spec: MusculoskeletonSpec, layout: MomentArmLayout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The muscle network's input and output in the mirror image of a state (left <-> right, the lateral DoFs
    negated, :func:`~gaitwarp.sim.reference_motion.mirror_dof_map`): the mirror state's input row is
    ``x[..., input_source] * input_sign`` (J^T entry (muscle m, DoF d) read from (mirror m, mirror d) with d's
    sign; tau_des - J^T P as the DoFs) and a mirror-symmetric coordination gives it ``a[..., muscle_source]``.

    Returns (input_source [N + D - 6] int, input_sign [N + D - 6] of +-1.0, muscle_source [M] int).
    Raises ``ValueError`` naming a J^T non-zero whose mirror entry is not in ``layout``.
    """
    dof_source, dof_sign = mirror_dof_map(spec)
    names = list(spec.muscle_name)
    muscle_source = mirror_index(names)
    entry_dof = entry_rotational_dof(layout)
    entry = {(int(m), int(d)): e for e, (m, d) in enumerate(zip(layout.entry_muscle, entry_dof))}
    entry_source = np.empty(len(entry_dof), np.int64)
    for e, (m, d) in enumerate(zip(layout.entry_muscle, entry_dof)):
        image = (int(muscle_source[m]), int(dof_source[d]))
        if image not in entry:
            raise ValueError(f"MomentArmLayout: muscle {names[m]} on DoF {spec.joint_dof_names[d]} has no mirror "
                             f"entry ({names[image[0]]} on {spec.joint_dof_names[image[1]]})")
        entry_source[e] = entry[image]
    input_source = np.concatenate([entry_source, len(entry_dof) + dof_source])
    return input_source, np.concatenate([dof_sign[entry_dof], dof_sign]), muscle_source


class ActivationRefinement:
    """Accelerated projected-gradient steps (FISTA) on ||W (J^T A a + J^T P - tau_des)||^2 over activations a in
    [0, 1], W = diag(w) per-DoF weights (all 1 by default), started at the network's activations: with W = I the
    torque term of the network's regression loss, on the unclipped tau_des (what the simulation asks; the
    regression clips its stored targets to each DoF's reach), per agent.

    The network fits the loss on average over all DoFs; on run h's healthy walk its sagittal hip,
    knee and ankle torques miss the reachable part of tau_des by 13 to 25 N m RMS, 30 of these steps bring that to 4
    to 11 and 1,000 to 2 to 10 (``scripts/muscle_network_gap.py``; reports/policy_training.md,
    Session 43). The step is 1 / L with L = (largest row sum) x (largest column sum) of |W J^T A|, an upper bound
    on ||W J^T A||_2^2 (the gradient's Lipschitz constant), as FISTA's convergence needs; it costs no power
    iteration. Warp kernels (:mod:`gaitwarp.kernels.activation_refinement`) over the inputs' torch memory, without
    a copy.

    The optimum of the unweighted error trades DoFs that share muscles: on hRH3K2's healthy walk 300 steps
    leave the right ankle's sagittal torque 10.4 N m RMS from the reachable ask (30 steps 9.2); a weight of 3 on the
    legs' sagittal DoFs takes the ankle to 4.6 N m in 30 steps and the error over all DoFs from 10.1 to 10.9
    (reports/muscle_network_gap_hRH3K2_leg_weight.json, Session 54).

    Args:
        layout: The model's J^T non-zeros (muscle and DoF of each entry).
        agents: Rows of the network input.
        steps: Iterations per call.
        device: torch device of the network input.
        dof_weight: Weight of each rotational DoF's torque error, [D - 6], each > 0; None: all 1.

    Raises:
        ValueError: ``dof_weight`` of another length, or a weight not finite and > 0.
    """

    def __init__(self, layout: MomentArmLayout, agents: int, steps: int, device: torch.device,
                 dof_weight: np.ndarray | None = None):
        rotational_dof = entry_rotational_dof(layout)
        self.muscles, self.dofs = int(layout.muscle_dof_start.shape[0]) - 1, int(layout.dof_body.shape[0]) - 6
        weight = np.ones(self.dofs) if dof_weight is None else np.asarray(dof_weight, np.float64)
        if weight.shape != (self.dofs,):
            raise ValueError(f"ActivationRefinement: dof_weight of shape {weight.shape}, expected ({self.dofs},) "
                             f"(one per rotational DoF)")
        if not np.all(np.isfinite(weight) & (weight > 0.0)):
            raise ValueError(f"ActivationRefinement: dof_weight must be finite and > 0, got min {weight.min()}, "
                             f"max {weight.max()}")
        self.entries = int(rotational_dof.shape[0])
        self.device = wp.device_from_torch(device)
        # The entries come grouped by muscle (columns of J^T A); the residual sums them by DoF (rows).
        dof_entry = np.argsort(rotational_dof, kind="stable").astype(np.int32)
        dof_entry_start = np.concatenate([[0], np.cumsum(np.bincount(rotational_dof, minlength=self.dofs))])
        self.muscle_entry_start = wp.array(np.asarray(layout.muscle_dof_start, np.int32), dtype=int, device=self.device)
        self.entry_muscle = wp.array(np.asarray(layout.entry_muscle, np.int32), dtype=int, device=self.device)
        self.entry_rotational_dof = wp.array(rotational_dof, dtype=int, device=self.device)
        self.dof_entry = wp.array(dof_entry, dtype=int, device=self.device)
        self.dof_entry_start = wp.array(dof_entry_start.astype(np.int32), dtype=int, device=self.device)
        self.dof_weight = wp.array(weight.astype(np.float32), dtype=float, device=self.device)
        """Weight of each rotational DoF's torque error (no unit), [D - 6]."""
        self.momentum = []
        """FISTA's extrapolation weights (t_k - 1) / t_{k+1}, made once: no host work per call."""
        t = 1.0
        for _ in range(steps):
            t_next = (1.0 + (1.0 + 4.0 * t * t) ** 0.5) / 2.0
            self.momentum.append((t - 1.0) / t_next)
            t = t_next
        self._extrapolated = wp.zeros((agents, self.muscles), dtype=float, device=self.device)
        self._residual = wp.zeros((agents, self.dofs), dtype=float, device=self.device)
        self._step_size = wp.zeros(agents, dtype=float, device=self.device)

    def __call__(self, network_input: torch.Tensor, activation: torch.Tensor) -> None:
        """Refines ``activation`` [A, M] in place for the rows ``network_input`` [A, N + D - 6] (J^T A and
        tau_des - J^T P, both over the same scale, which the minimiser does not depend on); no allocation.
        Launches on Warp's current stream, where the callers run torch (:class:`MuscleNetworkController`, and
        :class:`~gaitwarp.sim.gait_env.GaitEnv` for all torch work), so the network's activations are ready."""
        x, a = wp.from_torch(network_input, requires_grad=False), wp.from_torch(activation, requires_grad=False)
        agents = x.shape[0]
        if agents > self._step_size.shape[0]:
            raise ValueError(f"ActivationRefinement: {agents} rows of network input, made for at most "
                             f"{self._step_size.shape[0]}")
        wp.launch(refinement.eval_refinement_step_size, dim=agents, device=self.device,
                  inputs=[self.muscle_entry_start, self.entry_rotational_dof, self.dof_entry_start, self.dof_entry,
                          self.dof_weight, x], outputs=[self._step_size])
        wp.copy(self._extrapolated, a)
        for momentum in self.momentum:
            wp.launch(refinement.eval_refinement_residual, dim=(agents, self.dofs), device=self.device,
                      inputs=[self.entries, self.dof_entry_start, self.dof_entry, self.entry_muscle, self.dof_weight,
                              x, self._extrapolated], outputs=[self._residual])
            wp.launch(refinement.apply_refinement_step, dim=(agents, self.muscles), device=self.device,
                      inputs=[momentum, self.muscle_entry_start, self.entry_rotational_dof, x, self._residual,
                              self._step_size, a, self._extrapolated])


class MuscleNetworkController:
    """Runs a :class:`~gaitwarp.learn.muscle_net.MuscleCoordinationNetwork` every substep.

    Args:
        sim: The simulator whose agents it drives.
        network: Network on the simulator's torch device with input size :func:`network_input_size`.
        kp_scale: Multiplier of the skeleton file's PD stiffness for tau_des.
        refinement_steps: :class:`ActivationRefinement` steps after the network each substep (0: the network's
            activations as they are, as Generative GaitNet).
        refinement_dof_weight: :class:`ActivationRefinement`'s per-DoF weights, [D - 6]; None: all 1.
        mirror_average: Average the network with its mirror image, (f(x) + P f(M x)) / 2 with M and P of
            :func:`network_mirror_map`, so that a state and its mirror image get mirror activations (before any
            refinement). The body is left/right symmetric but a network fitted to data need not be: on run h's
            healthy walk its activations in a state's mirror image, mapped back, differ from those in the
            state by 0.133 on average against a mean activation of 0.118 (``scripts/muscle_network_gap.py``).
    """

    def __init__(self, sim, network: MuscleCoordinationNetwork, *, kp_scale: float = 1.0, refinement_steps: int = 0,
                 refinement_dof_weight: np.ndarray | None = None, mirror_average: bool = False):
        msm = sim.msm
        self.sim, self.network = sim, network
        self.device = sim.device
        A, D = msm.agent_count, msm.dof_count
        spec = msm.spec
        kp = np.zeros(D)
        d = 0
        for b in range(spec.body_count):
            n = spec.joint_dof_count[b]
            if JointType(spec.joint_type[b]) != JointType.FREE:
                kp[d:d + n] = spec.joint_kp[b, :n] * kp_scale
            d += n
        kd = np.array([pd_damping(k) for k in kp])
        q_start = msm.model.joint_q_start.numpy()[:msm.joint_count]
        qd_start = msm.model.joint_qd_start.numpy()[:msm.joint_count]
        dof_coord = np.zeros(D, np.int32)
        for j in range(msm.joint_count):
            end = qd_start[j + 1] if j + 1 < msm.joint_count else D
            for k in range(qd_start[j], end):
                dof_coord[k] = q_start[j] + (k - qd_start[j])
        self.dof_coord = wp.array(dof_coord, dtype=wp.int32, device=self.device)
        self.dof_kp = wp.array(kp.astype(np.float32), dtype=float, device=self.device)
        self.dof_kd = wp.array(kd.astype(np.float32), dtype=float, device=self.device)
        self.target_q = wp.zeros((A, D - 6), dtype=float, device=self.device)
        """Target angles of the rotational DoF [rad], [A, D - 6] (the policy's PD targets); zero pose by default."""
        self.desired_torque = wp.zeros((A, D - 6), dtype=float, device=self.device)
        """tau_des of the last substep [N m], [A, D - 6]."""
        self.network_input = wp.zeros((A, network_input_size(sim.msm.moment_arm_layout)), dtype=float, device=self.device)
        """The network input of the last substep, [A, N + D - 6]."""
        torch_device = wp.device_to_torch(self.device)
        self._input_torch = wp.to_torch(self.network_input)
        self._excitation = sim.torch("muscle_excitation")
        self._buffers = network.buffers_for(A, torch_device)
        self.refinement = (ActivationRefinement(sim.msm.moment_arm_layout, A, refinement_steps, torch_device,
                                                dof_weight=refinement_dof_weight)
                           if refinement_steps > 0 else None)
        self.mirror = None
        """(input source [N + D - 6] int64, input sign [N + D - 6] float32 +-1, muscle source [M] int64) of
        :func:`network_mirror_map` on the torch device if ``mirror_average``, else None."""
        if mirror_average:
            source, sign, muscle = network_mirror_map(spec, sim.msm.moment_arm_layout)
            self.mirror = (torch.as_tensor(source, device=torch_device),
                           torch.as_tensor(sign, dtype=torch.float32, device=torch_device),
                           torch.as_tensor(muscle, device=torch_device))
            self._mirror_input = torch.empty_like(self._input_torch)
            self._mirror_buffers = network.buffers_for(A, torch_device)
            self._mirror_activation = torch.empty((A, spec.muscle_count), device=torch_device)

    def eval_network_input(self, sim) -> None:
        """tau_des and the network input rows at the current state (J^T A and J^T P must be current)."""
        msm, ms = sim.msm, sim.muscle_state
        A, D = msm.agent_count, msm.dof_count
        wp.launch(pd.eval_desired_torque, dim=(A, D - 6), device=self.device, inputs=[
            D, msm.coord_count, self.dof_coord, self.dof_kp, self.dof_kd, sim.state.joint_q, sim.state.joint_qd,
            self.target_q], outputs=[self.desired_torque])
        wp.launch(pd.assemble_muscle_network_input, dim=(A, self.network_input.shape[1]), device=self.device, inputs=[
            NETWORK_INPUT_SCALE, ms.jta.shape[1], ms.jta, ms.jtp, self.desired_torque], outputs=[self.network_input])

    def __call__(self, sim) -> None:
        self.eval_network_input(sim)
        if self.device.is_cuda:
            # torch must run on Warp's stream so both land in order (and in the same graph when capturing).
            with torch.cuda.stream(wp.stream_to_torch(wp.get_stream(self.device))):
                self._set_excitation()
        else:
            self._set_excitation()

    def _set_excitation(self) -> None:
        activation = self.network.forward_into(self._input_torch, self._buffers)
        if self.mirror is not None:
            source, sign, muscle = self.mirror
            torch.index_select(self._input_torch, 1, source, out=self._mirror_input).mul_(sign)
            image = self.network.forward_into(self._mirror_input, self._mirror_buffers)
            torch.index_select(image, 1, muscle, out=self._mirror_activation)
            activation.add_(self._mirror_activation).mul_(0.5)
        if self.refinement is not None:
            self.refinement(self._input_torch, activation)
        self._excitation.copy_(activation)
