"""The ROS 2 side of the real-arm path, for the interop suite (`scripts/interop.sh`).

- `interop.ros2_types`: the UR driver's ROS 2 messages as Cyclone DDS types (ROS 2 DDS names);
- `interop.dds_driver`: a ROS 2-shaped driver on plain DDS with the MuJoCo twin behind it;
- `interop/bridge/`: the Rust crate linking zenoh-bridge-ros2dds' plugin into a Zenoh router.

Needs the `interop` extra (`cyclonedds`); nothing here is imported by replica itself, which
only starts these as processes. Imports: `interop -> sim`.
"""

__all__: list[str] = []
