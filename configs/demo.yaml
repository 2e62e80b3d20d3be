# The built-in synthetic site: `relume run configs/demo.yaml`.
#
# Relative paths are resolved against the folder of this file (configs/), not the
# current directory. On the first run the inbox is empty, so relume writes the
# synthetic site into it (section `demo`), then runs every stage.
site:
  name: demo-rooftop
  latitude_deg: 47.3769      # Zurich
  longitude_deg: 8.5417
  north_heading_deg: 0.0     # world +z points north

paths:
  inbox: ../work/demo/inbox  # <inbox>/sky and <inbox>/city
  work: ../work/demo

cameras:
  sky:
    timezone: UTC
    patterns: ["*.bracket.json", "*.exr"]
  city:
    timezone: UTC
    patterns: ["*.bracket.json", "*.exr"]

probe:
  sphere: {centre_x: 63.5, centre_y: 63.5, radius: 57.6}   # where the demo writer puts it
  camera: perspective
  fov_deg: 16.0
  heading_deg: 0.0
  tilt_deg: 0.0
  grazing_cutoff_deg: 80.0
  latlong_height: 32         # sky maps 64 x 32
  fill_method: telea

pairing:
  tolerance_s: 30
  search_s: [-600, 600]

fit:
  model: smooth                 # the shared smooth transport; kernels: the paper's (the keys below)
  kernels: 25
  frame_weighting: sqrt_energy  # kernels' held-out rel. RMS on the demo scene before issue 20:
                                # 0.28 (sqrt_energy), 0.31 (none), 4.9 (energy)
  tile_size: 40
  workers: 2
  holdout_fraction: 0.15
  refine_min_new_pairs: 10

render:
  batch_size: 16
  sequences:
    - {kind: bars, name: bars, positions: 24}
    # the hard part, labelled: a real HDR map turned in azimuth, light no training sky had
    # (README: What the demo produces); the held-out skies below are what the method is for
    - {kind: rotation, name: courtyard, map: courtyard, steps: 12}
    - {kind: heldout, name: heldout}

export:
  fps: 12
  crf: 23
  operator: filmic
  study: {enabled: true}     # the report's crop study (error vs training frames, speed vs error,
                             # both models side by side): on in the demo (about a minute here),
                             # off by default for a real site, where it takes many minutes

ingest:
  settle: 0s                 # the demo writer finishes before ingest looks
  lock_timeout: 60s
  watch_interval: 60s

demo:                        # pipeline.demo_site.write_demo_site: 3 days, a frame every 20 min
  seed: 2004
  options: {days: 3.0, interval_s: 1200, sky_size: 128, sky_map_height: 64,
            city_height: 120, city_width: 160,
            # partly cloudy days: the sun lights the city from many positions, which is what
            # the fit learns directional light from (cover 0..1 has long overcast spells)
            cover_range: [0.05, 0.7],
            # 16 buildings, mostly diffuse with skyline shadows, glossy and subsurface; the
            # hard part is one mirror window and one refracting block (about 14% of the
            # pixels): they see single sky texels, so their sun glints are what the fit
            # predicts worst (the report flags them)
            scene_blocks: 16, scene_kind_weights: [0.45, 0.3, 0.0, 0.0, 0.25],
            # five exposures, the shortest 1/20000 s, so that the sun stays unclipped in
            # the sky photos of these sunnier days (a clipped sky is left out of the fit)
            sky_exposure_times_s: [5.0e-5, 5.0e-4, 5.0e-3, 5.0e-2, 0.5]}
