# Seed paper, Table 1, as printed (identified parameters of the rig's piezo plate).
# What it implies (docs/science.md#table-1-as-printed): over 0..10 V it gives y of about 7.0e5 in the output unit
# (k = 1.9567e5 "N/m" times 10 V times alpha): not nanometres, so the printed units are not
# coherent. D = 1.7339e-6 makes z relay-like: z0 = A/(beta + gamma) = 15.7 is reached within about
# 1e-4 V of a reversal, so the loop width is about 1e-5 of the range (hysteresis ratio 9.8e-6):
# almost linear. It is class I and simulates exactly (n = 1), so it is shipped for what it is:
# the published numbers. Do not use it as the simulator's default; lab-plate is.
spec: 1
name: paper-table1
description: Seed paper Table 1 as printed; incoherent units, nearly linear. For reference only.
source: "Chen et al., Nano-Scale Positioning Design with Piezoelectric Materials, Table 1"
units: {voltage: V, position: nm}
voltage_range_v: [0.0, 10.0]
z_init: 0.0
bouc_wen:
  alpha: 0.3575
  k: 1.9567e5
  D: 1.7339e-6
  A: 1.0
  beta: 0.0364
  gamma: 0.0272
  n: 1.0
