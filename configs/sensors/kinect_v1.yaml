# Microsoft Kinect V1 as the real device (docs/kinect_v1.md). Lengths in metres, image coordinates in pixels.
# Every value says where it comes from. The paper's own values (A.3) are in kinect_v1_paper.yaml.
# What this preset models and what it does not: docs/kinect_v1.md; measured against Nguyen 2012 and the
# real NYU frame by `dds noise-study` (docs/images/noise_study.png).
name: kinect_v1
image: {width_px: 640, height_px: 480}     # the device's depth / IR stream (paper A.3)
# f = f*b / b of the device's own disparity lattice: 1/8 px of disparity is 0.1042/36000 per mm in 1/z
# (dds_model/resources/kinect_depth_levels, PrimeSense's table), so f*b = 43,186 px mm and f = 575.8 px at b = 75 mm.
intrinsics: {fx_px: 575.8157, fy_px: 575.8157, cx_px: 319.5, cy_px: 239.5}
baseline_m: 0.075              # emitter at +x of the IR camera (paper A.3; the device's 7.5 cm)
# Nearest as the paper's A.3. Farthest as the device's drivers report it: libfreenect drops metric depth from
# 10,000 mm (DEPTH_MAX_METRIC_VALUE, FREENECT_DEPTH_MM_MAX_VALUE); the real NYU frame in the data has 19.5 % of its
# pixels beyond 4 m (to 6.7 m), where the paper's 4.0 m made holes. What a far surface gives is the model's own:
# the lattice's steps grow as z^2 (10 cm at 6 m), and dim spots fall below the validity threshold.
depth_range_m: {min: 0.4, max: 10.0}
block_size_px: 9               # correlation window 9 x 9 (paper A.3; the window Smisek et al. 2011 infer from the IR-depth shift)
eta_c: 1.5e6                   # emitter intensity factor (paper A.3; DDS's intensity units, see ir_noise.counts_per_unit)
xi_m: 0.005                    # shadow bias xi (paper A.3)
shadow_softness_m: 0.001       # tau of the soft shadow sigmoid
beta: 15.0                     # softargmax inverse temperature (paper A.3)
# References every 1/4 px: the chip reports 1/8 px (the lattice below); with 1/2 px references the soft-argmax locks
# onto the references' grid: the spread of a wall's depth swings by up to x1.8 between distances 0.25 m apart.
n_sub: 4
ambient: 0.0                   # ambient IR: none indoors (the device's band-pass filter)
# The sensor's read noise is ir_noise's Landau model below; the paper's extra normal noise is off.
noise: {mu_n: 0.0, sigma_n: 0.0}
pattern:
  # Kinect-like generated pattern (3 x 3 tiles, 11 % fill, 633 x 495 spots: the real pattern's statistics, docs/formats.md).
  # The real one ships with the package (dds_model/resources/kinect_pattern, BSD 3-clause); from this folder in a checkout:
  # {source: image, path: ../../dds_model/resources/kinect_pattern/kinect_v1_pattern_3x3.png, focal_px: 460.0}
  source: generate
  width_px: 633
  height_px: 495
  tiles: [3, 3]
  fill: 0.11
  # No two spots touch, not even diagonally, as in the real pattern (none of its 34,749 spots has a lit neighbour):
  # the spots spread evenly, which halves the spread of spots per 7 x 7 window (real 1.1, no gap 2.2, gap 1 1.4).
  min_gap_cells: 1
  seed: 0
  focal_px: 460.0              # emitter focal length in spots: field of view 69 x 57 deg, wider than the camera's
matching:
  window_px: 2.0               # local soft-argmax: Gaussian window (std, px) around the peak (docs/simulation.md)
  # Validity threshold on the best ZNCC: how the chip gives up on weak or stretched texture. Physics leaves it free.
  # Every hole of the real NYU frame's floor is the shadow or occlusion of an object on it (its bare floor has none,
  # noise_study's nyu_bare_floor_holes); 0.84 leaves 2 % of the simulated bare floor without depth and keeps the
  # lateral noise at a turned plate's edge within Nguyen's bounds at every angle (0.80 / 0.82: up to x1.8 / x1.7 at 40 deg).
  min_zncc: 0.84
  band_rows: 48                # rows per matching band (A.2)
  # Search the frame's z-buffer range only (paper 3.1.1): keeps the 1/4 px references within 1.5x the cost of a
  # 1/2 px full search (dds bench); changes 0.25 % of the tabletop's pixels.
  zbuffer_range: true
  # And each pixel only the z-buffer range of its own 9 x 9 block, 3 px wider on both sides (1.5 x the soft-argmax
  # window's std): the matcher computes a tile's candidates only where one of its pixels searches them, x2.2 less
  # time at 640 x 480 (dds bench's stage table); on the tabletop 0.006 % of the pixels change validity and 0.04 %
  # their depth by more than 1 mm (against the frame's window alone).
  zbuffer_local_px: 3.0
  # Later passes (paper 4.1's block skewing; dds_model/sim/slanted_rematch.py): a fronto-parallel 9 x 9 block on a slanted
  # surface compares dots that no longer line up (at 1.5 m and 70 deg its ends are 1.1 px of disparity apart), so its
  # ZNCC falls below the threshold on most of such a wall and where it stays above, the dots' layout pulls its
  # disparity about. Each pixel of a steep neighbourhood is matched again with blocks slanted along the plane fitted
  # over 15 x 15 px, twice (the second refits the planes on the first's results). With the slope pass alone (the
  # re-centring of sim/recentre.py, the previous preset) a wall at 1.5 m is x1.1 / x1.2 / x1.7 of Nguyen at 50 / 60 / 70
  # deg with two thirds of the 70 deg wall without depth, and a turned plate's edge x3.3 at 60 deg; the device stays
  # near its fronto-parallel noise.
  slope_window_px: 15
  slanted_rematch: true
postprocess: {kind: none}
extensions:
  # Landau et al. 2016's IR model in 10-bit counts: speckle ~ Gamma(k, scale) x image, read noise N(-0.126, 10.4).
  ir_noise:
    # Speckle shape k = the speckle grains a pixel integrates, (pixel / grain)^2 with grain = 2.44 lambda N: the IR
    # lens's f-number N is not published, so physics leaves k free between about 3 (f/3.0) and 9 (f/1.7) at
    # 830 nm and the binned 10.4 um pixel. Fitted to the real NYU frame's floor (its noise per 0.25 m band, the
    # residual minus its local mean): 8 gives x1.01 .. x1.14 of the real floor from 2.25 to 3.75 m; Landau et al.'s
    # 4.54 (their unit's measurement, f/2.4) gives x1.2 .. x1.4 there, and x1.2 .. x1.3 of Nguyen on a fronto wall.
    speckle_shape: 8.0
    speckle_scale: 0.111       # mean k x scale = 0.89 as Landau et al.'s (ZNCC does not see the mean)
    read_mean_counts: -0.126   # Landau et al. 2016
    read_sigma_counts: 10.4    # Landau et al. 2016
    # Exposure: counts per DDS intensity unit (free: eta_c's units are the paper's). It sets the read noise against
    # the spots, which matters only far away: chosen on the real NYU frame's bare floor, which keeps depth in every
    # 0.25 m band out to 5.6 m (no hole). The share of the simulated bare floor without depth at 4.6 / 5.1 / 5.4 m:
    # 0.26 / 0.68 / 0.95 at 8000 (the value while the range ended at 4 m), 0.06 / 0.23 / 0.32 at 16000,
    # 0.04 / 0.08 / 0.17 at 32000, 0.03 / 0.06 / 0.13 at 64000; the local noise per band stays within x0.82 .. 1.17 of
    # the real from 2.4 to 5.6 m at 32000, and the bands nearer than 4 m move by 2 % at most from 8000.
    counts_per_unit: 32000.0
    full_scale_counts: 0.0     # no ADC clipping: at this exposure a 10-bit clip would cut the spots beyond 1.5 m
  # The device's 1/8 px disparity lattice with its phase and PrimeSense's mm flooring: the emitted depths are the
  # real device's values (dds_model/resources/kinect_depth_levels: z_mm = floor(1 / (1/1200 - n 0.1042/36000))).
  # focal_px: the f the lattice is defined at (the table's f b = 43,186 px mm), so a recalibrated fx keeps the
  # device's values (at 582.6 px the same steps and offset in the sensor's pixels would emit others).
  disparity_quantization: {steps_per_px: 8, offset_px: 0.11348, depth_rounding: floor, focal_px: 575.8157}
  # The unit's own smooth disparity error (dds_model/sim/extensions/unit_distortion.py; examples/unit_distortion.py):
  # one pattern in disparity whatever the depth (Herrera et al. 2012; Redwood's real PrimeSense unit: its slices
  # from 3 to 7 m correlate 0.95 .. 0.98), so its depth error grows as z^2. Fitted to the real NYU frame's floor
  # refitted to a plane: its smooth part (31 x 31 px local mean) is 0.081 px, half-correlated at 44 px; the seeded
  # field measured the same way on the floor gives 0.88 x sigma_px (0.64 .. 1.22 over 16 units) half-correlated at
  # 41 / 46 px for lengths 0.06 / 0.07. Floors are flat to a few mm (0.01 .. 0.02 px here): the rest is the unit's.
  # With it the simulated floor's whole residual is x0.71 .. 1.02 of the real per 0.25 m band (x0.62 .. 0.97
  # without). unit_seed draws the unit (a dataset can draw many); 0 was taken before any was looked at. The noise
  # study's walls measure the noise around the unit's response (noise_study.unit_response), as per-pixel errors do.
  unit_distortion: {unit_seed: 0, sigma_px: 0.09, length: 0.065}
