"""A straightforward per-vehicle-loop implementation of the same control law.

Used as the baseline of ``make bench`` and, in the tests, as a second
implementation that the vectorized :class:`gcs.control.Controller` must agree
with. It reuses the vectorized controller's payload-level jets (one computation
per cycle, shared by all vehicles); every per-vehicle step — the link force,
the derivatives of the desired direction, u_par, u_perp, R_ic, thrust — is
written for one vehicle at a time in a Python loop, with plain numpy on
3-vectors, the way a first implementation of the paper usually looks.
"""

from __future__ import annotations

import numpy as np

from gcs import taylor
from gcs.control import Controller
from protocol.geometry import E3


class PerVehicleController:
    def __init__(self, system):
        self.system = system
        self._vectorized = Controller(system, feedforward="closed_loop")
        self.gains = system.controller_gains

    def update(self, t, state, reference):
        s, k = self.system, self.gains
        ctrl = self._vectorized
        _, _, mu_d_jet = ctrl.desired_link_jets(state, reference, 3)
        ff = ctrl.link_feedforward(reference)
        R0, W0 = state.R0, state.Omega0
        J0 = s.payload_inertia
        mu_list = []
        for i in range(s.n):
            qi = state.q[i]
            mu_list.append(np.dot(qi, mu_d_jet[0, i]) * qi)
        moment = np.zeros(3)
        for i in range(s.n):
            moment += np.cross(s.attach[i], R0.T @ mu_list[i])
        W0_dot = np.linalg.solve(J0, moment - np.cross(W0, J0 @ W0))
        rel_accel = sum(mu_list) / s.payload_mass
        attitude = np.zeros((s.n, 3, 3))
        thrust = np.zeros(s.n)
        body_rate = np.zeros((s.n, 3))
        for i in range(s.n):
            m, l = s.vehicle_mass[i], s.link_length[i]
            qi, wi = state.q[i], state.omega[i]
            rho = s.attach[i]
            mu_jet = mu_d_jet[:, i, :]
            qd_jet = -taylor.normalize(mu_jet)
            qd = qd_jet[0]
            qd_dot = qd_jet[1]
            qd_ddot = 2.0 * qd_jet[2]
            wd = np.cross(qd, qd_dot)
            wd_dot = np.cross(qd, qd_ddot)
            a = rel_accel + R0 @ np.cross(W0, np.cross(W0, rho)) + R0 @ np.cross(W0_dot, rho)
            u_par = mu_list[i] + m * l * np.dot(wi, wi) * qi + m * np.dot(qi, a) * qi
            e_q = np.cross(qd, qi)
            e_w = wi + np.cross(qi, np.cross(qi, wd))
            qi_dot = np.cross(wi, qi)
            inner = (-k.k_q * e_q - k.k_omega * e_w - np.dot(qi, wd) * qi_dot
                     - np.cross(qi, np.cross(qi, wd_dot)))
            u_perp = m * l * np.cross(qi, inner) - m * np.cross(qi, np.cross(qi, a))
            u = u_par + u_perp
            b3 = -u / np.linalg.norm(u)
            b2 = np.cross(b3, s.yaw_reference[i])
            b2 /= np.linalg.norm(b2)
            Rc = np.column_stack([np.cross(b2, b3), b2, b3])
            attitude[i] = Rc
            body_rate[i] = Rc.T @ (ff.attitude[i] @ ff.body_rate[i])
            thrust[i] = min(max(-np.dot(u, state.R[i] @ E3), 0.0), s.max_thrust[i])
        return attitude, body_rate, thrust
