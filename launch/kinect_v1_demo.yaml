# The virtual Kinect V1 (docs/kinect_v1.md) looking at the tabletop scene from a camera that swings +-25 deg around the
# table every 30 s. Run: dds node --launch launch/kinect_v1_demo.yaml (stop with Ctrl-C; the MCAP is finalised).
# A 640 x 480 frame takes seconds on 2 CPU cores: the node publishes as fast as it renders, up to fps, and reports
# the achieved rate on /diagnostics and in its log.
sensor: ../configs/sensors/kinect_v1.yaml
scene: ../configs/scenes/tabletop.yaml
fps: 5.0
backend: torch
seed: 0
namespace: /camera
trajectory:
  kind: orbit
  centre_m: [0.0, 0.3, 1.4]     # the table top (world y points down)
  radius_m: 1.4
  height_m: 0.3                 # camera 0.3 m above the centre: at angle 0 it sits at the world origin
  period_s: 30.0
  arc_deg: 50.0                 # swing over +-25 deg (the wall behind the table is 6 m wide)
outputs:
  ir: true
  pointcloud: true
  color: true                   # rgb/image_raw (the Kinect's RGB camera) and depth_registered/image_raw
  tf: true
  world_z_up: true              # /tf_static: world (z up, REP 103) -> scene (this file's y-down frame)
  zenoh: {enabled: true, endpoint: tcp/127.0.0.1:7448}   # 7448: 7447 is the ROS 2 Zenoh router's
  # ROS 2 DDS: a stock ROS 2 on this machine sees /camera/... (ROS_DOMAIN_ID 0; discovery on 127.0.0.1 only,
  # see docs/node.md for the ROS 2 side's settings)
  ros2: {enabled: true, domain_id: 0, peers: [127.0.0.1]}
  mcap: {enabled: true, path: ../out/kinect_v1_demo.mcap, overwrite: true}
  foxglove: {enabled: false, port: 8765}   # enable, then open ws://127.0.0.1:8765 in Foxglove
