<!-- ferry's emotion node on the Tiago++: roslaunch ferry_ros emotions.launch [model:=/path/to/bundle] ...
     Every argument is a private parameter of ferry_robot.ros_node (its module docstring lists them all). -->
<launch>
  <arg name="model" default="" doc="release bundle folder; empty = $FERRY_BUNDLE, models/release/current, or the wheel's own"/>
  <arg name="image_topic" default="/xtion/rgb/image_raw" doc="sensor_msgs/Image input"/>
  <arg name="detector" default="yunet" doc="yunet (default) or haar (the paper's cascade)"/>
  <arg name="rate" default="0.0" doc="Hz: process at most this many frames per second (0 = every frame)"/>
  <arg name="detect_every" default="3" doc="detect every k frames, track in between"/>
  <arg name="head" default="true" doc="follow the main face with the head"/>
  <arg name="torso" default="true" doc="torso response to happy/surprise and sad/fear"/>
  <arg name="threads" default="2" doc="ONNX Runtime threads (the Tiago++ budget is 2)"/>
  <arg name="max_age" default="0.5" doc="s: frames older than this when the worker gets to them are dropped"/>
  <arg name="results_topic" default="/ferry/emotions"/>
  <arg name="annotated_topic" default="/imagesBack"/>
  <arg name="python" default="python3" doc="interpreter that has the ferry-robot wheel installed"/>

  <node name="ferry_emotion" pkg="ferry_ros" type="emotion_node" launch-prefix="$(arg python)" output="screen"
        required="true">
    <param name="model" value="$(arg model)"/>
    <param name="image_topic" value="$(arg image_topic)"/>
    <param name="detector" value="$(arg detector)"/>
    <param name="rate" value="$(arg rate)" type="double"/>
    <param name="detect_every" value="$(arg detect_every)" type="int"/>
    <param name="head_enabled" value="$(arg head)" type="bool"/>
    <param name="torso_enabled" value="$(arg torso)" type="bool"/>
    <param name="threads" value="$(arg threads)" type="int"/>
    <param name="max_age" value="$(arg max_age)" type="double"/>
    <param name="results_topic" value="$(arg results_topic)"/>
    <param name="annotated_topic" value="$(arg annotated_topic)"/>
  </node>
</launch>
