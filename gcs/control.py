"""The paper's geometric controller for n quadrotors carrying a rigid payload on links.

One call of :meth:`Controller.update` computes, vectorized over vehicles:

1. the desired payload force and moment ``F_d, M_d`` (Fd), (Md);
2. their minimum-norm allocation ``mu_id`` through the pseudo-inverse of the
   constant matrix ``P`` (muid), computed once;
3. the link forces ``mu_i = q_i q_i^T mu_id`` (mui) and desired link directions
   ``q_id = -mu_id / |mu_id|`` (qid);
4. the parallel and normal thrust components ``u_i^par`` (uip) and
   ``u_i^perp`` (uiperp) with the attachment-point accelerations ``a_i`` (ai);
5. the vehicles' commanded attitudes ``R_ic`` (b3i and b1_i), body rates
   ``Omega_ic`` and thrusts ``f_i = -u_i . R_i e3`` (fi).

Derivatives of the desired link directions. The paper uses ``omega_id = q_id x
dq_id/dt`` and its rate. ``q_id`` depends on the state through the feedback
terms, so differencing it from one cycle to the next amplifies noise. Here they
are taken *along the reference* (``feedforward="reference"``): the reference
fixes, through the same equations with zero tracking error, a desired link
direction ``q_id*(t)`` and vehicle attitude ``R_ic*(t)`` that depend on time
only; their derivatives are computed exactly by Taylor-mode differentiation
(:mod:`gcs.taylor`). At convergence ``q_id = q_id*`` and ``R_ic = R_ic*``, so
these are the paper's terms exactly; away from it they differ by terms that
vanish with the tracking error. ``feedforward="zero"`` sets ``omega_id,
domega_id/dt`` and ``Omega_ic`` to zero instead, for comparison.

The vehicles' angular accelerations ``dOmega_ic/dt`` are not produced: a
MAVLink attitude target carries attitude, body rate and thrust only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from protocol.geometry import E3, cross, hat, project_tangent
from protocol.state import SystemState
from protocol.system import ControllerGains, System

from . import control_kernel, taylor
from .trajectory import Hover, ReferenceSample

Feedforward = Literal["closed_loop", "reference", "zero"]
Backend = Literal["compiled", "numpy"]


class ControlError(RuntimeError):
    """The controller cannot produce a valid command (e.g. a zero desired thrust direction)."""


@dataclass(frozen=True, slots=True)
class Commands:
    """Output of one control cycle.

    Attributes (n vehicles; NED unless noted)
    ----------
    attitude : (n, 3, 3), commanded attitudes R_ic, body FRD to NED
    body_rate : (n, 3), rad/s, commanded body rates Omega_ic (body frame of R_ic)
    thrust : (n,), N, thrust to apply, within [0, max_thrust]
    thrust_demand : (n,), N, ``f_i = -u_i . R_i e3`` before the limits
    thrust_saturated : (n,), bool, demand outside [0, max_thrust]
    force : (n, 3), N, ideal control force u_i of the simplified model
    F_d : (3,), N, desired resultant force on the payload
    M_d : (3,), N·m, desired moment on the payload, payload body frame
    mu_d : (n, 3), N, desired link forces on the payload mu_id
    q_d : (n, 3), desired link directions q_id
    omega_d : (n, 3), rad/s, desired link angular velocities used
    tension_d : (n,), N, commanded tension along the actual link, ``-q_i . mu_id``
    tension_not_positive : (n,), bool, ``tension_d <= 0`` (a cable would go slack)
    payload_jets : (x0, v0, R0, Omega0) Taylor coefficients of the payload state along the
        controller's closed-loop model, shapes (K, 3), (K, 3), (K, 3, 3), (K, 3); K = 3 with
        closed-loop feed-forward, else 1 (what delay compensation predicts with)
    link_accel : (n, 3), rad/s², the closed-loop link angular accelerations domega_i/dt (dotwif)
    """

    attitude: np.ndarray
    body_rate: np.ndarray
    thrust: np.ndarray
    thrust_demand: np.ndarray
    thrust_saturated: np.ndarray
    force: np.ndarray
    F_d: np.ndarray
    M_d: np.ndarray
    mu_d: np.ndarray
    q_d: np.ndarray
    omega_d: np.ndarray
    tension_d: np.ndarray
    tension_not_positive: np.ndarray
    payload_jets: tuple
    link_accel: np.ndarray


@dataclass(frozen=True, slots=True)
class LinkFeedforward:
    """Feed-forward along the reference: link directions and vehicle attitudes as functions of t.

    Attributes
    ----------
    q_d : (n, 3), q_id*(t)
    omega_d : (n, 3), rad/s, ``q_id* x dq_id*/dt``
    omega_d_dot : (n, 3), rad/s², ``q_id* x d²q_id*/dt²``
    attitude : (n, 3, 3), R_ic*(t)
    body_rate : (n, 3), rad/s, ``vee(R_ic*^T dR_ic*/dt)``
    """

    q_d: np.ndarray
    omega_d: np.ndarray
    omega_d_dot: np.ndarray
    attitude: np.ndarray
    body_rate: np.ndarray


# Jet length of the link-level feed-forward: q_id* to its third derivative, which
# the vehicle body rate needs (u_i* contains d²x_i*/dt², its rate the third).
_LINK_JET = 4


class Controller:
    """The paper's controller for one system; holds only constants.

    Parameters
    ----------
    system : System
    gains : ControllerGains, optional
        defaults to the gains of the system description.
    feedforward : "closed_loop", "reference" or "zero"
        how the derivatives of ``q_id`` and ``R_ic`` are obtained (module docstring).
    backend : "compiled" or "numpy"
        "compiled" (default) runs :mod:`gcs.control_kernel`, the same law in machine code;
        "numpy" runs the methods below, the readable reference the kernel is tested against.
    """

    def __init__(self, system: System, gains: ControllerGains | None = None, feedforward: Feedforward = "closed_loop",
                 backend: Backend = "compiled"):
        if feedforward not in ("closed_loop", "reference", "zero"):
            raise ValueError(f"feedforward must be 'closed_loop', 'reference' or 'zero', got {feedforward!r}")
        if backend not in ("compiled", "numpy"):
            raise ValueError(f"backend must be 'compiled' or 'numpy', got {backend!r}")
        self.system = system
        self.gains = gains if gains is not None else system.controller_gains
        # The link gains per vehicle, by the autopilot that flies it (ControllerGains.link_gains).
        per_vehicle = np.array([self.gains.link_gains_for(profile) for profile in system.autopilots], dtype=float)
        self.k_q, self.k_omega = per_vehicle[:, 0].copy(), per_vehicle[:, 1].copy()
        self.feedforward = feedforward
        self.backend = backend
        p = system.allocation
        # Minimum-norm allocation P^T (P P^T)^-1, computed once (P is constant). The allocation is
        # mu_body = pinv [F; M] + bias; the bias is zero unless vehicles are lost (degraded()).
        self._allocation_pinv = minimum_norm_pinv(p)
        self.lost: tuple = ()
        self._hover_share = np.zeros((0, 3))  # lost links' default force (degraded())
        self._hover_bias = np.zeros(3 * system.n)
        self._inertia_inv = np.linalg.inv(system.payload_inertia)
        self._ml = system.vehicle_mass * system.link_length
        if backend == "compiled":
            self._kernel = _CompiledLaw(self)
            # Compile (or load from numba's cache) now, not in the first cycle of a flight.
            hover = Hover(position=(0.0, 0.0, -1.0)).at(0.0)
            try:
                self.update(0.0, self.reference_state(hover), hover)
            except ControlError:
                pass  # compiled all the same; a degenerate system is reported where it is flown

    def degraded(self, lost: list[int]) -> "Controller":
        """This controller for the vehicles left when those at indices ``lost`` no longer obey.

        A lost vehicle's link still hangs on the payload (its autopilot's failsafe flies
        it), so its force on the payload is taken as given: by default its share of a
        hover, ``pinv [-m0 g e3; 0]`` in the payload frame, or what
        ``update(..., lost_link_forces=...)`` is given (an estimate, say). ``F_d, M_d``
        less that are allocated over the others by the minimum-norm least-squares
        pseudo-inverse of their columns of P. With rank < 6 (three vehicles less one)
        the wrench component they cannot produce, the payload's rotation about the
        line through their attachment points, is left out instead of being asked of
        them. Commands computed for a lost vehicle are meaningless and must not be sent.
        """
        s = self.system
        lost = sorted(set(int(i) for i in lost) | set(self.lost))
        if not lost or any(not 0 <= i < s.n for i in lost):
            raise ValueError(f"lost must name vehicles among 0..{s.n - 1}, got {lost}")
        p = s.allocation
        full_pinv = minimum_norm_pinv(p)
        keep = np.ones(3 * s.n, dtype=bool)
        for i in lost:
            keep[3 * i:3 * i + 3] = False
        other = Controller.__new__(Controller)
        other.__dict__.update({k: v for k, v in self.__dict__.items() if k != "_kernel"})
        other.lost = tuple(lost)
        other._allocation_pinv = np.zeros_like(full_pinv)
        other._allocation_pinv[keep] = np.linalg.pinv(p[:, keep], rcond=1e-9)
        hover_share = (full_pinv @ np.concatenate([-s.payload_mass * s.gravity * E3, np.zeros(3)])).reshape(s.n, 3)
        other._hover_share = hover_share[lost]
        other._hover_bias = other.allocation_bias(other._hover_share)
        if self.backend == "compiled":
            other._kernel = _CompiledLaw(other)
        return other

    def lost_link_forces(self) -> np.ndarray:
        """Default forces (len(lost), 3) N, payload frame, of the lost vehicles' links: their hover share."""
        return self._hover_share.copy()

    def allocation_bias(self, lost_link_forces: np.ndarray | None) -> np.ndarray:
        """The allocation's constant part (3n,) when the lost links exert ``lost_link_forces``
        (len(lost), 3) N in the payload frame: ``mu_body = pinv_rest ([F; M] - P given) + given``."""
        if not self.lost or lost_link_forces is None:
            return self._hover_bias
        forces = np.asarray(lost_link_forces, dtype=float)
        if forces.shape != (len(self.lost), 3) or not np.all(np.isfinite(forces)):
            raise ControlError(f"lost_link_forces must be finite, shape {(len(self.lost), 3)}; got {forces.shape}")
        given = np.zeros((self.system.n, 3))
        given[list(self.lost)] = forces
        given = given.ravel()
        return given - self._allocation_pinv @ (self.system.allocation @ given)

    def _internal_bias(self, internal_forces: np.ndarray) -> np.ndarray:
        """``internal_forces`` as an allocation bias (3n,), checked: finite, shaped (n, 3), and exerting no
        force or moment on the payload (else they would move it, which is the wrench's job)."""
        forces = np.asarray(internal_forces, dtype=float)
        if forces.shape != (self.system.n, 3) or not np.all(np.isfinite(forces)):
            raise ControlError(f"internal_forces must be finite, shape {(self.system.n, 3)}; got {forces.shape}")
        bias = forces.ravel()
        wrench = self.system.allocation @ bias
        if np.abs(wrench).max() > 1e-6 * max(1.0, np.abs(bias).max()):
            raise ControlError(f"internal_forces exert a wrench {np.round(wrench, 6)} on the payload: "
                               "not in the null space of P")
        return bias

    # -- feed-forward along the reference -------------------------------------------

    def link_feedforward(self, reference: ReferenceSample) -> LinkFeedforward:
        """Desired link directions and vehicle attitudes along the reference, with exact rates."""
        if self.backend == "compiled":
            return self._kernel.link_feedforward(reference)
        s = self.system
        n = s.n
        L = _LINK_JET
        g_e3 = s.gravity * E3
        pos = reference.position_jet
        att = reference.attitude_jet
        omega = reference.angular_velocity_jet[:L + 1]
        J0 = s.payload_inertia
        # Zero-error force and moment: F = m0 (xdd0d - g e3), M = W x J0 W + J0 dW/dt.
        force = s.payload_mass * taylor.derivative(taylor.derivative(pos))[:L]
        force[0] -= s.payload_mass * g_e3
        j_omega = np.einsum("ab,kb->ka", J0, omega)
        moment = taylor.cross(omega, j_omega)[:L] + np.einsum("ab,kb->ka", J0, taylor.derivative(omega))[:L]
        wrench = np.concatenate([taylor.contract("ba,b->a", att, force), moment], axis=1)
        mu_body = np.einsum("ij,kj->ki", self._allocation_pinv, wrench)
        mu_body[0] += self._hover_bias
        mu_body = mu_body.reshape(L, n, 3)
        mu = taylor.contract("ab,nb->na", att, mu_body)
        q = -taylor.normalize(mu)
        q_dot = taylor.derivative(q)
        q_ddot = taylor.derivative(q_dot)
        # Vehicle positions x_i* = x0d + R0d rho_i - l_i q_i*, and u_i* = m_i (xdd_i* - g e3) + mu_i*.
        x = pos[:L, None, :] + np.einsum("kab,nb->kna", att[:L], s.attach) - s.link_length[:, None] * q
        u = s.vehicle_mass[:, None] * taylor.derivative(taylor.derivative(x)) + mu[:2]
        u[0] -= s.vehicle_mass[:, None] * g_e3
        attitude, body_rate = _attitude_and_rate_from_thrust(u[0], u[1], s.yaw_reference)
        return LinkFeedforward(
            q_d=q[0],
            omega_d=cross(q[0], q_dot[0]),
            omega_d_dot=cross(q[0], q_ddot[0]),
            attitude=attitude,
            body_rate=body_rate,
        )

    def reference_state(self, reference: ReferenceSample) -> SystemState:
        """The state that tracks ``reference`` exactly at its time: payload on it, links at
        ``q_id*``, vehicles at ``R_ic*``, every rate matching."""
        ff = self.link_feedforward(reference)
        return SystemState(
            x0=reference.position, v0=reference.velocity, R0=reference.attitude,
            Omega0=reference.angular_velocity, q=ff.q_d, omega=ff.omega_d, R=ff.attitude, Omega=ff.body_rate,
        )

    # -- desired link forces along the closed-loop flow ----------------------------

    def _desired_link_forces(self, x0, v0, R0, W0, reference: ReferenceSample, bias: np.ndarray):
        """Jets of ``F_d`` (Fd), ``M_d`` (Md) and ``mu_id`` (muid) from jets of the payload state.

        All state jets have the same length L (1 = plain values); shapes (L, 3),
        (L, 3, 3). Returns ``F_d (L, 3)``, ``M_d (L, 3)``, ``mu_d (L, n, 3)``.
        """
        s, k = self.system, self.gains
        L = x0.shape[0]
        J0 = s.payload_inertia
        pos = reference.position_jet
        att = reference.attitude_jet[:L]
        vel = taylor.derivative(pos)
        acc = taylor.derivative(vel)[:L]
        w_d = reference.angular_velocity_jet[:L + 1]
        F_d = s.payload_mass * (-k.k_x0 * (x0 - pos[:L]) - k.k_v0 * (v0 - vel[:L]) + acc)
        F_d[0] -= s.payload_mass * s.gravity * E3
        rel = taylor.contract("ba,bc->ac", R0, att)  # R0^T R0d
        skew = rel - np.swapaxes(rel, -1, -2)
        e_R0 = -0.5 * np.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], axis=-1)
        W_d = taylor.contract("ab,b->a", rel, w_d[:L])  # R0^T R0d Omega0d
        W_d_dot = taylor.contract("ab,b->a", rel, taylor.derivative(w_d))
        M_d = (
            -k.k_R0 * e_R0
            - k.k_Omega0 * (W0 - W_d)
            + taylor.cross(W_d, W_d @ J0.T)
            + W_d_dot @ J0.T
        )
        wrench = np.concatenate([taylor.contract("ba,b->a", R0, F_d), M_d], axis=-1)
        mu_body = wrench @ self._allocation_pinv.T
        mu_body[0] += bias
        mu_body = mu_body.reshape(L, s.n, 3)
        mu_d = taylor.contract("ab,nb->na", R0, mu_body)
        return F_d, M_d, mu_d

    def _payload_response(self, mu, R0, W0):
        """Payload accelerations (ddotx0s), (dotW0s) under link forces ``mu``; jets of equal length.

        Returns ``xdd0 - g e3`` (L, 3) and ``dOmega0/dt`` (L, 3).
        """
        s = self.system
        J0 = s.payload_inertia
        body = taylor.contract("ba,nb->na", R0, mu)  # R0^T mu_j
        moment = np.einsum("nab,knb->ka", s.attach_hat, body)
        W0_dot = (moment - taylor.cross(W0, W0 @ J0.T)) @ self._inertia_inv.T
        return mu.sum(axis=1) / s.payload_mass, W0_dot

    def desired_link_jets(self, state: SystemState, reference: ReferenceSample, length: int = 3,
                          bias: np.ndarray | None = None):
        """``F_d, M_d, mu_id`` and their time derivatives along the closed loop, as jets."""
        return self._closed_loop_jets(state, reference, length, bias)[:3]

    def _closed_loop_jets(self, state: SystemState, reference: ReferenceSample, length: int,
                          bias: np.ndarray | None):
        """Jets of ``F_d, M_d, mu_id`` and the payload state's Taylor coefficients ``(x, v, R, W)``.

        The payload's own accelerations follow from the link forces in closed form
        (ddotx0s), (dotW0s), so the Taylor coefficients of the state are built order
        by order: each pass differentiates ``mu_id`` once more (the Taylor-series
        method for ODEs). ``length = 3`` gives ``mu_id`` and its first two
        derivatives, which is what ``omega_id`` and its rate need.
        """
        # Taylor coefficients of the payload state, filled one order per pass.
        x = np.zeros((length, 3))
        v = np.zeros((length, 3))
        R = np.zeros((length, 3, 3))
        W = np.zeros((length, 3))
        x[0], v[0], R[0], W[0] = state.x0, state.v0, state.R0, state.Omega0
        q_jet = np.stack([state.q, cross(state.omega, state.q)])  # q, dq/dt (parallel part of omega drops out)
        for L in range(1, length + 1):
            F_d, M_d, mu_d = self._desired_link_forces(x[:L], v[:L], R[:L], W[:L], reference,
                                                       self._hover_bias if bias is None else bias)
            if L == length:
                return F_d, M_d, mu_d, (x, v, R, W)
            qj = q_jet[:L]
            mu = taylor.multiply(taylor.dot(qj, mu_d)[..., None], qj)  # (mui)
            lin, ang = self._payload_response(mu, R[:L], W[:L])
            # Next Taylor coefficient of each state: c_L = (coefficient L-1 of its rate) / L.
            x[L] = v[L - 1] / L
            v[L] = (lin[L - 1] + (self.system.gravity * E3 if L == 1 else 0.0)) / L
            R[L] = taylor.contract("ab,bc->ac", R[:L], hat(W[:L]))[L - 1] / L
            W[L] = ang[L - 1] / L
        raise AssertionError("unreachable")

    # -- the control law -----------------------------------------------------------

    def update(self, t: float, state: SystemState, reference: ReferenceSample,
               feedforward: LinkFeedforward | None = None, lost_link_forces: np.ndarray | None = None,
               internal_forces: np.ndarray | None = None) -> Commands:
        """Commands for ``state`` at time ``t`` (s) tracking ``reference`` (sampled at t).

        ``feedforward`` may be ``self.link_feedforward(reference)`` computed ahead
        of time (it depends on the reference only); it is computed here otherwise.
        ``lost_link_forces`` (len(lost), 3) N, payload frame: what the links of lost
        vehicles exert, for a :meth:`degraded` controller (default: their hover share).
        ``internal_forces`` (n, 3) N, payload frame, in the null space of P: added to the
        allocation, they change how the links share the payload's wrench and not the wrench
        (:mod:`gcs.internal_forces`). Their rate is not in the feed-forward: keep them slow.

        Raises
        ------
        ControlError
            if the desired thrust of a vehicle vanishes (its attitude is then undefined)
            or a command is not finite.
        """
        bias = self.allocation_bias(lost_link_forces)
        if internal_forces is not None:
            bias = bias + self._internal_bias(internal_forces)
        if self.backend == "compiled":
            return self._kernel.update(t, state, reference, feedforward, bias)
        s = self.system
        m, ml = s.vehicle_mass, self._ml
        R0, W0 = state.R0, state.Omega0
        q = state.q
        # Only the part of a measured link rate normal to the link moves it (the plant does the same).
        omega = project_tangent(q, state.omega)

        length = 3 if self.feedforward == "closed_loop" else 1
        F_d_jet, M_d_jet, mu_d_jet, payload_jets = self._closed_loop_jets(state, reference, length, bias)
        F_d, M_d, mu_d = F_d_jet[0], M_d_jet[0], mu_d_jet[0]
        q_d_jet = -taylor.normalize(mu_d_jet)
        q_d = q_d_jet[0]
        mu_along = np.einsum("ij,ij->i", q, mu_d)
        mu = mu_along[:, None] * q  # (mui)

        # (ai): attachment-point accelerations the link forces mu produce.
        rel_accel, W0_dot = self._payload_response(mu[None], R0[None], W0[None])
        a = (
            rel_accel[0]
            + cross(W0, cross(W0, s.attach)) @ R0.T
            + cross(W0_dot[0], s.attach) @ R0.T  # -R0 hat(rho_i) dW0
        )

        # (uip): parallel component.
        w2 = np.einsum("ij,ij->i", omega, omega)
        qa = np.einsum("ij,ij->i", q, a)
        u_par = mu + (ml * w2 + m * qa)[:, None] * q

        # (uiperp): normal component, with omega_id = q_id x dq_id/dt and its rate.
        ff = None
        if self.feedforward != "zero":
            ff = feedforward if feedforward is not None else self.link_feedforward(reference)
        if self.feedforward == "closed_loop":
            q_d_dot = taylor.derivative(q_d_jet)
            omega_d = cross(q_d, q_d_dot[0])
            omega_d_dot = cross(q_d, taylor.derivative(q_d_dot)[0])
        elif self.feedforward == "reference":
            omega_d, omega_d_dot = ff.omega_d, ff.omega_d_dot
        else:
            omega_d = omega_d_dot = np.zeros((s.n, 3))
        q_dot = cross(omega, q)
        e_q = cross(q_d, q)
        q_omega_d = np.einsum("ij,ij->i", q, omega_d)
        e_omega = omega - omega_d + q_omega_d[:, None] * q  # omega + hat(q)^2 omega_d
        # hat(q)^2 x = q (q.x) - x
        proj_dot = np.einsum("ij,ij->i", q, omega_d_dot)[:, None] * q - omega_d_dot
        inner = -self.k_q[:, None] * e_q - self.k_omega[:, None] * e_omega - q_omega_d[:, None] * q_dot - proj_dot
        link_accel = project_tangent(q, inner)  # the closed-loop domega_i/dt (dotwif), for prediction
        u_perp = ml[:, None] * cross(q, inner) + m[:, None] * (a - qa[:, None] * q)
        u = u_par + u_perp

        # (b3i), R_ic, (fi).
        attitude = _attitude_from_thrust(u, s.yaw_reference)
        if ff is not None:
            # Body rate of R_ic* expressed in the body frame of R_ic (they coincide at convergence).
            spatial = np.einsum("nab,nb->na", ff.attitude, ff.body_rate)
            body_rate = np.einsum("nba,nb->na", attitude, spatial)
        else:
            body_rate = np.zeros((s.n, 3))
        thrust_demand = -np.einsum("ij,ij->i", u, state.R[:, :, 2])
        thrust = np.clip(thrust_demand, 0.0, s.max_thrust)
        tension_d = -mu_along
        if not (np.all(np.isfinite(attitude)) and np.all(np.isfinite(body_rate)) and np.all(np.isfinite(thrust))):
            raise ControlError(f"non-finite command at t={t:.4f} s (state or reference out of range)")
        return Commands(
            attitude=attitude,
            body_rate=body_rate,
            thrust=thrust,
            thrust_demand=thrust_demand,
            thrust_saturated=(thrust_demand < 0.0) | (thrust_demand > s.max_thrust),
            force=u,
            F_d=F_d,
            M_d=M_d,
            mu_d=mu_d,
            q_d=q_d,
            omega_d=omega_d,
            tension_d=tension_d,
            tension_not_positive=tension_d <= 0.0,
            payload_jets=payload_jets,
            link_accel=link_accel,
        )


class _CompiledLaw:
    """Calls :mod:`gcs.control_kernel` with a controller's constants; compiles (or loads) it at once.

    Inputs are made C-contiguous float64 so that one compiled signature serves every call:
    a new layout would mean a new compilation, seconds long, in the middle of a flight.
    """

    _MESSAGES = {
        control_kernel.THRUST_VANISHED: "desired thrust vector vanished; the commanded attitude is undefined",
        control_kernel.THRUST_PARALLEL_B1: "thrust direction parallel to the yaw reference b1; choose another b1",
    }

    def __init__(self, controller: "Controller"):
        s, k = controller.system, controller.gains
        c = np.ascontiguousarray
        self._mode = {"closed_loop": control_kernel.CLOSED_LOOP, "reference": control_kernel.REFERENCE,
                      "zero": control_kernel.ZERO}[controller.feedforward]
        self._payload = (float(s.payload_mass), float(s.gravity), c(s.payload_inertia, dtype=float))
        self._inertia_inv = c(controller._inertia_inv, dtype=float)
        self._pinv = c(controller._allocation_pinv, dtype=float)
        self._hover_bias = c(controller._hover_bias, dtype=float)
        self._attach = c(s.attach, dtype=float)
        self._vehicles = (c(s.vehicle_mass, dtype=float), c(s.link_length, dtype=float),
                          c(s.yaw_reference, dtype=float))
        self._max_thrust = c(np.broadcast_to(s.max_thrust, (s.n,)), dtype=float)
        self._gains = (*(float(g) for g in (k.k_x0, k.k_v0, k.k_R0, k.k_Omega0)),
                       c(controller.k_q, dtype=float), c(controller.k_omega, dtype=float))
        self._zeros = np.zeros((s.n, 3))
        self._zeros_attitude = np.zeros((s.n, 3, 3))

    def _reference(self, reference: ReferenceSample):
        c = np.ascontiguousarray
        return (c(reference.position_jet, dtype=float), c(reference.attitude_jet, dtype=float),
                c(reference.angular_velocity_jet, dtype=float))

    def _check(self, status: int, t: float | None) -> None:
        if status == control_kernel.OK:
            return
        if status == control_kernel.NOT_FINITE:
            raise ControlError(f"non-finite command at t={t:.4f} s (state or reference out of range)")
        raise ControlError(self._MESSAGES[status])

    def link_feedforward(self, reference: ReferenceSample) -> LinkFeedforward:
        m0, g, J0 = self._payload
        status, q_d, omega_d, omega_d_dot, attitude, body_rate = control_kernel.link_feedforward(
            *self._reference(reference), m0, g, J0, self._pinv, self._hover_bias, self._attach, *self._vehicles)
        self._check(status, reference.t)
        return LinkFeedforward(q_d=q_d, omega_d=omega_d, omega_d_dot=omega_d_dot, attitude=attitude,
                               body_rate=body_rate)

    def update(self, t: float, state: SystemState, reference: ReferenceSample,
               feedforward: LinkFeedforward | None, bias: np.ndarray) -> Commands:
        c = np.ascontiguousarray
        if self._mode == control_kernel.ZERO:
            ff = (self._zeros, self._zeros, self._zeros_attitude, self._zeros)
        else:
            if feedforward is None:
                feedforward = self.link_feedforward(reference)
            ff = (c(feedforward.omega_d, dtype=float), c(feedforward.omega_d_dot, dtype=float),
                  c(feedforward.attitude, dtype=float), c(feedforward.body_rate, dtype=float))
        m0, g, J0 = self._payload
        out = control_kernel.update(
            self._mode, c(state.x0, dtype=float), c(state.v0, dtype=float), c(state.R0, dtype=float),
            c(state.Omega0, dtype=float), c(state.q, dtype=float), c(state.omega, dtype=float),
            c(state.R, dtype=float), *self._reference(reference), *ff,
            m0, g, J0, self._inertia_inv, self._pinv, c(bias, dtype=float), self._attach, *self._vehicles,
            self._max_thrust,
            *self._gains)
        self._check(out[0], t)
        return Commands(*out[1:14], payload_jets=out[14:18], link_accel=out[18])


def minimum_norm_pinv(p: np.ndarray) -> np.ndarray:
    """``P^T (P P^T)^-1``: the minimum-norm allocation (muid) for a full-rank P."""
    return p.T @ np.linalg.inv(p @ p.T)


def _attitude_from_thrust(u: np.ndarray, b1: np.ndarray) -> np.ndarray:
    """``R_c = [b2 x b3, b2, b3]`` with ``b3 = -u/|u|``, ``b2 = b3 x b1 / |b3 x b1|`` (paper, after (b3i))."""
    norm = np.linalg.norm(u, axis=1)
    if np.any(norm < 1e-9):
        raise ControlError("desired thrust vector vanished; the commanded attitude is undefined")
    b3 = -u / norm[:, None]
    b2 = cross(b3, b1)
    b2_norm = np.linalg.norm(b2, axis=1)
    if np.any(b2_norm < 1e-6):
        raise ControlError("thrust direction parallel to the yaw reference b1; choose another b1")
    b2 = b2 / b2_norm[:, None]
    return np.stack([cross(b2, b3), b2, b3], axis=-1)


def _attitude_and_rate_from_thrust(u: np.ndarray, u_dot: np.ndarray, b1: np.ndarray):
    """``R_c`` of :func:`_attitude_from_thrust` and its body rate ``vee(R_c^T dR_c/dt)`` for a constant ``b1``.

    With ``R_c = [c1, c2, b3]``: ``db3/dt = -(I - b3 b3^T) du/dt / |u|``, and the
    body rate is ``(-c2 . db3, c1 . db3, -c1 . (db3 x b1) / |b3 x b1|)``.
    """
    attitude = _attitude_from_thrust(u, b1)
    c1, c2, b3 = attitude[:, :, 0], attitude[:, :, 1], attitude[:, :, 2]
    b3_dot = -project_tangent(b3, u_dot) / np.linalg.norm(u, axis=1)[:, None]
    lever = np.linalg.norm(cross(b3, b1), axis=1)
    rate = np.stack(
        [
            -np.einsum("ij,ij->i", c2, b3_dot),
            np.einsum("ij,ij->i", c1, b3_dot),
            -np.einsum("ij,ij->i", c1, cross(b3_dot, b1)) / lever,
        ],
        axis=-1,
    )
    return attitude, rate
