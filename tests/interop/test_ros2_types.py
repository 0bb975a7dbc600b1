"""The DDS driver's messages are the bytes replica's `sim.cdr` (rosbags) sends and decodes:
Cyclone DDS's serialisation of `interop.ros2_types` equals them, header included."""

from __future__ import annotations

import pytest

from sim.cdr import decode_joint_state, encode_float64_array, encode_joint_state

pytestmark = pytest.mark.interop


def test_joint_state_bytes_equal_the_rosbags_encoding():
    from interop.ros2_types import Header, JointState, Time

    names = ["shoulder_pan_joint", "wrist_3_joint", "gripper"]
    msg = JointState(
        header=Header(stamp=Time(sec=1_797_559_130, nanosec=262_512_922), frame_id=""),
        name=names,
        position=[-0.245, -1.3112654271503377, 3.5e-08],
        velocity=[7.2e-11, 0.5, 0.0],
        effort=[],
    )
    raw = msg.serialize()
    assert raw[:4] == bytes([0, 1, 0, 0])  # XCDR1 little endian, as every ROS 2 rmw sends
    expected = encode_joint_state(
        names, msg.position, msg.velocity, stamp_s=1_797_559_130 + 262_512_922e-9
    )
    assert raw == expected
    assert decode_joint_state(raw).names == tuple(names)


def test_float64_multi_array_bytes_both_ways():
    from interop.ros2_types import Float64MultiArray, MultiArrayLayout

    values = [0.1, -0.2, 0.3, 1e-300, -0.0, 6.0]
    raw = encode_float64_array(values)
    assert Float64MultiArray.deserialize(raw).data == values
    assert Float64MultiArray(MultiArrayLayout(dim=[], data_offset=0), values).serialize() == raw


def test_ros_discovery_info_has_16_byte_gids():
    from interop.ros2_types import Gid, NodeEntitiesInfo, ParticipantEntitiesInfo

    info = ParticipantEntitiesInfo(
        gid=Gid(data=list(range(16))),
        node_entities_info_seq=[
            NodeEntitiesInfo(
                node_namespace="/right_arm",
                node_name="ur_twin_driver",
                reader_gid_seq=[Gid(data=[7] * 16)],
                writer_gid_seq=[],
            )
        ],
    )
    raw = info.serialize()
    # header, the participant's gid as 16 raw bytes, then one node: what the bridge reads.
    assert raw[:4] == bytes([0, 1, 0, 0]) and raw[4:20] == bytes(range(16))
    assert raw[20:24] == (1).to_bytes(4, "little")
    assert bytes([7] * 16) in raw
