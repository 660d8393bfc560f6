"""Balance feedback on the PD targets, SIMBICON-style (Yin et al. 2007): what gaitwarp adds to Generative GaitNet.

Tracking the reference cycle alone falls within one step, whether with muscles or with ideal joint torques
(``scripts/diagnose_policy.py``'s yardstick): the policy has to learn balance from scratch before its other
reward terms mean anything. This feedback gives it a start. Each control step it adds to the targets of
the hips and the stance ankle, from the agent's state in its heading frame (x lateral, z forward):

- swing hip flexion: centre-of-mass (COM) forward velocity error against the requested speed, and the COM's
  forward offset from the stance ankle (foot placement);
- swing hip abduction: COM lateral velocity and lateral offset from the stance ankle;
- stance hip flexion: pelvis pitch and pitch rate (the stance hip holds the pelvis upright in the world);
- stance hip abduction: pelvis roll and roll rate;
- stance ankle flexion: COM forward offset and velocity error (ankle strategy); the offset raw, or less the
  reference pose's at the agent's phase (``reference_body_q``: :attr:`GaitEnvConfig.stance_ankle_offset`).

Joint coordinates are the hips' and ankles' first (x) and third (z) D6 axes; the same gains serve both legs
(mirroring flips the lateral quantities and the z rotations together). The stance leg is the one whose heel
struck last in the reference cycle at the agent's phase. Gains are [rad] per [m/s], [m], [rad] or [rad/s];
``scripts/tune_balance.py`` searches them and ``TUNED_GAINS`` holds its result.
"""

from __future__ import annotations

import torch

from .reference_motion import ReferenceMotion, coordinate_layout
from .rotations import torch_heading, torch_quat_rotate, torch_to_heading_frame
from .spec import MusculoskeletonSpec

GAIN_NAMES = (
    "swing_hip_flexion_per_velocity", "swing_hip_flexion_per_offset",
    "swing_hip_abduction_per_velocity", "swing_hip_abduction_per_offset",
    "stance_hip_flexion_per_pitch", "stance_hip_flexion_per_pitch_rate",
    "stance_hip_abduction_per_roll", "stance_hip_abduction_per_roll_rate",
    "stance_ankle_flexion_per_offset", "stance_ankle_flexion_per_velocity",
)
"""The feedback gains, in the order of a gains row [A, 10]."""

TUNED_GAINS = (5.529, 2.535, 0.717, 2.068, 5.032, 0.241, -4.147, -1.072, 2.297, -2.573)
"""Gains found by ``scripts/tune_balance.py --controller muscles`` with the shipped muscle network: a search
from zero (reports/balance_feedback.json), refined over 8 start phases (reports/balance_feedback_refined.json)."""

MAX_OFFSET = 0.6
"""Largest feedback offset of one target [rad]."""

HIP_BODIES = {"R": "FemurR", "L": "FemurL"}
ANKLE_BODIES = {"R": "TalusR", "L": "TalusL"}


class BalanceFeedback:
    """Feedback offsets of the PD targets for ``num_envs`` agents of ``spec`` walking ``reference``.

    Args:
        spec: The model (body and joint layout).
        reference: The reference cycle (heel-strike phases of each leg).
        device: Torch device of the agents' state.
    """

    def __init__(self, spec: MusculoskeletonSpec, reference: ReferenceMotion, device: torch.device):
        q_start, _ = coordinate_layout(spec)
        # Target rows are joint coordinates without the root's 7.
        self._hip = {s: int(q_start[spec.body_index(b)]) - 7 for s, b in HIP_BODIES.items()}
        self._ankle = {s: int(q_start[spec.body_index(b)]) - 7 for s, b in ANKLE_BODIES.items()}
        self._ankle_body = {s: spec.body_index(b) for s, b in ANKLE_BODIES.items()}
        self._strike = {s: reference.heel_strike_phase(spec, s) for s in ("R", "L")}
        self._target_count = int(q_start[-1]) + int(spec.joint_dof_count[-1]) - 7
        self._up = torch.tensor([0.0, 1.0, 0.0], device=device)

    def right_stance(self, phase: torch.Tensor) -> torch.Tensor:
        """Agents whose right heel struck last at ``phase`` [A] (cycles), [A] bool."""
        r, l = self._strike["R"], self._strike["L"]
        since_right, since_left = (phase - r) % 1.0, (phase - l) % 1.0
        return since_right < since_left

    def offsets(self, body_q: torch.Tensor, body_qd: torch.Tensor, body_mass: torch.Tensor, phase: torch.Tensor,
                target_speed: torch.Tensor, gains: torch.Tensor, reference_body_q: torch.Tensor | None = None
                ) -> torch.Tensor:
        """Offsets of the PD targets [rad], [A, coords - 7].

        Args:
            body_q: Body poses (position, quaternion x y z w), world, [A, B, 7].
            body_qd: Body velocities (COM linear [m/s], angular [rad/s]), world, [A, B, 6].
            body_mass: Body masses [kg], [A, B].
            phase: Gait phase [cycles], [A].
            target_speed: Requested forward speed [m/s], [A].
            gains: Feedback gains in :data:`GAIN_NAMES` order, [A, 10] (or [10]).
            reference_body_q: Body poses of the reference pose at each agent's phase, [A, B, 7]; given, the stance
                ankle reads the COM's forward offset from it minus the reference's, the deviation from the cycle
                (the cycle's own offset, behind the ankle after heel strike and ahead of it in late stance,
                otherwise moves the ankle target by up to ``MAX_OFFSET`` on a gait that follows the cycle).
        """
        pelvis = body_q[:, 0, 3:7]
        cos, sin = torch_heading(pelvis)

        def heading(v):  # world vectors [A, 3] -> heading frame
            return torch_to_heading_frame(v, cos, sin)

        up = heading(torch_quat_rotate(pelvis, self._up.expand(pelvis.shape[0], 3)))
        pitch = torch.atan2(up[:, 2], up[:, 1])  # > 0: the pelvis leans forward
        roll = torch.atan2(up[:, 0], up[:, 1])
        spin = heading(body_qd[:, 0, 3:6])
        pitch_rate, roll_rate = spin[:, 0], -spin[:, 2]
        weight = body_mass / body_mass.sum(1, keepdim=True)
        com = (body_q[:, :, :3] * weight[..., None]).sum(1)
        if reference_body_q is not None:
            reference_cos, reference_sin = torch_heading(reference_body_q[:, 0, 3:7])
            reference_com = (reference_body_q[:, :, :3] * weight[..., None]).sum(1)
        com_velocity = heading((body_qd[:, :, :3] * weight[..., None]).sum(1))
        speed_error = com_velocity[:, 2] - target_speed
        g = gains.expand(body_q.shape[0], len(GAIN_NAMES)).unbind(1)
        right = self.right_stance(phase)
        out = torch.zeros((body_q.shape[0], self._target_count), device=body_q.device)
        for stance, swing, on in (("R", "L", right), ("L", "R", ~right)):
            offset = heading(com - body_q[:, self._ankle_body[stance], :3])
            ankle_offset = offset[:, 2]
            if reference_body_q is not None:
                ankle_offset = ankle_offset - torch_to_heading_frame(
                    reference_com - reference_body_q[:, self._ankle_body[stance], :3], reference_cos, reference_sin)[:, 2]
            terms = (
                (self._hip[swing], g[0] * speed_error + g[1] * offset[:, 2]),
                (self._hip[swing] + 2, g[2] * com_velocity[:, 0] + g[3] * offset[:, 0]),
                (self._hip[stance], g[4] * pitch + g[5] * pitch_rate),
                (self._hip[stance] + 2, g[6] * roll + g[7] * roll_rate),
                (self._ankle[stance], g[8] * ankle_offset + g[9] * speed_error),
            )
            for column, value in terms:
                out[:, column] += value * on
        return out.clamp(-MAX_OFFSET, MAX_OFFSET)
