# A ready 2-axis stage on the simulated rig: X and Y ticked in one loop (docs/daemon.md#stages).
#   piezod --config tools/config/sim-stage-xy.yaml
#   piezoctl --json run raster --follow        # or: lissajous, spiral, a YAML/CSV path file
# What an axis does not set it takes from the top level (driver, driver_config, profile,
# controller, safety). Each axis here is its own simulated plate and vibrometer channel.
stage: xy
driver: sim
profile: lab-plate
rate_hz: 10000
controller:
  kind: fl
axes:
  x:
    driver_config:
      sensor: {seed: 1}
  y:
    driver_config:
      sensor: {seed: 2}
      coupling: {x: 0.02}        # 2 % of X's motion appears on Y (a flexure's parasitic motion)
zenoh:
  listen: ["tcp/127.0.0.1:7447"]
runs_dir: ./runs
