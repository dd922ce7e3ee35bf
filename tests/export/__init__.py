"""Tests of ONNX export, onnxruntime and the model chain."""
