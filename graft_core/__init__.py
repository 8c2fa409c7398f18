"""GRAFT: the method. Model, losses, replay, prefix-KV cache, learner and actor runtime.

Imports only torch, numpy, safetensors and the log libraries (mcap, foxglove, Pillow); never `sim` or `console`.
"""
