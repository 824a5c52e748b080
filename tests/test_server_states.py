"""The pure transition table: every legal and illegal (state, request) pair."""

from vertip.server.states import TRANSITIONS, Request, State, check

S, R = State, Request

LEGAL = {
    (S.DISABLED, R.ENABLE): S.ENABLED,
    (S.ENABLED, R.HOME): S.HOMING,
    (S.READY, R.HOME): S.HOMING,
    (S.HOMING, R.HOMED): S.READY,
    (S.HOMING, R.ABORT): S.ENABLED,
    (S.READY, R.RUN): S.RUNNING,
    (S.RUNNING, R.FINISH): S.READY,
    (S.RUNNING, R.PAUSE): S.PAUSED,
    (S.PAUSED, R.RESUME): S.RUNNING,
    (S.RUNNING, R.ABORT): S.READY,
    (S.PAUSED, R.ABORT): S.READY,
    (S.READY, R.JOG): S.READY,
    (S.FAULT, R.RESET): S.ENABLED,
    (S.ENABLED, R.DISABLE): S.DISABLED,
    (S.READY, R.DISABLE): S.DISABLED,
    (S.PAUSED, R.DISABLE): S.DISABLED,
    (S.FAULT, R.DISABLE): S.DISABLED,
    (S.FAULT, R.REBOOT): S.FAULT,
    (S.DISABLED, R.REBOOT): S.DISABLED,
}


def test_legal_transitions_lead_where_documented():
    for (s, r), nxt in LEGAL.items():
        v = check(s, r)
        assert v.ok and v.next_state == nxt, (s, r)


def test_fault_reachable_from_every_state_and_abort_always_accepted():
    for s in State:
        assert check(s, R.FAULT).next_state == S.FAULT
        assert check(s, R.ABORT).ok  # the abort key must never be refused


def test_every_other_pair_is_illegal_and_says_what_is_needed():
    for s in State:
        for r in Request:
            if (s, r) in LEGAL or r in (R.FAULT, R.ABORT):
                continue
            v = check(s, r)
            assert not v.ok, (s, r)
            assert v.next_state is None
            assert s.value in v.reason and r.value in v.reason
            assert s not in v.needed
            for n in v.needed:
                assert (n, r) in TRANSITIONS


def test_no_way_out_of_fault_but_reset_disable_abort():
    outs = {r for (s, r) in TRANSITIONS if s == S.FAULT}
    assert outs == {R.RESET, R.DISABLE, R.ABORT, R.FAULT, R.REBOOT}  # reboot stays in FAULT
    assert check(S.FAULT, R.ENABLE).ok is False and check(S.FAULT, R.RUN).ok is False
