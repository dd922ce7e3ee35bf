# Microsoft Kinect V1 with the paper's own values (A.3; docs/formats.md, "Sensor presets"), kept so the paper's
# setting stays reproducible.
# The shipped preset modelled on the real device is kinect_v1.yaml. Lengths in metres, image coordinates in pixels.
name: kinect_v1_paper
image: {width_px: 640, height_px: 480}
intrinsics: {fx_px: 572.41, fy_px: 572.41, cx_px: 319.5, cy_px: 239.5}
baseline_m: 0.075              # emitter at +x of the IR camera
depth_range_m: {min: 0.4, max: 4.0}
block_size_px: 9               # w
eta_c: 1.5e6                   # emitter intensity factor; falloff eta_c / z_e^2 with z_e in mm (paper's value)
xi_m: 0.005                    # shadow bias xi
shadow_softness_m: 0.001       # tau of the soft shadow sigmoid
beta: 15.0                     # softargmax inverse temperature
n_sub: 2                       # sub-pixel refinement: candidates every 1/2 px
ambient: 0.0                   # ambient IR, intensity units
noise: {mu_n: 0.0, sigma_n: 0.01}   # IR noise f_n(I) = I + eps * sigma_n + mu_n, intensity units
pattern:
  # Kinect-like generated pattern (3 x 3 tiles, 11 % fill, 633 x 495 spots). To use the real one:
  # {source: image, path: ../../dds_model/resources/kinect_pattern/kinect_v1_pattern_3x3.png, focal_px: 460.0}
  source: generate
  width_px: 633
  height_px: 495
  tiles: [3, 3]
  fill: 0.11
  seed: 0
  focal_px: 460.0              # emitter focal length in spots: field of view 69 x 57 deg, wider than the camera's
matching:
  window_px: 2.0               # local soft-argmax: Gaussian window (std, px) around the peak; 0: the paper's full softargmax
  min_zncc: 0.6                # validity threshold on the best ZNCC
  band_rows: 48                # rows per band (A.2)
  zbuffer_range: false
postprocess: {kind: none}
