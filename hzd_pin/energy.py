"""Energy accounting of one periodic step (paper Sect. 6.2.1, Fig. 12).

Over one step the robot's mechanical energy ``E = T + V`` changes by the work of the
actuators and of the ground, less what the rigid-ground impact takes:

    ``E(end) - E(start) = W_act+ + W_act- + W_ground - E_impact``          (balance)

and on a periodic orbit ``E(end) = E(start)`` (the landing map only shifts x and relabels the
legs), so the four terms sum to zero.  The terms:

* ``W_act+ >= 0`` -- positive actuator work, joint by joint (the numerator of the CoT, eq. 17);
* ``W_act- <= 0`` -- negative actuator work (the actuators braking: deceleration losses);
* ``W_ground`` -- work of the ground force on the stance foot, ``int F . v_foot dt`` with
  ``v_foot = (dx_dot, -dz_dot)`` (GAIT_FORMAT.md).  On compliant ground it is split into the
  *elastic* part (the law at zero deformation rate, ``F(dx, dz, 0, 0)``: a potential, so its
  work over a step that starts and ends undeformed is ~0) and the *damping* part
  ``W_damping = int (F - F_el) . v_foot dt <= 0``, the energy the ground dissipates.  On rigid
  ground the foot is pinned and ``W_ground = 0``;
* ``E_impact >= 0`` -- rigid ground: the kinetic energy the plastic landing impact removes,
  ``T(v-) - T(v+)`` (:func:`hzd_pin.transitions.inelastic_impact`); compliant ground: 0;
* ``E_takeoff`` -- the jump of E at take-off, ``E(flight start) - E(SSP end)``.  The take-off
  map keeps the CoM state and the angular momentum and puts the joints on the flight's
  virtual constraints: the joints jump unless the step is hybrid invariant.  On an optimized
  orbit hybrid invariance is a constraint and ``E_takeoff ~ 0``; off the orbit (a perturbed
  step of the reduced model) it is not, and the balance needs it:

    ``E(end) - E(start) = W_act+ + W_act- + W_ground - E_impact + E_takeoff``.

The integrals are composite Gauss-Legendre quadratures on the integrators' dense output
(the same nodes as the CoT, :func:`hzd_pin.gait_builder.phase_work`; the actuators' positive and negative
parts by :func:`hzd_pin.gait_builder.signed_parts`).  The residual of the
balance measures quadrature, integration and periodicity error together.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .gait_builder import QUADRATURE_ORDER, QUADRATURE_PANELS, gauss_legendre_nodes, phase_work
from .step import HybridRunner, StepResult
from .transitions import inelastic_impact

__all__ = ["EnergyBalance", "step_energy"]


@dataclass(frozen=True)
class EnergyBalance:
    """The terms of the balance over one step, J (see the module docstring)."""

    positive_actuator_J: float
    negative_actuator_J: float
    ground_work_J: float
    ground_damping_J: float  # <= 0: dissipated by the ground (compliant)
    ground_elastic_J: float  # ~0 over a step that starts and ends undeformed (compliant)
    impact_loss_J: float  # >= 0: kinetic energy lost in the landing impact (rigid)
    takeoff_jump_J: float  # E(flight start) - E(SSP end): ~0 on a hybrid-invariant orbit
    energy_change_J: float  # E(end of step, relabelled and shifted) - E(start)

    @property
    def residual_J(self) -> float:
        """``W_act+ + W_act- + W_ground - E_impact + E_takeoff - (E_end - E_start)``: zero up to numerics."""
        return (self.positive_actuator_J + self.negative_actuator_J + self.ground_work_J - self.impact_loss_J
                + self.takeoff_jump_J - self.energy_change_J)

    @property
    def dissipated_J(self) -> float:
        """Energy leaving the robot other than through the actuators: ground damping + impact."""
        return -self.ground_damping_J + self.impact_loss_J

    def to_dict(self) -> dict:
        return {**asdict(self), "residual_J": self.residual_J, "dissipated_J": self.dissipated_J}


def _ground_power(runner: HybridRunner, z) -> tuple[float, float]:
    """``(F . v_foot, F_el . v_foot)`` at one SSP state on compliant ground, W."""
    c = runner.ssp.contact(z, exact=True)
    dx, dz, dx_dot, dz_dot = c.deformation
    if dz <= 0.0:
        return 0.0, 0.0
    ground = runner.ground
    fx, fz = c.force
    fx_el, fz_el = ground.tangential(dx, dz, 0.0), ground.normal(dz, 0.0)
    return fx * dx_dot - fz * dz_dot, float(fx_el) * dx_dot - float(fz_el) * dz_dot


def step_energy(runner: HybridRunner, step: StepResult, panels: int = QUADRATURE_PANELS,
                points: int = QUADRATURE_ORDER, actuator_work: tuple[float, float] | None = None) -> EnergyBalance:
    """The energy balance of one step of ``runner`` (a :class:`~hzd_pin.step.HybridRunner`).
    ``actuator_work``: ``(W+, W-)`` of the step when already integrated on the same nodes
    (:func:`hzd_pin.gait_builder.cost_of_transport`), else computed here."""
    robot = runner.robot
    if actuator_work is None:
        ssp = phase_work(runner, runner.ssp, step.sol_ssp, step.t_ssp, panels, points)
        flight = phase_work(runner, runner.flight, step.sol_flight, step.t_flight, panels, points)
        actuator_work = (ssp[0] + flight[0], ssp[1] + flight[1])
    ground_work = damping = elastic = impact = 0.0
    if runner.kind == "compliant":
        times, weights = gauss_legendre_nodes(step.t_ssp, panels, points)
        power = np.array([_ground_power(runner, step.sol_ssp(t)[:runner.ssp.dim]) for t in times])
        ground_work, elastic = float(weights @ power[:, 0]), float(weights @ power[:, 1])
        damping = ground_work - elastic
    start = runner.ssp.full_state(step.z_ssp_plus, exact=True)
    takeoff = [phase.full_state(z, exact=True) for phase, z in ((runner.ssp, step.z_ssp_minus),
                                                                (runner.flight, step.z_flight_plus))]
    jump = robot.energy(takeoff[1].q, takeoff[1].v) - robot.energy(takeoff[0].q, takeoff[0].v)
    end = runner.flight.full_state(step.z_flight_minus, exact=True)
    q_end, v_end = end.q, end.v
    if runner.kind == "rigid":
        v_plus, _ = inelastic_impact(robot, q_end, v_end, runner.flight.swing_foot)
        impact = robot.kinetic_energy(q_end, v_end) - robot.kinetic_energy(q_end, v_plus)
        v_end = v_plus
    # the energy is invariant under the relabelling and the shift in x: compare E directly
    change = robot.energy(q_end, v_end) - robot.energy(start.q, start.v)
    return EnergyBalance(actuator_work[0], actuator_work[1], ground_work, damping, elastic, impact, jump, change)
