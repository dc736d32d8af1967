<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>formation_control</name>
  <version>0.1.0</version>
  <description>
    Leader-follower formation control of unicycle (differential-drive) robots for ROS 2:
    derivative and integral terminal sliding mode control (DIT-SMC) with a nonlinear
    disturbance observer (NDOB), the baselines it is compared with, a unicycle simulator,
    and tools to orchestrate, record (MCAP), replay and analyse formation runs.
  </description>
  <!-- colcon needs a valid e-mail here, or it silently builds a plain Python package. -->
  <maintainer email="formation-control-dev@example.com">formation_control developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <!-- mujoco_sim needs the mujoco package from PyPI (pinned in setup.py) -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!--
    Also needed at run time, but without rosdep keys (install them with pip, see doc/setup.md
    and setup.py): mcap (MCAP bag writing/reading), rosbags (reading/typing rosbag2 bags) and
    dask[distributed] (formation-sweep on a Dask cluster).
  -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
