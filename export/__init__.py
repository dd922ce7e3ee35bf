"""ONNX export of DDS's matching and post-processing stage, its onnxruntime backend, and ``dds bench``."""

# Imported first: it sets ORT_DISABLE_TELEMETRY=1 before any module of this package imports onnxruntime.
import dds_model  # noqa: E402, F401
