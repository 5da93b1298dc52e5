<?xml version="1.0"?>
<package format="2">
  <name>ferry_ros</name>
  <version>0.1.0</version>
  <description>
    ferry's emotion node for the PAL Tiago++: camera in, per-face emotions (/ferry/emotions, JSON), the annotated
    image (/imagesBack), head tracking and a torso response out. The node is ferry_robot.ros_node from the
    ferry-robot wheel (numpy + opencv + onnxruntime, no torch): pip install ferry_robot-*.whl.
  </description>
  <maintainer email="ferry@example.invalid">ferry developers</maintainer>
  <license>MIT</license>

  <buildtool_depend>catkin</buildtool_depend>

  <exec_depend>rospy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
</package>
