"""Export wrappers and the single-graph ONNX export."""
