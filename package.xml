<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>needle_steering</name>
  <version>0.1.0</version>
  <description>
    Planning and closed-loop simulation of robotic bevel-tip needle steering to multiple targets
    in soft tissue (RRT planners in 2D and 3D, duty-cycled insertion, ultrasound tracking,
    curvature estimation), as rclpy nodes with MCAP recording, replay and reports.
  </description>
  <maintainer email="maintainers@needle-steering.dev">needle_steering maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every package the code imports, by its rosdep key (test/test_package_xml.py). -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- needle-steering study: the local or remote Dask cluster (Debian's python3-distributed) -->
  <exec_depend>python3-distributed</exec_depend>
  <!-- Not packaged by the distributions: pip keys of the rosdep database. -->
  <exec_depend>python3-filterpy-pip</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <!-- The database has no key of `mcap` alone; mcap-ros2-support installs it (pip). -->
  <exec_depend>mcap-ros2-support</exec_depend>
  <!-- The live view of `run` (the live extra; imported only when it is asked for). -->
  <exec_depend>python3-foxglove-sdk-pip</exec_depend>
  <!-- The pytest plugin needle_steering.testing (a pytest11 entry point). -->
  <exec_depend>python3-pytest</exec_depend>

  <test_depend>python3-pytest-timeout</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <test_depend>python3-flake8</test_depend>
  <test_depend>pydocstyle</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
