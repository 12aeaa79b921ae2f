"""Integral action on the payload position, for vehicles whose thrust is not what the model says.

The paper's payload law (Fd) is a PD: a constant force it does not model leaves a constant
position error, ``m0 k_x0 e = F``. On the real firmwares it showed as a steady offset: 0.13 m on
three ArduCopters (k_x0 1), 4 cm on three PX4s (k_x0 2; docs/ground_controller_on_autopilots.md).
A fraction of a degree of attitude-estimate bias, a degree of heading error (it turns each
vehicle's sideways pull on its link) or a per cent of thrust mismatch between vehicles is enough,
and every real vehicle has all three. Our emulated autopilots, whose attitude is the truth, have none.
The field's answer is an integrator (ArduCopter's PSC_*_I, PX4's MPC_*_VEL_I); here it acts
through the reference: the law tracks ``x0d - (k_i0 / k_x0) integral(e)``, which adds
``-m0 k_i0 integral(e)`` to (Fd) and leaves the rest of the law, its feed-forward and its
exact derivatives untouched (they depend on the reference's derivatives, not on its position).

The gain may differ per axis (``k_i0 = [north, east, down]``). Once three ArduCopters' tilt bias was
removed (docs/ground_controller_on_autopilots.md) what was left was vertical: the payload hung 1.7 cm
low, a thrust shortfall of a fraction of a per cent (one candidate: ArduCopter hands its motors a
PWM truncated to the microsecond, ``AP_MotorsMulticopter::output_to_pwm`` returning a float as
``int16_t``). Integrated on the vertical alone it goes (1.6 cm RMS, from 2.3); integrated on every axis
too (0.3), the slow horizontal loop's third pole swung the payload by 2 cm (3.2 cm RMS).

The closed loop of the payload position is then ``s^3 + k_v0 s^2 + k_x0 s + k_i0``, stable for
``k_i0 < k_v0 k_x0`` (Routh); the system description checks that. The shift is held to
``LIMIT_M`` so that a long transient (take-off, a gust of lost samples) cannot wind it up.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

LIMIT_M = 0.3  # largest reference shift, m: twice the offset seen on the real ArduCopters
# Integrate only while the error is this small (conditional integration, the usual anti-windup):
# the take-off from rest under a reference already moving at 1.5 m/s is an error of 1.5 m for a
# few seconds, which is the PD's to remove; integrated, it overshoots for the rest of the flight.
INTEGRATE_WITHIN_M = 0.25
CLIP_M = 0.05


class PositionIntegral:
    """The payload position error integrated over the flight, as a shift of the reference."""

    def __init__(self, k_x0: float, k_i0):
        """``k_i0``: one gain for every axis, or three (north, east, down)."""
        self.ratio = np.broadcast_to(np.asarray(k_i0, dtype=float), (3,)) / k_x0
        self.shift = np.zeros(3)  # m, NED: subtracted from the reference position

    @property
    def active(self) -> bool:
        return bool(self.ratio.any())

    def update(self, error: np.ndarray, dt: float) -> None:
        """Integrate the payload position error ``x0 - x0d`` (m, NED) over ``dt`` s."""
        error = np.asarray(error, dtype=float)
        size = float(np.linalg.norm(error))
        if size > INTEGRATE_WITHIN_M:
            return
        if size > CLIP_M:
            error = error * (CLIP_M / size)
        shift = self.shift + self.ratio * dt * error
        size = float(np.linalg.norm(shift))
        self.shift = shift if size <= LIMIT_M else shift * (LIMIT_M / size)

    def apply(self, reference):
        """``reference`` with its position shifted (its Taylor jet's constant term too)."""
        if not self.shift.any():
            return reference
        jet = reference.position_jet.copy()
        jet[0] = jet[0] - self.shift
        return replace(reference, position=reference.position - self.shift, position_jet=jet)
