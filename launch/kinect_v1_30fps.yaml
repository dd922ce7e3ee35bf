# The virtual Kinect V1 at the device's 30 fps (issue #32), tabletop scene, the demo's swinging camera. Run:
# dds node --launch launch/kinect_v1_30fps.yaml (stop with Ctrl-C). The next frame's capture overlaps this frame's
# matching (overlap_capture, dds_node/overlap.py). A 640 x 480 frame takes longer than 33 ms on 2 CPU cores: frames
# then start late (at once, no burst to catch up) and /diagnostics and the log report the rate achieved (WARN below
# 95 % of 30) and the late frames counted since the start. On a machine other processes load, torch_threads: 1 can
# be several times faster (docs/node.md#frame-rate).
sensor: ../configs/sensors/kinect_v1.yaml
scene: ../configs/scenes/tabletop.yaml
fps: 30.0
backend: torch
seed: 0
namespace: /camera
overlap_capture: true
torch_threads: null            # torch's default (the cores)
status_period_s: 1.0
trajectory:
  kind: orbit
  centre_m: [0.0, 0.3, 1.4]
  radius_m: 1.4
  height_m: 0.3
  period_s: 30.0
  arc_deg: 50.0
outputs:
  ir: true
  pointcloud: false             # the point cloud's message costs a few ms a frame; on for the demo
  tf: true
  world_z_up: true
  zenoh: {enabled: true, endpoint: tcp/127.0.0.1:7448}
  mcap: {enabled: true, path: ../out/kinect_v1_30fps.mcap, overwrite: true}
