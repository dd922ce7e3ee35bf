"""The virtual depth camera (docs/node.md): ``dds node --launch F`` renders DDS frames on a trajectory and publishes
them as ROS 2 messages over Zenoh, to MCAP and to Foxglove; ``dds_node.client`` reads them like pyrealsense2.

Two programs and what they share (docs/architecture.md):
- the server, one idea per module: ``launch`` (the launch file), ``trajectory`` (poses and schedule), ``pacing``
  (frame timing), ``messages`` (pure numpy-to-ROS 2 builders), ``transport`` (the node's Zenoh session and QoS),
  ``sinks`` (Zenoh, MCAP, Foxglove, ROS 2 DDS), ``backend`` (torch or onnxruntime renderer), ``node`` (the loop),
  ``recover`` (MCAP recovery), ``bench``;
- the client, the subpackage ``dds_node.client`` (the pyrealsense2-like reader), importing nothing of the server;
- ``wire``: what both agree on (ROS 2 type names, topics, CDR decoding, Zenoh keys, the sample attachment).

Needs the ``node`` extra (``pip install 'dds[node]'``: Zenoh, MCAP, Foxglove, rosbags, pyrealsense2); without it,
importing the package raises ``dds_model.base.extras.MissingExtra`` naming the extra (the CLI prints it in one line).
"""

# Imported first: it sets ORT_DISABLE_TELEMETRY=1 before the onnxruntime backend can import onnxruntime.
import dds_model  # noqa: E402, F401
from dds_model.base.extras import require

require("node", "dds_node (the virtual depth camera)")
