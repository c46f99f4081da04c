<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>posegraph_ros</name>
  <version>0.1.0</version>
  <description>2D pose-graph SLAM back end: keyframe factor graph from odometry and loop closures, sparse Gauss-Newton on a timer, corrected Path and map-to-odom out; offline MCAP replay and evaluation. Installs two top-level Python packages: posegraph_ros and msg_adapters (ROS-free message conversions).</description>
  <maintainer email="posegraph-ros@example.com">posegraph_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every key is a ROS 2 Jazzy package or a rosdep key of rosdistro (checked by
       test/test_package_layout.py against test/data/rosdep/). Two top-level Python
       packages are installed: posegraph_ros and msg_adapters (the ROS-free message
       conversions, kept beside it). -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>posegraph_msgs</exec_depend>
  <!-- The launch file (launch/posegraph.launch.py). -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-cvxopt</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <!-- mcap and mcap_ros2: the tests decode our bags with the reference reader. -->
  <test_depend>mcap-ros2-support</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
