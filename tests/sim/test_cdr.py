"""CDR payloads equal reference bytes derived by hand from the XCDR1 layout (OMG DDS-XTypes
7.4.3: little endian, primitives aligned to their size from the start of the body, strings as
uint32 length including the NUL, sequences as uint32 count then elements)."""

import contextlib
import struct

import numpy as np
import pytest

from sim.cdr import (
    CdrError,
    RosJointState,
    decode_float64_array,
    decode_joint_state,
    encode_float64_array,
    encode_joint_state,
)

HEADER_LE = "00010000"  # CDR_LE encapsulation, options 0

# std_msgs/Float64MultiArray{layout: {dim: [], data_offset: 0}, data: [1.0, 2.0]}
GOLDEN_F64_ARRAY = bytes.fromhex(
    HEADER_LE
    + "00000000"  # @0 layout.dim: sequence count 0
    + "00000000"  # @4 layout.data_offset: uint32 0
    + "02000000"  # @8 data: sequence count 2
    + "00000000"  # @12 padding: float64 aligns to 8
    + "000000000000f03f"  # @16 1.0
    + "0000000000000040"  # @24 2.0
)

# sensor_msgs/JointState{header: {stamp: 1.5 s, frame_id: "x"}, name: [a, b],
#                        position: [1, 2], velocity: [3, 4], effort: []}
GOLDEN_JOINT_STATE = bytes.fromhex(
    HEADER_LE
    + "01000000"  # @0 stamp.sec = 1
    + "0065cd1d"  # @4 stamp.nanosec = 500_000_000
    + "02000000"  # @8 frame_id length 2 ("x" + NUL)
    + "78000000"  # @12 "x\0", padded to 4
    + "02000000"  # @16 name: 2 strings
    + "02000000"
    + "61000000"  # @20 "a\0" padded
    + "02000000"
    + "62000000"  # @28 "b\0" padded
    + "02000000"  # @36 position: 2 doubles (already 8-aligned at @40)
    + "000000000000f03f"
    + "0000000000000040"  # @40 1.0, 2.0
    + "02000000"
    + "00000000"  # @56 velocity: 2 doubles, pad to @64
    + "0000000000000840"
    + "0000000000001040"  # @64 3.0, 4.0
    + "00000000"  # @80 effort: 0 doubles
)


def _ref_float64_array(values: list[float]) -> bytes:
    """Reference encoder from the layout (not from the library under test)."""
    body = struct.pack("<III", 0, 0, len(values))
    if values:  # like Fast-CDR, no alignment before an empty array
        body += b"\0" * (-len(body) % 8)
    body += struct.pack(f"<{len(values)}d", *values)
    return bytes.fromhex(HEADER_LE) + body


def test_float64_multi_array_matches_golden_bytes():
    assert encode_float64_array([1.0, 2.0]) == GOLDEN_F64_ARRAY
    np.testing.assert_array_equal(decode_float64_array(GOLDEN_F64_ARRAY), [1.0, 2.0])


@pytest.mark.parametrize("n", [0, 1, 6, 7])
def test_float64_multi_array_matches_reference_layout(n):
    values = [0.1 * (i + 1) * (-1) ** i for i in range(n)]
    assert encode_float64_array(values) == _ref_float64_array(values)


def test_joint_state_matches_golden_bytes():
    out = encode_joint_state(["a", "b"], [1.0, 2.0], [3.0, 4.0], stamp_s=1.5, frame_id="x")
    assert out == GOLDEN_JOINT_STATE
    msg = decode_joint_state(GOLDEN_JOINT_STATE)
    assert isinstance(msg, RosJointState)
    assert msg.names == ("a", "b")
    np.testing.assert_array_equal(msg.positions, [1.0, 2.0])
    np.testing.assert_array_equal(msg.velocities, [3.0, 4.0])
    assert msg.efforts.shape == (0,)
    assert msg.stamp_s == pytest.approx(1.5)
    assert msg.frame_id == "x"


def test_ur_joint_state_round_trip():
    from sim.zenoh_session import UR_JOINT_NAMES

    rng = np.random.default_rng(3)
    q, qd = rng.normal(size=6), rng.normal(size=6)
    msg = decode_joint_state(encode_joint_state(UR_JOINT_NAMES, q, qd, stamp_s=12.25))
    assert msg.names == UR_JOINT_NAMES
    np.testing.assert_array_equal(msg.positions, q)
    np.testing.assert_array_equal(msg.velocities, qd)


def test_every_truncation_is_a_clear_error():
    for payload, decode in (
        (GOLDEN_JOINT_STATE, decode_joint_state),
        (GOLDEN_F64_ARRAY, decode_float64_array),
    ):
        for cut in range(len(payload)):
            with pytest.raises(CdrError):
                decode(payload[:cut])


def test_garbage_never_escapes_as_another_exception():
    rng = np.random.default_rng(7)
    for _ in range(500):
        body = rng.integers(0, 256, size=int(rng.integers(0, 120)), dtype=np.uint8).tobytes()
        for decode in (decode_joint_state, decode_float64_array):
            with contextlib.suppress(CdrError):
                decode(bytes.fromhex(HEADER_LE) + body)


def test_unknown_encapsulation_and_inconsistent_lengths_are_rejected():
    with pytest.raises(CdrError, match="encapsulation"):
        decode_joint_state(b"\x00\x05\x00\x00" + GOLDEN_JOINT_STATE[4:])
    # 2 names but 3 positions
    bad = encode_joint_state(["a", "b"], [1.0, 2.0, 3.0])
    with pytest.raises(CdrError, match="2 names but 3 positions"):
        decode_joint_state(bad)
