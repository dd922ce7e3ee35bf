# Matterport Pro2 (paper A.3; docs/formats.md, "Sensor presets"). Each of its three PrimeSense-class depth sensors
# stands in portrait:
# 1024 x 1280 px is the 5:4 PrimeSense IR resolution turned upright, the size at which f = 1075.43 px gives the
# usual ~60 deg field of view along the long side.
name: matterport_pro2
image: {width_px: 1024, height_px: 1280}
intrinsics: {fx_px: 1075.43, fy_px: 1075.43, cx_px: 511.5, cy_px: 639.5}
baseline_m: 0.075
depth_range_m: {min: 0.4, max: 8.0}
block_size_px: 11
eta_c: 1.5e12                  # paper's value (falloff eta_c / z_e^2, z_e in mm)
xi_m: 0.001
shadow_softness_m: 0.001
beta: 25.0
n_sub: 4
ambient: 0.0
noise: {mu_n: 0.0, sigma_n: 0.01}
pattern:
  source: generate
  width_px: 1100
  height_px: 1300
  tiles: [3, 3]
  fill: 0.11
  seed: 1
  focal_px: 900.0              # field of view 63 x 71 deg, wider than the portrait camera's 51 x 62 deg
matching: {window_px: 2.0, min_zncc: 0.6, band_rows: 32, zbuffer_range: false}
postprocess: {kind: none}
