<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>dreamx_phi_ros</name>
  <version>0.1.0</version>
  <description>
    Action-conditioned video world model (DreamX-Phi 1.0 on Wan2.2) for ROS 2: predicts the camera
    video of a planned bimanual end-effector trajectory, converts rosbag2 recordings into LeRobot
    datasets, trains and distils the model, and scores candidate plans offline.
  </description>
  <maintainer email="maintainers@dreamx-phi-ros.invalid">DreamX-Phi ROS maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- torch, diffusers, rosbags, mcap, av, pyarrow, safetensors, mujoco and the rest have no
       rosdep keys at the pinned versions: they come from requirements.txt (README, Install). -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
