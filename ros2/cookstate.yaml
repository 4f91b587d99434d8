# `cookstate ros2 MODEL_DIR --ros-args --params-file ros2/cookstate.yaml`: one recogniser and two regions.
# ROS 2 flattens the nested keys: regions.pan, recognizers.boil.threshold, ... (`ros2 param list /cookstate`).
# Each recogniser field is a parameter of its own (a recogniser file's keys); a threshold lies in [0, 1].
cookstate:
  ros__parameters:
    regions:
      pan: [40, 20, 560, 440]         # x, y, w, h in pixels of the camera's frame
      contents: [120, 80, 400, 320]   # scored beside it while ~/scores is read; no recogniser watches it
    recognizers:
      boil:
        prompt: vaporization:b        # CHANGE:STYLE of the model folder (or positive: / negative: sentences)
        region: pan
        threshold: 0.6                # the SMA value a person's reference run had at the change
        window: 10
