"""The towers: what turns a frame or a sentence into an embedding and a pair of embeddings into P(positive).
Preprocessing (open_clip's transform, bit for bit), the frame path (`framepath.Model`), onnxruntime sessions and the
thread judge, the int8 check, the text tower, its tokenizer and sentence cache, the manifest and prompt sets, and
the scoring of frames against prompt pairs.

May import: `frames`, `base`, numpy, onnxruntime, OpenCV, Pillow, ftfy, regex. Never torch or open_clip.
"""
