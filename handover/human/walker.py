"""The walking coworker of eqs. (4)–(5): `HumanWalker`, continuous state
x_h = [p_WHt (3), ψ_Ht] (4), dynamics x_h' = u_h = [v_WHt (3), Ω_ψ] (5), roll
and pitch zero. Its input comes from `human.script` (a scenario's scripted
walk) or `human.live_input` (a person at the Meshcat page).
"""


import numpy as np
from pydrake.common.containers import namedview
from pydrake.common.value import Value
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import BasicVector, LeafSystem

from handover.config import require

HumanState = namedview("HumanState", ["x", "y", "z", "psi"])  # p_WHt (m), ψ_Ht (rad)
HumanInput = namedview("HumanInput", ["vx", "vy", "vz", "yaw_rate"])  # v_WHt (m/s), Ω_ψ (rad/s)
STATE_SIZE = 4
P_WHT = slice(0, 3)
PSI = 3


class HumanWalker(LeafSystem):
    """The human trunk's constant-velocity model, eqs. (4)–(5): x_h' = u_h.

    .. pydrake_system::

        name: HumanWalker
        input_ports:
        - u_h
        output_ports:
        - state
        - velocity
        - pose

    `state` is x_h = [p_WHt, ψ_Ht]; `velocity` is the true u_h at that time (the
    input, passed through); `pose` is X_WHt (a RigidTransform, roll = pitch = 0).

    Args:
        initial_state: x_h at the default context, (4,): [x, y, z (m), ψ (rad)].
    """

    def __init__(self, initial_state=(0.0, 0.0, 1.43, 0.0)):
        super().__init__()
        x0 = np.asarray(initial_state, dtype=float)
        require(x0.shape == (STATE_SIZE,) and np.all(np.isfinite(x0)), "initial_state",
                initial_state, "4 finite numbers [x, y, z (m), psi (rad)]")
        self._state_index = self.DeclareContinuousState(BasicVector(x0))
        self._u_port = self.DeclareVectorInputPort("u_h", STATE_SIZE)
        self._state_port = self.DeclareStateOutputPort("state", self._state_index)
        self._velocity_port = self.DeclareVectorOutputPort(
            "velocity", STATE_SIZE, self._calc_velocity,
            prerequisites_of_calc={self.input_port_ticket(self._u_port.get_index())})
        self._pose_port = self.DeclareAbstractOutputPort(
            "pose", lambda: Value(RigidTransform()), self._calc_pose,
            prerequisites_of_calc={self.all_state_ticket()})

    def get_u_input_port(self):
        return self._u_port

    def get_state_output_port(self):
        return self._state_port

    def get_velocity_output_port(self):
        return self._velocity_port

    def get_pose_output_port(self):
        return self._pose_port

    def set_state(self, context, x_h) -> None:
        """Sets x_h = [p_WHt, ψ_Ht] in `context`."""
        context.SetContinuousState(np.asarray(x_h, dtype=float))

    def _u(self, context) -> np.ndarray:
        if not self._u_port.HasValue(context):
            return np.zeros(STATE_SIZE)
        return self._u_port.Eval(context)

    def DoCalcTimeDerivatives(self, context, derivatives):
        # (5): the derivative of x_h is the input, nothing else.
        derivatives.get_mutable_vector().SetFromVector(self._u(context))

    def _calc_velocity(self, context, output):
        output.SetFromVector(self._u(context))

    def _calc_pose(self, context, output):
        x = HumanState(context.get_continuous_state_vector().CopyToVector())
        output.set_value(RigidTransform(RotationMatrix.MakeZRotation(x.psi),
                                        [x.x, x.y, x.z]))
