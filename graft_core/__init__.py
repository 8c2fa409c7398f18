"""GRAFT: the method. Model, losses, replay, prefix-KV cache, learner and actor runtime.

Imports only torch, numpy and the log libraries; never `sim` or `console`.
"""
