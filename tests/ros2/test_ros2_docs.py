"""docs/robot.md's ROS 2 robot program runs against a real node (the docs' own test, tests/test_docs.py, runs in
.venv, which has no rclpy: the block is marked not-run there and runs here, found by the same collector)."""

from __future__ import annotations

import subprocess
import sys

from ros2world import REPO, Node2
from test_docs import blocks

RUNS_HERE = "tests/ros2/test_ros2_docs.py runs this block"


def test_the_docs_robot_program_rearms_a_running_node(ros2, tiny_folder, tmp_path):
    (block,) = [b for b in blocks(REPO / "docs" / "robot.md") if b.not_run and RUNS_HERE in b.not_run]
    assert block.lang == "python"
    node = Node2(ros2, tiny_folder, "--prompt", "melting:b", "--region", "pot=0,0,64,48")
    program = tmp_path / "robot_program.py"
    program.write_text(block.source)
    result = subprocess.run([sys.executable, str(program)], capture_output=True, text=True, timeout=120)
    code, output, _ = node.stop()
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "armed: SMAs and detections cleared; t restarts at the next frame", result.stdout
    assert code == 0, output
