"""CiA 402 power state machine: states, statusword decoding, controlword commands.

Pure functions, no I/O. Used by both the master (:mod:`drivers.master`, to read the
statusword) and the drive side (:mod:`drivers.drive`, to run the state machine).

What comes from ``canopen.profiles.p402`` (issue 14): the statusword masks
(``State402.SW_MASK``, which :func:`state_from_statusword` decodes with, through a table of the
7 bits they look at) and the controlword command values (``State402.CW_*``). What it has not, and
stays ours: p402 is the master-side profile (``BaseNode402`` drives a remote node through SDO
and PDO, waits with ``time.sleep`` and wall-clock timeouts); its ``TRANSITIONTABLE`` says which
controlword a master sends to go from one state to another, never which state a drive enters for
a controlword it receives (masked command bits, the fault-reset edge, 0x605A quick-stop
options), which is :func:`next_state`; and it has no statusword a drive reports per state
(:data:`STATUSWORD_OF`: remote and voltage-enabled bits set as a drive sets them).
"""

from __future__ import annotations

from enum import Enum

from canopen.profiles.p402 import State402


class Cia402State(str, Enum):
    """CiA 402 power states (plus UNKNOWN for statuswords that match none)."""

    NOT_READY_TO_SWITCH_ON = "not_ready_to_switch_on"
    SWITCH_ON_DISABLED = "switch_on_disabled"
    READY_TO_SWITCH_ON = "ready_to_switch_on"
    SWITCHED_ON = "switched_on"
    OPERATION_ENABLED = "operation_enabled"
    QUICK_STOP_ACTIVE = "quick_stop_active"
    FAULT_REACTION_ACTIVE = "fault_reaction_active"
    FAULT = "fault"
    UNKNOWN = "unknown"


# controlword commands (DESIGN.md §3 enable sequence), canopen's p402 values
CW_DISABLE_VOLTAGE: int = State402.CW_DISABLE_VOLTAGE  # 0x0000
CW_QUICK_STOP: int = State402.CW_QUICK_STOP  # 0x0002
CW_SHUTDOWN: int = State402.CW_SHUTDOWN  # 0x0006
CW_SWITCH_ON: int = State402.CW_SWITCH_ON  # 0x0007
CW_ENABLE_OPERATION: int = State402.CW_OPERATION_ENABLED  # 0x000F
CW_FAULT_RESET: int = State402.CW_SWITCH_ON_DISABLED  # 0x0080 (p402 names it by its result)

# statusword bits
SW_VOLTAGE_ENABLED = 0x0010
SW_QUICK_STOP = 0x0020  # 1 = quick stop NOT active
SW_WARNING = 0x0080
SW_REMOTE = 0x0200

# statusword the drive side reports per state (bit 9 remote, bit 4 voltage enabled)
STATUSWORD_OF: dict[Cia402State, int] = {
    Cia402State.NOT_READY_TO_SWITCH_ON: 0x0200,
    Cia402State.SWITCH_ON_DISABLED: 0x0240,
    Cia402State.READY_TO_SWITCH_ON: 0x0231,
    Cia402State.SWITCHED_ON: 0x0233,
    Cia402State.OPERATION_ENABLED: 0x0237,
    Cia402State.QUICK_STOP_ACTIVE: 0x0217,
    Cia402State.FAULT_REACTION_ACTIVE: 0x021F,
    Cia402State.FAULT: 0x0218,
}


def _decode_table() -> tuple[Cia402State, ...]:
    """The state of each value of the statusword bits 0..6 (those p402's masks look at, all
    within 0x6F), from ``State402.SW_MASK``; UNKNOWN where no mask matches."""
    by_name = {s.value.replace("_", " ").upper(): s for s in Cia402State}
    table = []
    for low in range(0x80):
        hits = [by_name[name] for name, (mask, bits) in State402.SW_MASK.items()
                if low & mask == bits]
        table.append(hits[0] if len(hits) == 1 else Cia402State.UNKNOWN)
    return tuple(table)


_STATE_OF_LOW_BITS = _decode_table()


def state_from_statusword(statusword: int) -> Cia402State:
    """Decode the power state from a statusword (CiA 402 masks 0x4F / 0x6F, canopen p402's
    ``State402.SW_MASK``)."""
    return _STATE_OF_LOW_BITS[statusword & 0x6F]


#: 0x605A quick-stop option codes that stay in QUICK_STOP_ACTIVE after the ramp (CiA 402: 5..8).
QUICK_STOP_OPTIONS_STAY = range(5, 9)


def next_state(state: Cia402State, controlword: int, previous_controlword: int,
               quick_stop_option: int = 2) -> Cia402State:
    """One evaluation of the device control state machine for a received controlword.

    Args:
        state: current power state.
        controlword: controlword now in force (0x6040).
        previous_controlword: controlword of the previous evaluation (fault-reset edge).
        quick_stop_option: 0x605A; 5..8 keep the drive in QUICK_STOP_ACTIVE, where enable
            operation resumes (transition 16); with 1..4 it stays QUICK_STOP_ACTIVE while quick
            stop is commanded -- the drive itself leaves to SWITCH_ON_DISABLED once its ramp has
            brought it to rest (transition 12, "quick stop completed"), which a state machine
            without the motion cannot judge -- and any other command ends it there at once.
    """
    S = Cia402State
    if state in (S.FAULT, S.FAULT_REACTION_ACTIVE):
        if state is S.FAULT and controlword & 0x80 and not previous_controlword & 0x80:
            return S.SWITCH_ON_DISABLED
        return state
    if state is S.NOT_READY_TO_SWITCH_ON:
        return S.SWITCH_ON_DISABLED
    if state is S.QUICK_STOP_ACTIVE:
        if not controlword & 0x02:
            return S.SWITCH_ON_DISABLED
        if quick_stop_option in QUICK_STOP_OPTIONS_STAY:
            return S.OPERATION_ENABLED if controlword & 0x0F == 0x0F else state
        if controlword & 0x06 == 0x02:  # still quick stop: the drive ends it at rest
            return state
        return S.SWITCH_ON_DISABLED
    if not controlword & 0x02:  # disable voltage
        return S.SWITCH_ON_DISABLED
    if controlword & 0x06 == 0x02:  # quick stop
        return S.QUICK_STOP_ACTIVE if state is S.OPERATION_ENABLED else S.SWITCH_ON_DISABLED
    if controlword & 0x07 == 0x06:  # shutdown
        return S.READY_TO_SWITCH_ON
    # bits 0..2 all set: switch on (bit 3 clear) or enable operation (bit 3 set)
    if state is S.SWITCH_ON_DISABLED:
        return state
    if controlword & 0x08:
        if state in (S.SWITCHED_ON, S.OPERATION_ENABLED):
            return S.OPERATION_ENABLED
    return S.SWITCHED_ON
