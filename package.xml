<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>kf_board_ros</name>
  <version>0.1.0</version>
  <description>
    Digital twin and hardware bridge for the KF board (Kamamichi and Furuta): a LEGO EV3 board
    that locomotes by the inclined reciprocating motion of a slider-crank driven internal mass.
    Hybrid stick-slip simulator, EV3 direct-command bridge, OptiTrack NatNet ingest,
    rosbag2 record/replay, identification and a model doctor.
  </description>
  <maintainer email="kf-board-ros@example.org">kf_board_ros developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>tf2_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-serial</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <!-- threadpoolctl (BLAS thread limits, kf_board_ros/threads.py) has no rosdep key (rosdistro
       rosdep/python.yaml, 2026-08): pip install threadpoolctl; without it the limit falls back
       to the OMP/OPENBLAS/MKL_NUM_THREADS environment variables -->
  <!-- the launch files (launch/*.launch.py, kf_board_ros/lab/launching.py) -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <!-- bags: rosbags is on PyPI only (rosdep pip key); the bag code also imports ruamel.yaml and
       lz4 (MCAP chunks) directly. lz4 has no rosdep key: pip installs it with rosbags (a
       dependency of rosbags, as are backports.zstd and apsw) -->
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>python3-ruamel.yaml</exec_depend>
  <!-- optional imports, used when present: apsw (rosbags' sqlite3 errors), hid (EV3 over USB,
       pip install hidapi), dask (distributed sweeps) -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-pytest-timeout</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
