"""The runtime on a robot PC: it imports and scores where torch and open_clip cannot be imported."""

from __future__ import annotations

import json
from pathlib import Path

from conftest import cli, run_torch_free


def test_blocker_really_blocks_torch():
    result = run_torch_free("import torch")
    assert result.returncode != 0 and "blocked by the test" in result.stderr


def test_python_api_scores_without_torch(vitb32_folder, photos):
    code = f"""
import sys, numpy as np
from cookstate.runtime.towers.framepath import Model
from cookstate.runtime.towers.preprocess import Region
from cookstate.runtime.method.recognizer import Recognizer, Watcher
from cookstate.runtime.frames.sources import read_image
model = Model({str(vitb32_folder)!r}, precision="int8")
frame = read_image({str(photos[0])!r})
scores = model.score(frame, [Region("entire", 0, 0, 400, 400), Region("contents", 100, 100, 200, 200)],
                     ["vaporization:b", "melting:b"])
assert scores.p_pos.shape == (2, 2) and np.all((scores.p_pos > 0) & (scores.p_pos < 1))
at_once = Recognizer(threshold=0.0, full_window=False, region="entire", prompt="vaporization:b", box=[0, 0, 400, 400])
watch = Watcher(model, [at_once])
events = watch.feed(0.0, frame)
assert [(e.region, e.prompt, e.t) for e in events] == [("entire", "vaporization:b", 0.0)], events
assert watch.done and watch.last_scores.p_pos.shape == (1, 1)
heavy = [m for m in sys.modules if m.split('.')[0] in ('torch', 'open_clip', 'torchvision', 'matplotlib')]
assert not heavy, heavy
print("ok", float(scores.p_pos[0, 0]))
"""
    result = run_torch_free(code)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("ok")


def test_cli_score_without_torch_matches_with_torch(vitb32_folder, photos):
    args = ("score", vitb32_folder, photos[0], "--prompt", "vaporization:b", "--region", "pot=50,60,300,280", "--json")
    without = cli(*args, torch_free=True)
    assert without.returncode == 0, without.stderr
    with_torch = cli(*args)
    assert [json.loads(line) for line in without.stdout.splitlines()] == [
        json.loads(line) for line in with_torch.stdout.splitlines()
    ]


def test_export_without_torch_says_how_to_install(tmp_path):
    result = cli("export", "--pretrained", "none", "--out", tmp_path / "m", torch_free=True)
    assert result.returncode == 2
    assert "pip install" in result.stderr and "export" in result.stderr


def _modules_of(package) -> dict[str, Path]:
    """Every module of an installed package, by its path relative to the package ('frames/bags.py')."""

    folder = Path(package.__file__).parent
    return {str(path.relative_to(folder)): path for path in sorted(folder.rglob("*.py"))}


def test_runtime_sources_import_only_the_allowed_libraries():
    """Every import statement in the runtime's packages and the command line, also those inside functions:
    numpy, onnxruntime, cv2, PIL, regex and ftfy (the tokenizer), tqdm (progress bars), cmaes (tune), the standard library, the
    runtime itself and its prompt data. The CLI alone may reach the exporter, the plots and the lab's page, lazily,
    for the commands that need those extras."""
    import ast
    import sys

    import cookstate.cli
    import cookstate.runtime

    # tqdm: the progress bars of text encoding and `encode`; cmaes: tune's optimiser (small, numpy only)
    allowed = {"numpy", "onnxruntime", "cv2", "PIL", "tomli", "regex", "ftfy", "tqdm", "cmaes"}
    allowed |= set(sys.stdlib_module_names)
    cli_extras = ("cookstate.export.", "cookstate.plot", "cookstate.lab.", "cookstate.cli")
    # the `ros` extra and ROS 1 itself, ROS 2 (the `ros2` extra), and the `cluster` extra (Ray), each in the one
    # module that adapts it, imported lazily
    ros_extras = {
        "frames/bags.py": {"rosbags"},
        "robot/ros1.py": {
            "rospy",
            "rosgraph",
            "sensor_msgs",
            "std_msgs",
            "std_srvs",
            "diagnostic_updater",
            "diagnostic_msgs",
        },
        "robot/ros2.py": {"rclpy", "sensor_msgs", "std_msgs", "std_srvs", "diagnostic_msgs", "rcl_interfaces"},
        "stored/raycluster.py": {"ray"},
    }
    runtime, cli = _modules_of(cookstate.runtime), _modules_of(cookstate.cli)
    offending = []
    for where, path in [*(("runtime", item) for item in runtime.items()), *(("cli", item) for item in cli.items())]:
        name_in_package, path = path
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module]
            else:
                continue
            for name in names:
                if name.split(".")[0] in allowed or name.startswith(("cookstate.runtime", "cookstate.embeddings")):
                    continue
                if where == "cli" and name.startswith(cli_extras):
                    continue
                if where == "runtime" and name.split(".")[0] in ros_extras.get(name_in_package, ()):
                    continue
                offending.append(f"{where}/{name_in_package}:{node.lineno} imports {name}")
    assert not offending, offending
    assert len(runtime) >= 40 and len(cli) >= 5  # the walk really saw the runtime and the command line


def test_importing_any_runtime_module_but_the_node_never_reaches_rospy():
    """The import graph, as Python walks it: every runtime module except the ROS 1 node is imported in a fresh
    process whose finder records any attempt to import ROS 1 (even where ROS is not installed, as on most
    machines this runs on), directly or through another module."""
    import subprocess
    import sys

    import cookstate.runtime

    paths = _modules_of(cookstate.runtime)
    modules = sorted(
        "cookstate.runtime." + name.removesuffix(".py").removesuffix("/__init__").replace("/", ".")
        for name in paths
        if name not in ("robot/ros1.py", "__init__.py")
    )
    code = f"""
import importlib, sys
tried = []
class Recorder:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('rospy', 'rosgraph', 'sensor_msgs', 'std_msgs', 'std_srvs', 'genpy'):
            tried.append(name)
        return None
sys.meta_path.insert(0, Recorder())
for module in {modules!r}:
    importlib.import_module(module)
    assert not tried, (module, tried)
importlib.import_module('cookstate.runtime.robot.ros1')  # the node's own import of rospy is lazy, in import_ros()
assert not tried, ('ros1', tried)
print(len({modules!r}))
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert int(result.stdout) >= 40  # the walk really imported the runtime
