# The default device of the simulator and the daemon: a physically consistent class I plate.
# Derivation (docs/science.md#the-lab-plate-parameter-set): the demo set n = 1, A = D = 1, alpha = 0.7, beta = 0.024 /V,
# gamma = 0.016 /V over a 100 V span gives 12 % hysteresis; beta and gamma scale with 1/span, so
# over the 20 V span of +-10 V they become 0.12 /V and 0.08 /V. k = 18 nm/V sets the scale:
# the major loop's tips sit at -151.8 nm and +151.8 nm, which covers both seed trajectories
# (0..10 nm and +-100 nm) with 52 % margin. z0 = A/(beta + gamma) = 5 V.
# `piezocal check profiles/lab-plate.yaml` reproduces: class I, hysteresis ratio 0.120.
spec: 1
name: lab-plate
description: Simulated single-phase piezo plate, +-10 V drive, about 12 % hysteresis.
source: derived (docs/science.md#the-lab-plate-parameter-set demo set, rescaled to a 20 V span; k chosen for +-150 nm)
units: {voltage: V, position: nm}
voltage_range_v: [-10.0, 10.0]
z_init: 0.0
bouc_wen:
  alpha: 0.7      # share of the linear path
  k: 18.0         # nm/V
  D: 1.0
  A: 1.0
  beta: 0.12      # 1/V
  gamma: 0.08     # 1/V
  n: 1.0
# The plate is driven at its 215 kHz base mode, so the displacement follows the hysteresis output
# through the mode's envelope time constant tau = Q/(pi f0): piezocal sweep on the rig finds
# f0 = 214.9 kHz, Q = 39.7, tau = 58.8 us; the MSN-400 adds 2 samples at 100 kHz = 20 us.
dynamics:
  lag_s: 5.9e-5
  delay_s: 2.0e-5
