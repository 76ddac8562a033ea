"""Deployment: a policy's (or a model's) online filter step exported as a graph for ONNX
Runtime or ``torch.export``, with a manifest and a numpy-only runtime (``lssm export``)."""
