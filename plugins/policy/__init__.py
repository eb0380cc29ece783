"""The policy handler and the built-in policies (random, table, onnx)."""
