"""``common.messages.StateEncoder``, the nodes' encoder: the bytes of ``encode`` for the same
message, and the same refusals (``docs/wire-format.md``), with its one packer reused."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.messages import (
    NO_ECHO,
    Flags,
    MasterState,
    MessageError,
    Mode,
    Reason,
    SlaveState,
    StateEncoder,
    decode,
    encode,
)

FLOATS = st.floats(-5.0, 5.0, allow_nan=False)
VECTOR = st.tuples(FLOATS, FLOATS)


@given(kind=st.sampled_from([MasterState, SlaveState]),
       stream_id=st.integers(1, 2**64 - 1), seq=st.integers(0, 2**64 - 1),
       t_ns=st.integers(0, 2**63 - 1), echo_seq=st.integers(0, 2**64 - 1),
       echo_t_ns=st.integers(0, 2**63 - 1), hold=st.integers(0, 2**63 - 1),
       mode=st.sampled_from(list(Mode)), flags=st.integers(0, 15).map(Flags),
       x=VECTOR, xdot=VECTOR, force=VECTOR, e_out=FLOATS, e_passed=FLOATS)
def test_same_bytes_as_encode(kind, stream_id, seq, t_ns, echo_seq, echo_t_ns, hold, mode,
                              flags, x, xdot, force, e_out, e_passed):
    encoder = StateEncoder(kind, stream_id, dim=2)
    msg = kind(stream_id=stream_id, seq=seq, t_ns=t_ns, x=x, xdot=xdot, force=force, mode=mode,
               flags=flags, echo_seq=echo_seq, echo_t_ns=echo_t_ns, echo_hold_ns=hold,
               energy_out_J=e_out, energy_passed_J=e_passed)
    for _ in range(2):  # the packer is reused: the second message is not glued to the first
        data = encoder.encode(seq, t_ns, mode, flags, (echo_seq, echo_t_ns, hold), x, xdot,
                              force, e_out, e_passed)
        assert data == encode(msg)
    assert decode(data, kind, dim=2) == msg


def fields(**over):
    base = dict(seq=7, t_ns=1_000, mode=Mode.ENGAGED, flags=Flags.TORQUE_ON,
                echo=(NO_ECHO, 0, 0), x=(0.1, 0.2), xdot=(0.0, 0.0), force=(1.0, -1.0),
                energy_out_J=0.0, energy_passed_J=0.0)
    return base | over


@pytest.mark.parametrize("over, reason", [
    ({"x": (math.nan, 0.0)}, Reason.NONFINITE),
    ({"force": (math.inf, 0.0)}, Reason.NONFINITE),
    ({"energy_out_J": math.nan}, Reason.NONFINITE),
    ({"x": (11.0, 0.0)}, Reason.MAGNITUDE),
    ({"xdot": (0.0, 21.0)}, Reason.MAGNITUDE),
    ({"energy_passed_J": 2e6}, Reason.MAGNITUDE),
    ({"x": (0.1, 0.2, 0.3)}, Reason.LENGTH),  # the encoder's dim is 2
    ({"force": (1, 0.0)}, Reason.TYPE),  # an int where the wire has a float
    ({"x": [0.1, 0.2]}, Reason.TYPE),  # a list, not a tuple: never converted
    ({"seq": -1}, Reason.VALUE),
    ({"echo": (NO_ECHO, 5, 0)}, Reason.VALUE),  # echo time without an echo
    ({"flags": 1 << 6}, Reason.VALUE),
])
def test_refuses_what_decode_refuses(over, reason):
    encoder = StateEncoder(SlaveState, 42, dim=2)
    with pytest.raises(MessageError) as info:
        encoder.encode(**fields(**over))
    assert info.value.reason is reason
    # and it goes on encoding valid messages afterwards
    assert decode(encoder.encode(**fields()), SlaveState, dim=2).seq == 7


def test_refuses_an_invalid_stream_id():
    for bad in (0, -1, 2**64, 1.0):
        with pytest.raises(ValueError):
            StateEncoder(MasterState, bad)
