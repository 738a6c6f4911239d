<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>couch_sim</name>
  <version>0.1.0</version>
  <description>The simulated treatment room: the couch plant with its internal controller at 1 kHz, the mock serial device, respiratory-trace replay and recording, offline tracking evaluation, the room launcher and the demo.</description>
  <maintainer email="couch@example.org">couch developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>couch_interfaces</exec_depend>
  <exec_depend>couch_kinematics</exec_depend>
  <!-- The simulated room starts the deployable stack's executables (couch_room, couch_demo),
       runs the plant behind couch_bridge's protocol (couch_mock_device) and the controller's
       tracking core on the plant (couch_track). -->
  <exec_depend>couch_controller</exec_depend>
  <exec_depend>couch_bridge</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <!-- pip only, no rosdep key: rosbags (bags are written and read with it, not rosbag2_py);
       distributed (of dask[distributed]: couch_study on a Dask cluster);
       pip install rosbags 'dask[distributed]', at the versions of the checkout's
       constraints.txt. -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
