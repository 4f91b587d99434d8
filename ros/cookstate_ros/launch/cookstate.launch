<launch>
  <!-- roslaunch cookstate_ros cookstate.launch model:=/path/to/model args:="(cookstate ros options)"
       image:=/camera/rgb/image_rect_color state:=/inference_probability_sma/state -->
  <arg name="model" doc="exported model folder (cookstate export)"/>
  <arg name="args" default="" doc="further options of cookstate ros, e.g. a recognizer file, int8, compressed transport"/>
  <arg name="image" default="/camera/rgb/image_rect_color" doc="camera topic (raw; /compressed is added for --transport compressed)"/>
  <arg name="state" default="/inference_probability_sma/state" doc="where the positive sentence is published"/>
  <!-- respawn: the node ends (exit 1) when roscore is gone or restarted without it, or its frames keep failing;
       roslaunch starts it again, and it configures itself from its args (recognizer files, flags) once a master
       answers: parameters set on the lost master are gone with it -->
  <node name="cookstate" pkg="cookstate_ros" type="cookstate_node" args="$(arg model) $(arg args)" output="screen" respawn="true" respawn_delay="2">
    <remap from="image" to="$(arg image)"/>
    <remap from="state" to="$(arg state)"/>
  </node>
</launch>
