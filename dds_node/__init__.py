"""The virtual depth camera (docs/node.md): ``dds node --launch F`` renders DDS frames on a trajectory and publishes
them as ROS 2 messages over Zenoh, to MCAP and to Foxglove; ``dds_node.client`` reads them like pyrealsense2.

One idea per module: ``launch`` (the launch file), ``trajectory`` (poses and schedule), ``pacing`` (frame timing),
``messages`` (pure numpy-to-ROS 2 builders), ``transport`` (Zenoh conventions), ``sinks`` (Zenoh, MCAP, Foxglove),
``backend`` (torch or onnxruntime renderer), ``node`` (the loop), ``client`` and ``frames`` (the pyrealsense2-like
reader), ``recover`` (MCAP recovery), ``bench``.
"""

# Imported first: it sets ORT_DISABLE_TELEMETRY=1 before the onnxruntime backend can import onnxruntime.
import dds_model  # noqa: E402, F401
