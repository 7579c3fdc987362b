"""Front dog clutch and its speed synchronisation (thesis §3.3.3).

A dog clutch has no friction surfaces to slip: its teeth can only move in once
the inverter has brought the free front rotor to the axle's speed, and they
take time to travel either way.

    CLOSED --open--> DISENGAGING --disengage_time_s--> OPEN
    OPEN --close or sync request--> SYNCHRONISING
    SYNCHRONISING --slip < sync_tolerance_rad_s for sync_settle_time_s, close--> ENGAGING
    ENGAGING --engage_time_s--> CLOSED

A close withdrawn while disengaging leaves the clutch CLOSED; an open while
engaging, or while synchronising without a sync request, leaves it OPEN.

A step needs the clutch twice, so it is two functions. ``transition`` runs
first, on the speeds at the start of the step, because the torque actuation
must know whether torque may pass. ``free_rotor`` runs once the vehicle speed
at the end of the step is known, because a synchronising rotor is steered
towards that speed. Both are pure: every input is an argument (the PMSM is
stateless), so the plant keeps nothing between steps.

With ``sync`` off (the ideal clutch of thesis §3.2) the clutch is closed or
open as asked, at once, and the front rotor always turns with the axle.
"""

from __future__ import annotations

from enum import IntEnum

from vehicle_sim.plant.parameters import ClutchParams
from vehicle_sim.plant.pmsm import PMSM


class Clutch(IntEnum):
    OPEN = 0
    SYNCHRONISING = 1
    ENGAGING = 2
    CLOSED = 3
    DISENGAGING = 4


# The state holds plain ints, and a module global is cheaper to reach than an enum member.
_OPEN = int(Clutch.OPEN)
_SYNCHRONISING = int(Clutch.SYNCHRONISING)
_ENGAGING = int(Clutch.ENGAGING)
_CLOSED = int(Clutch.CLOSED)
_DISENGAGING = int(Clutch.DISENGAGING)


def transition(
    clutch: int, timer: float, close: bool, sync_request: bool,
    w_axle: float, w_rotor: float, p: ClutchParams, sync: bool, dt: float,
) -> tuple[int, float, bool, bool, bool]:
    """The clutch over one step: (new state, new timer, torque_ok, coupled, sync_started).

    ``w_axle`` is the speed the rotor would turn at if coupled, ``w_rotor`` its
    own speed, both at the start of the step. ``torque_ok``: the front motor
    may be commanded this step. ``coupled``: the rotor turns with the axle
    during the step (and counts in the vehicle's equivalent mass).
    ``sync_started``: a synchronisation began (the plant counts them).
    """
    if not sync:
        return (_CLOSED if close else _OPEN), timer, close, True, False
    # The teeth are in for the whole step only if they were in at its start.
    coupled = clutch in (_CLOSED, _DISENGAGING)
    new = clutch
    started = False
    if clutch == _CLOSED:
        if not close:
            new, timer = _DISENGAGING, p.disengage_time_s
    elif clutch == _DISENGAGING:
        if close:
            new = _CLOSED
        else:
            timer -= dt
            # The timer counts down in steps of dt, which need not sum exactly to the travel time.
            if timer <= 1e-9:
                new, timer = _OPEN, 0.0
    elif clutch == _OPEN:
        if close or sync_request:
            new, timer = _SYNCHRONISING, 0.0
            started = True
    elif clutch == _SYNCHRONISING:
        if not (close or sync_request):
            new, timer = _OPEN, 0.0
        elif abs(w_axle - w_rotor) < p.sync_tolerance_rad_s:
            # The slip must stay inside the tolerance for a settle time before the teeth move.
            timer += dt
            if close and timer >= p.sync_settle_time_s - 1e-9:
                new, timer = _ENGAGING, p.engage_time_s
        else:
            timer = 0.0
    elif clutch == _ENGAGING:
        if not close:
            new = _OPEN
        else:
            timer -= dt
            if timer <= 1e-9:
                new, timer = _CLOSED, 0.0
    # Torque passes only through a closed clutch that stays closed: opening
    # starts with the torque decaying while the teeth are still in.
    return new, timer, clutch == _CLOSED and new == _CLOSED, coupled, started


def free_rotor(
    clutch: int, new_clutch: int, w_rotor: float, w_axle1: float,
    t_stat: float, t_rot: float, v_dc: float,
    motor: PMSM, j: float, p: ClutchParams, dt: float, e_spin: float, e_sync: float,
) -> tuple[float, float, float, tuple[float, float, float, float], float, float]:
    """The decoupled front rotor over one step (only while ``transition`` said not coupled).

    ``w_rotor`` is its speed at the start of the step, ``w_axle1`` the coupled
    speed at the end, ``j`` the inertia on the motor side of the clutch
    (rotor + reduction gear), temperatures and V_DC from the start of the step.
    Returns (rotor speed at the end, electrical power, loss power, heat
    (copper, iron, mechanical, inverter) in W, e_spin, e_sync): the two energy
    accumulators come in and go out, the rest is per step.
    """
    drag = motor.drag_torque(w_rotor, t_rot) if w_rotor > 0.0 else 0.0
    if clutch == _OPEN or new_clutch == _OPEN:
        # Inverter off: the rotor spins down on its own drag, and its kinetic
        # energy turns into iron and mechanical heat (none of it from the battery).
        w1 = w_rotor - drag / j * dt
        if w1 < 0.0:
            w1 = 0.0
        de = 0.5 * j * (w_rotor * w_rotor - w1 * w1)
        e_spin += de
        iron, mech = motor.drag_losses(w_rotor, t_rot)
        tot = iron + mech
        q_iron = de / dt * iron / tot if tot > 0.0 else 0.0
        q_mech = de / dt - q_iron
        return w1, 0.0, 0.0, (0.0, q_iron, q_mech, 0.0), e_spin, e_sync
    # Synchronising, then engaging: the inverter speed-controls the free rotor.
    if clutch == _ENGAGING:
        w1 = w_axle1  # teeth moving in: the rotor follows the axle
        m_em = j * (w1 - w_rotor) / dt + drag
    else:
        m_em = j * p.sync_speed_gain_per_s * (w_axle1 - w_rotor) + drag
        m_sync = p.sync_torque_nm
        m_em = m_sync if m_em > m_sync else (-m_sync if m_em < -m_sync else m_em)
        w1 = w_rotor + (m_em - drag) / j * dt
        if w1 < 0.0:
            w1 = 0.0
    w_avg = 0.5 * (w_rotor + w1)
    q_cu, iron, mech, q_inv = motor.losses(m_em, w_avg, t_stat, t_rot, v_dc)
    # The rotor's speed above moved under the drag at the start of the step, so
    # drag x mean speed is exactly what it lost (the energy balance closes);
    # the loss model at the mean speed only says how that heat splits.
    drag_w = drag * w_avg
    tot = iron + mech
    q_iron = drag_w * iron / tot if tot > 0.0 else 0.0
    q_mech = drag_w - q_iron
    # sync_power_w (0 in the shipped plant) is drawn on top while synchronising and engaging
    # and ends as heat in the inverter: the cost a richer model might add, for the sensitivity study.
    q_inv += p.sync_power_w
    loss = q_cu + q_inv + drag_w
    # Kinetic energy of the rotor + every loss, exactly: J w dw = ΔKE.
    p_el = 0.5 * j * (w1 * w1 - w_rotor * w_rotor) / dt + loss
    e_sync += p_el * dt
    return w1, p_el, loss, (q_cu, q_iron, q_mech, q_inv), e_spin, e_sync
