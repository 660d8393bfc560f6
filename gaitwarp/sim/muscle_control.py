"""Muscle-network control inside the substep: PD desired torques, then the network sets the excitations.

:class:`MuscleNetworkController` is a ``controller`` for :meth:`gaitwarp.sim.simulator.Simulator.step`:
per substep it computes tau_des = kp (q_target - q) - kd qd, assembles the network input
(J^T A, tau_des - J^T P) / 200 in Warp, runs the network with torch on Warp's stream into preallocated
buffers and copies the activations into ``muscle_excitation``: no host synchronisation and no
allocation, so the whole control step can be captured in one CUDA graph.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from ..kernels import pd
from ..learn.muscle_net import NETWORK_INPUT_SCALE, MuscleCoordinationNetwork
from .builder import pd_damping
from .muscle_layout import MomentArmLayout
from .spec import JointType


def network_input_size(layout: MomentArmLayout) -> int:
    """Length of the network input row: J^T non-zeros plus rotational DoF (all but the root's 6)."""
    return int(layout.entry_dof.shape[0]) + int(layout.dof_body.shape[0]) - 6


class MuscleNetworkController:
    """Runs a :class:`~gaitwarp.learn.muscle_net.MuscleCoordinationNetwork` every substep.

    Args:
        sim: The simulator whose agents it drives.
        network: Network on the simulator's torch device with input size :func:`network_input_size`.
        kp_scale: Multiplier of the skeleton file's PD stiffness for tau_des.
    """

    def __init__(self, sim, network: MuscleCoordinationNetwork, *, kp_scale: float = 1.0):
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
                self._excitation.copy_(self.network.forward_into(self._input_torch, self._buffers))
        else:
            self._excitation.copy_(self.network.forward_into(self._input_torch, self._buffers))
