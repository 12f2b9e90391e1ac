"""Points travel as packed wire bytes from the client and back in distance answers: the
bytes must be exactly those of the plain repeated-double messages."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mapper.service import convert, packed
from mapper.service.proto_gen import mapper_pb2 as pb

_ANY_DOUBLE = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(0, 200), st.just(3)), elements=_ANY_DOUBLE))
def test_client_points_are_the_plain_message_byte_for_byte(p):
    plain = pb.Points(xyz=p.ravel().tolist())
    assert convert.points_to_proto(p).SerializeToString() == plain.SerializeToString()


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, st.integers(1, 300), elements=_ANY_DOUBLE))
def test_packed_field_round_trips_through_the_wire_bytes(values):
    msg = pb.Points.FromString(packed.doubles_bytes(1, values))
    assert msg.SerializeToString() == pb.Points(xyz=values.tolist()).SerializeToString()
    assert packed.doubles_field(msg, 1).view(np.uint64).tolist() == values.view(np.uint64).tolist()
