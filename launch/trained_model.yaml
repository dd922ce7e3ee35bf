# The chain's last step (docs/cli.md, "One model, training to node"): the virtual camera running a trained model.
# model: is a dds export ONNX file (run as it is by onnxruntime) or a dds train checkpoint (exported in memory for
# onnxruntime); its sensor comes from the model. A sensor: given as well must be the model's own (same
# dds.sensor_hash).
# Run: dds node --launch launch/trained_model.yaml, then read frames with dds_node.client (see the README's example).
model: ../out/chain/model.onnx
scene: ../configs/scenes/tabletop.yaml
fps: 5.0
backend: onnxruntime
seed: 0
namespace: /camera
trajectory: {kind: static}
outputs:
  ir: true
  zenoh: {enabled: true, endpoint: tcp/127.0.0.1:7448}
  mcap: {enabled: true, path: ../out/chain/trained_model.mcap, overwrite: true}
