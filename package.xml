<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>quad_cbf_ros</name>
  <version>0.1.0</version>
  <description>
    Non-cascaded exponential control barrier function (relative degree 4)
    safety filter for quadrotors: keeps the vehicle inside a box whatever
    its controller commands. ROS 2 nodes (filter, PyBullet simulator, the
    paper's nominal controllers), an orchestrator, rosbag2 recording.
  </description>
  <maintainer email="maintainers@users.noreply.quadcbfros.example">quad_cbf_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!--
    Not in rosdep (install with pip, see requirements.txt and README):
    osqp (>= 1.0), daqp, pybullet, rosbags.
    Optional, not a dependency: numba (pip install numba==0.68.1, or
    Ubuntu's python3-numba) compiles the filter's step
    (quad_cbf_ros/core/filter/kernel.py, used by cbf_filter: 20-50x faster)
    and the offline simulation's kernels (quad_cbf_ros/core/model/kernels.py,
    about 15x faster physics) on first use; without it the same code runs
    as plain Python with the same results.
  -->

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
