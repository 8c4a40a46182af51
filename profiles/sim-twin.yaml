# The simulated rig's own truth: what the plate in drivers/piezod_sim "really" is.
# The controller never reads this file; it uses lab-plate (or an identified profile), so closed-loop
# results on the twin are never circular. Compared with lab-plate the twin is a few per cent
# different in every identifiable number (alpha k = 12.65 vs 12.6 nm/V, rho = 0.232 vs 0.2 /V,
# sigma = 0.625 vs 0.6) and has n = 1.1 instead of 1.
# `piezocal check profiles/sim-twin.yaml`: class I, hysteresis ratio 0.132, reach +-151.7 nm.
spec: 1
name: sim-twin
description: True parameters of the simulated plate (driver sim). Not for controllers.
source: chosen (lab-plate perturbed by a few per cent, n = 1.1), 2026-12-12
units: {voltage: V, position: nm}
voltage_range_v: [-10.0, 10.0]
z_init: 0.0
bouc_wen:
  alpha: 0.68
  k: 18.6         # nm/V
  D: 1.0
  A: 1.0
  beta: 0.125
  gamma: 0.075
  n: 1.1
