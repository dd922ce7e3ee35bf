# Replays camera poses at their own stamps: launch/poses/tabletop_sweep.csv is a capture folder's frames.csv
# (docs/formats.md, "Capture folders"; the depth column is not read) holding a 4 s hand-held sweep at 15 Hz across
# the tabletop scene. Point trajectory.path at any capture folder (or its frames.csv), e.g. one written by dds
# simulate, to replay its poses.
sensor: ../configs/sensors/kinect_v1.yaml
scene: ../configs/scenes/tabletop.yaml
backend: torch
seed: 0
trajectory: {kind: poses_file, path: poses/tabletop_sweep.csv, speed: 1.0, loop: true}
outputs:
  ir: true
  zenoh: {enabled: true, endpoint: tcp/127.0.0.1:7448}
  mcap: {enabled: true, path: ../out/replay_capture.mcap, overwrite: true}
