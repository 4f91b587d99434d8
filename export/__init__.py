"""The offline exporter (a dev machine; pip install 'cookstate[export]'): an open_clip model becomes a model folder
of ONNX towers, prompt embeddings and a manifest, checked against torch before it is written; and `cookstate demo`.

May import: torch, open_clip, onnx, timm, `cookstate.plot`, and every layer of `cookstate.runtime`.
"""
