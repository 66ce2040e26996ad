from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.cia402 import STATUSWORD_OF, Cia402State, next_state, state_from_statusword

S = Cia402State


@pytest.mark.parametrize("state", list(STATUSWORD_OF))
def test_reported_statusword_decodes_to_its_state(state):
    assert state_from_statusword(STATUSWORD_OF[state]) is state


def test_design_masks():
    assert state_from_statusword(0x0237) is S.OPERATION_ENABLED  # worked example
    assert STATUSWORD_OF[S.READY_TO_SWITCH_ON] & 0x6F == 0x21
    assert STATUSWORD_OF[S.SWITCHED_ON] & 0x6F == 0x23
    assert STATUSWORD_OF[S.OPERATION_ENABLED] & 0x6F == 0x27


@given(st.integers(0, 0xFFFF))
def test_decode_is_total_and_ignores_high_bits(sw):
    s = state_from_statusword(sw)
    assert s is state_from_statusword(sw & 0x6F)


def test_enable_sequence_and_back():
    s = S.SWITCH_ON_DISABLED
    s = next_state(s, 0x06, 0x00)
    assert s is S.READY_TO_SWITCH_ON
    s = next_state(s, 0x07, 0x06)
    assert s is S.SWITCHED_ON
    s = next_state(s, 0x0F, 0x07)
    assert s is S.OPERATION_ENABLED
    assert next_state(s, 0x07, 0x0F) is S.SWITCHED_ON  # disable operation
    assert next_state(s, 0x06, 0x0F) is S.READY_TO_SWITCH_ON  # shutdown
    assert next_state(s, 0x00, 0x0F) is S.SWITCH_ON_DISABLED  # disable voltage
    assert next_state(s, 0x02, 0x0F) is S.QUICK_STOP_ACTIVE


def test_no_shortcuts():
    # enable operation from switch-on-disabled does nothing; from ready only switches on
    assert next_state(S.SWITCH_ON_DISABLED, 0x0F, 0x00) is S.SWITCH_ON_DISABLED
    assert next_state(S.READY_TO_SWITCH_ON, 0x0F, 0x06) is S.SWITCHED_ON


def test_quick_stop_options():
    # 1..4: quick stop active while quick stop is commanded (the drive ends it at rest, see
    # test_drv_drive); any other command ends it at once
    assert next_state(S.QUICK_STOP_ACTIVE, 0x02, 0x02, quick_stop_option=2) is S.QUICK_STOP_ACTIVE
    assert next_state(S.QUICK_STOP_ACTIVE, 0x06, 0x02, quick_stop_option=2) is S.SWITCH_ON_DISABLED
    assert next_state(S.QUICK_STOP_ACTIVE, 0x00, 0x02, quick_stop_option=2) is S.SWITCH_ON_DISABLED
    assert next_state(S.QUICK_STOP_ACTIVE, 0x02, 0x02, quick_stop_option=6) is (
        S.QUICK_STOP_ACTIVE)
    assert next_state(S.QUICK_STOP_ACTIVE, 0x0F, 0x02, quick_stop_option=6) is (
        S.OPERATION_ENABLED)


def test_fault_reset_needs_rising_edge():
    assert next_state(S.FAULT, 0x0F, 0x0F) is S.FAULT
    assert next_state(S.FAULT, 0x80, 0x80) is S.FAULT
    assert next_state(S.FAULT, 0x80, 0x00) is S.SWITCH_ON_DISABLED


@given(st.sampled_from([s for s in S if s is not S.UNKNOWN]), st.integers(0, 0xFFFF),
       st.integers(0, 0xFFFF))
def test_never_enabled_without_enable_bits(state, cw, prev):
    out = next_state(state, cw, prev)
    if out is S.OPERATION_ENABLED:
        assert cw & 0x0F == 0x0F


def test_decode_is_canopen_p402s_masks():
    """Issue 14: the statusword is decoded with canopen's p402 table (``BaseNode402.state``)."""
    from canopen.profiles.p402 import State402

    def p402_state(sw: int) -> str:
        for name, (mask, bits) in State402.SW_MASK.items():
            if sw & mask == bits:
                return name
        return "UNKNOWN"

    for sw in range(0x10000):
        assert state_from_statusword(sw).value.replace("_", " ").upper() == p402_state(sw)
