"""cookstate's torch-free runtime: numpy, onnxruntime, OpenCV and the standard library only."""

__version__ = "0.1.0"
