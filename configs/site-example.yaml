# A real site: copy this file, edit it, then `relume run my-site.yaml` once and put
# `relume ingest my-site.yaml` into cron (see README). Every key is checked: an
# unknown key or an impossible value stops relume before any work, naming the key.
#
# Relative paths are resolved against the folder of THIS file (not the current
# directory), so cron can start relume from anywhere.
#
# include: base.yaml        # optional: a base config (or a list); keys here override it

site:
  name: zurich-rooftop
  latitude_deg: 47.3769          # degrees north (solar position for the sun cross-check)
  longitude_deg: 8.5417          # degrees east
  north_heading_deg: 0.0         # compass bearing of world +z (the lat-long map's centre column)

paths:
  inbox: /data/relume/inbox      # captures arrive in <inbox>/<camera folder>/ (any depth)
  work: /data/relume/work        # catalog, outputs, logs, locks (see README: work directory)

cameras:
  sky:                           # the camera filming the chrome sphere
    folder: sky                  # under paths.inbox (or an absolute path); default: the camera name
    patterns: ["*.bracket.json", "*.exr", "*.hdr"]   # brackets are found by their sidecar
    timezone: Europe/Zurich      # IANA zone of the camera's clock (EXIF DateTime is local time)
    filename_time_pattern: "sky_%Y%m%d_%H%M%S"       # used when the file has no time metadata
    bracket:                     # stages.hdr.merge_brackets
      low: 0.01                  # raw values at or below: under the noise floor
      high: 0.95                 # raw values at or above: clipped
      read_noise: 0.002          # read-noise std, full-scale units
      shot_noise: 0.002          # photon-noise variance per unit value
      fit: origin                # origin | line (fit a black offset too)
    response: linear             # linear | path to a .npy/.csv inverse response curve (K,) or (K, 3)
    # capture:                   # OAK camera settings for `relume capture` (pipeline.capture.settings)
    #   exposures: {base_s: 0.0005, count: 4, ratio: 4.0}
    #   every: 2min
  city:                          # the camera filming the scene
    folder: city
    patterns: ["*.bracket.json", "*.exr", "*.hdr"]
    timezone: Europe/Zurich
    filename_time_pattern: "city_%Y%m%d_%H%M%S"
    response: linear

probe:                           # stages.unwrap.ProbeGeometry + output settings
  sphere: detect                 # detect (site calibration, relume calibrate) | {centre_x: 640.5, centre_y: 480.2, radius: 311.0} (px)
  detect:                        # stages.unwrap_detect.DetectParams: the site calibration
    min_radius_frac: 0.15        # radius range searched, fractions of the shorter image side
    max_radius_frac: 0.5
    max_frames: 64               # frames in the temporal median (evenly spaced)
    min_confidence: 0.5          # below: the unwrap stops with the reason instead of guessing
    search_px: 8.0               # per-frame rim check: window around the calibrated rim, px
    seed: 0
    glints: true                 # calibrate from the sun's glints where they suffice (stages.glints)
    max_glint_frames: 400        #   frames searched for glints (evenly spaced)
    glint_contrast: 100.0        #   a glint is this many times the sphere's median luminance
    min_glints: 10               #   glints needed ...
    min_glint_spread_deg: 20.0   #   ... whose sun directions span this angle (a few hours of sun)
    glint_sigma_px: 0.2          #   expected scatter of a glint's position, px (robust loss)
    glint_outlier_px: 1.0        #   further from the fit: an outlier
    rim_prior_px: 0.3            #   the rim's centre as a prior of the fit, standard deviation px
    max_rim_disagreement_px: 1.0 #   glints' centre further from the rim's: not trusted (rim kept)
    max_glint_sigma_px: 0.1      #   the glints replace the rim only at this standard error or better, px
    max_orientation_error_deg: 2.0  # glints further from the solar position (median, deg): warning
  camera: perspective            # perspective | orthographic
  fov_deg: 16.0                  # probe camera's horizontal field of view (perspective)
  # focal_px: 1800.0             # or the focal length in pixels (overrides fov_deg)
  view_bearing_deg: 0.0          # compass bearing the probe camera looks towards (camera -> sphere):
                                 #   0 = it looks north (stands south of the sphere); sets heading_deg
  # heading_deg: 0.0             # or the same as a world longitude (atan2(x, z)); give one of the two
  tilt_deg: 0.0                  # elevation of the view direction (negative: looking down)
  grazing_cutoff_deg: 80.0       # directions seen at a larger angle of incidence are invalid
  latlong_height: 128            # sky maps 256 x 128
  supersample: 4
  reflectance: 1.0
  occlusion_mask: null           # lat-long mask image of the camera's reflection; null: detect
  fill_method: telea             # telea | ns | pushpull

classify:                        # stages.classify.ClassifyThresholds (+ measure settings)
  check_sun: true                # compare the brightest spot with the solar position
  cone_deg: 3.0                  # half-angle of the sun cone, degrees (at least 1.5 map pixels)
  structure_window_deg: 8.0      # cloud-structure measure: window width, degrees
  structure_contrast: 0.08       #   RMS detail of natural-log luminance that counts as cloud
  structure_min_elevation_deg: 5.0   # lowest elevation measured, degrees
  structure_exclusion_deg: 12.0  #   and the cone left out around the sun, degrees
  min_energy_fraction: 0.003     # total energy below this share of the site's lit median: too_dark
  twilight_energy_fraction: 0.02 #   ... and below this share with the sun below
  twilight_sun_elevation_deg: -5.35  #   this apparent elevation (civil twilight, -6 geometric), degrees
  lit_fraction: 0.05             #   lit frames: energy above this share of the 95th percentile
  max_sun_fraction: 0.5          # share of the upper sky's light in the sun cone at or above: sun_only ...
  min_cloud_fraction: 0.015      #   ... unless this share of the sky is cloud-like
  max_sun_angle_deg: 10.0        # brightest spot further from the predicted sun (deg): broken
  max_nonfinite: 0               # more NaN/inf valid pixels: broken
  max_rim_shift_px: 1.5          # probe rim further from the site calibration (px): broken (bumped) when
                                 #   confirmed: persists in a neighbouring frame, glint off its place too,
  max_rim_resize_ratio: 0.3      #   and the radius changed by at most this share of the shift
  max_saturated_fraction: 0.01   # more clipped sky (solid-angle share): broken
  min_valid_fraction: 0.5        # less valid sphere (solid-angle share): broken
  reject_hidden_sun: true        # predicted sun in the blind spot / camera reflection (filled): broken

pairing:                         # stages.pair
  tolerance_s: 30                # largest time difference of a pair after the offset correction, s
  search_s: [-900, 900]          # city clock minus sky clock, searched range, s
  offset_override_s: null        # a known offset (s) skips the estimate
  step_s: 1.0                    # search grid step, s
  trend_window_s: 1800           # slow brightness trend removed before correlating, s
  refine: pairs                  # pairs (cameras shoot together) | peak (independent schedules)
  n_bootstrap: 50                # resamples for the offset's uncertainty
  seed: 0

fit:                             # which model, its settings, and distribution
  model: smooth                  # smooth (shared smooth transport, stages.smooth) | kernels (the paper's, the keys below)
  smooth:                        # stages.smooth.SmoothParams
    cell_rows: 16                # sky cells in latitude over the covered band
    cell_cols: 64                # ... and in longitude (5.625 degrees each)
    coverage: upper              # upper hemisphere | full sphere
    rank: 50                     # components of the shared basis (6 B per component and pixel)
    lambdas: [0.01, 0.03, 0.1, 0.3, 1.0]  # smoothness weights tried by leave-one-day-out cross-validation
    lam: null                    # a fixed smoothness weight instead of cross-validation
  kernels: 25                    # kernels per pixel (paper: 25)
  split: energy                  # energy (fast, the paper's rule) | exhaustive
  tolerance: 0.0                 # stop splitting a pixel at this relative residual (0: use all kernels)
  validation_fraction: 0.0       # share of frames held out to stop splitting early (0: off)
  frame_weighting: sqrt_energy   # sqrt_energy (frame rows divided by sqrt of sky energy) | energy | none
  spatial_correction: true       # paper §5.3
  correction_threshold: 0.05     # relative error above which a pixel is corrected
  correction_iterations: 4       # most neighbour-layout passes
  refine_positions: true         # then move kernels of still-bad pixels while the error drops
  refine_passes: 1               # most sweeps of that position refinement
  seed: 0                        # seed of the validation split
  tile_size: 32                  # city pixels per tile edge (unit of work and checkpoint)
  workers: 2                     # LocalCluster worker processes
  threads_per_worker: 1
  scheduler: null                # tcp://host:8786 to use an existing Dask cluster
  holdout_fraction: 0.15         # share of usable pairs kept out of the fit, for validation
  holdout_pairs: null            # or an exact number of held-out pairs
  refine_min_new_pairs: 10       # ingest refits when this many new usable pairs arrived
  mask: null                     # city-sized mask image (non-zero = fit); null: pixels that vary. Pixels clipped in any training frame are never fitted

render:
  batch_size: 16                 # frames per read of the field
  sequences:
    - {kind: bars, name: bars, orientation: vertical, positions: 64}   # the paper's bar sweep
    - {kind: rotation, name: sunset-turn, map: sunset, steps: 36}      # shipped map or EXR path
    - {kind: heldout, name: heldout}                                   # predicted vs actual

export:
  fps: 24
  crf: 18                        # H.264 CRF, lower = better
  operator: filmic               # linear | reinhard | reinhard2004 | filmic
  exposure: null                 # null: from each sequence's statistics
  report: true
  study:                         # the report's validation studies (pipeline.study), on a crop
    enabled: false               # off by default: refits a crop of the city a dozen times with the
                                 #   run's training / held-out pairs (minutes); true adds the study
    crop_px: 48                  # edge of the centred square crop, city pixels (clipped to the image)
    training_frames: [25, 50, 75, 100, 150, 200]   # Figure 7 sizes (with / without spatial
                                 #   correction); larger than available: dropped; all pairs: added
    seed: 0                      # phase of the evenly spaced training subsets
    settings:                    # speed against error: the fit with these changed, all training pairs
      - {kernels: 5}
      - {kernels: 10}
      - {kernels: 25}
      - {kernels: 5, split: exhaustive}     # exhaustive costs O(K^2) solves: small K only
      - {kernels: 10, split: exhaustive}
      - {kernels: 25, tolerance: 0.02}      # stop splitting at 2% relative residual

ingest:
  settle: 30s                    # a file unmodified this long is complete
  temp_suffixes: [".tmp", ".part", ".partial", ".crdownload", ".swp"]   # and dot-files: ignored
  lock_timeout: 60s              # wait this long for an overlapping run, then skip this pass
  watch_interval: 2min           # relume watch polling interval
  origin: inbox
