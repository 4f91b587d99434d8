<?xml version="1.0"?>
<!-- The minimal ROS 1 package roslaunch needs to start `cookstate ros` as a <node>: found through
     ROS_PACKAGE_PATH, no build step. The node itself is the `cookstate` console script. -->
<package format="2">
  <name>cookstate_ros</name>
  <version>0.1.0</version>
  <description>cookstate's ROS 1 node: camera topic in, the state of the food (std_msgs/String) out.</description>
  <maintainer email="cookstate@example.invalid">cookstate</maintainer>
  <license>MIT</license>
  <buildtool_depend>catkin</buildtool_depend>
  <exec_depend>rospy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
</package>
