"""Which failsafe action PX4 takes when the offboard signal is lost, and the nav_state it flies.

Followed from PX4-Autopilot main 02e73e3b6f, ``src/modules/commander/failsafe/``:

* ``Failsafe::checkModeFallback`` (failsafe.cpp): with the offboard signal lost in a mode that needs
  it (OFFBOARD), the action is ``fromOffboardLossActParam(COM_OBL_RC_ACT)``. Disarm is returned at
  once. The three "fallback" actions (0 Position, 1 Altitude, 2 Stabilized) are replaced by
  ``fromNavDllOrRclActParam(NAV_RCL_ACT)`` when manual control is lost; 3-7 ignore RC. The later
  can-run checks of the same function (PosCtrl -> AltCtrl -> Stabilized -> RTL) use
  ``FailsafeBase::modeCanRun``, which does *not* look at manual control ("is handled separately")
  and, with the local position valid (this plant's vehicles always have it), never falls further.
* ``fromNavDllOrRclActParam`` (failsafe.cpp, values from ``gcs_connection_loss_failsafe_mode`` in
  failsafe.h and commander_params.c): 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm; 0
  ("Disabled") and any other value give Action::None -- no failsafe at all, the vehicle stays in
  OFFBOARD with the last setpoints (the params file allows 1-6; PX4 does not enforce the range).
* ``FailsafeBase::getSelectedAction`` (framework.cpp): the selected action falls back along
  PosCtrl -> AltCtrl -> Stabilized -> Hold -> RTL -> Land -> Descend -> Terminate while a mode cannot
  run; for the modes reached here (GPS, home set at arming) each one can, so it is kept. The mode
  fallback is added with ``allowUserTakeover(Always)``, so COM_FAIL_ACT_T's Hold delay does not
  apply (``checkFailsafe`` starts the delay only for UserTakeoverAllowed::Auto) and the text is a
  plain "Failsafe activated" (``FailsafeBase::notifyUser``). Terminate never clears.
* ``ActionOptions`` default ``ClearCondition::WhenConditionClears`` (framework.h): the mode
  fallback is removed as soon as the offboard signal is back, and the nav_state is again the user's
  intention, OFFBOARD, which was never changed (``Commander::updateFailsafe`` uses
  ``modeFromAction(selectedAction(), user intention)``).
* ``Commander::updateFailsafe``: Action::Disarm -> ``disarm(arm_disarm_reason_t::failsafe, forced)``;
  Action::Terminate -> nav_state TERMINATION (``actuator_armed.termination``: outputs off).
* Manual control (``RcAndDataLinkChecks::checkAndReport``): lost unless a valid
  ``manual_control_setpoint`` arrived within COM_RC_LOSS_T. Its sources (RC, MAVLink MANUAL_CONTROL)
  are selected by COM_RC_IN_MODE (SITL's rcS: 1, MAVLink only); this emulation has no RC and does
  not take MANUAL_CONTROL, so manual control is lost for every COM_RC_IN_MODE.
"""

from __future__ import annotations

from enum import IntEnum

from protocol.mavlink_link import PX4_MAIN_MODES


class Action(IntEnum):
    """``FailsafeBase::Action`` (framework.h), in its order: a larger value is a worse action."""

    NONE = 0
    WARN = 1
    FALLBACK_POSCTRL = 2
    FALLBACK_ALTCTRL = 3
    FALLBACK_STAB = 4
    HOLD = 5
    RTL = 6
    LAND = 7
    DESCEND = 8
    DISARM = 9
    TERMINATE = 10


# failsafe.h offboard_loss_failsafe_mode (COM_OBL_RC_ACT) -> Failsafe::fromOffboardLossActParam;
# anything else is treated as 0 (Position), the switch's ``default``.
OFFBOARD_LOSS_ACTIONS = {0: Action.FALLBACK_POSCTRL, 1: Action.FALLBACK_ALTCTRL, 2: Action.FALLBACK_STAB,
                         3: Action.RTL, 4: Action.LAND, 5: Action.HOLD, 6: Action.TERMINATE, 7: Action.DISARM}
# failsafe.h gcs_connection_loss_failsafe_mode (NAV_RCL_ACT) -> Failsafe::fromNavDllOrRclActParam;
# 0 (Disabled) and unknown values are Action::None.
RC_LOSS_ACTIONS = {1: Action.HOLD, 2: Action.RTL, 3: Action.LAND, 5: Action.TERMINATE, 6: Action.DISARM}
FALLBACKS = (Action.FALLBACK_POSCTRL, Action.FALLBACK_ALTCTRL, Action.FALLBACK_STAB)

AUTO = PX4_MAIN_MODES["AUTO"]
# px4_custom_mode.h: PX4_CUSTOM_MAIN_MODE_TERMINATION (not a mode a ground station can select)
TERMINATION = 10
AUTO_LOITER, AUTO_RTL, AUTO_LAND = 3, 5, 6

# FailsafeBase::modeFromAction + get_px4_custom_mode (px4_custom_mode.h): (main, sub) flown per action.
# DESCEND is reported as AUTO_LAND; Disarm and None keep the user's mode.
NAV_STATES = {
    Action.FALLBACK_POSCTRL: (PX4_MAIN_MODES["POSCTL"], 0),
    Action.FALLBACK_ALTCTRL: (PX4_MAIN_MODES["ALTCTL"], 0),
    Action.FALLBACK_STAB: (PX4_MAIN_MODES["STABILIZED"], 0),
    Action.HOLD: (AUTO, AUTO_LOITER),
    Action.RTL: (AUTO, AUTO_RTL),
    Action.LAND: (AUTO, AUTO_LAND),
    Action.DESCEND: (AUTO, AUTO_LAND),
    Action.TERMINATE: (TERMINATION, 0),
}


def offboard_loss_action(com_obl_rc_act: int, nav_rcl_act: int, manual_control_lost: bool = True) -> Action:
    """``Failsafe::checkModeFallback`` for a lost offboard signal in OFFBOARD: the action selected.

    Parameters
    ----------
    com_obl_rc_act, nav_rcl_act : the parameters' integer values
    manual_control_lost : ``failsafe_flags.manual_control_signal_lost`` (always, in this emulation)
    """
    action = OFFBOARD_LOSS_ACTIONS.get(int(com_obl_rc_act), Action.FALLBACK_POSCTRL)
    if action in FALLBACKS and manual_control_lost:
        action = RC_LOSS_ACTIONS.get(int(nav_rcl_act), Action.NONE)
    return action


def nav_state(action: Action, user_mode: tuple[int, int]) -> tuple[int, int]:
    """(main, sub) of the nav_state that ``action`` flies when the user's intention is ``user_mode``
    (``FailsafeBase::modeFromAction``, with Terminate's override in ``Commander::updateFailsafe``)."""
    return NAV_STATES.get(action, user_mode)
