# Seed paper, Example 2: a stable Bouc-Wen model (seed Fig. 8).
# Class I (A > 0, beta + gamma = 0.6 > 0, beta - gamma = 0.4 >= 0): |z| <= z0 = (2/0.6)^(1/1.1)
# = 2.988 for every bounded input. Same input as Example 1: x = pi/2 (1 - cos t), 0..pi V.
spec: 1
name: paper-example2
description: Seed Example 2, class I, |z| <= z0 = 2.988.
source: "Chen et al., Example 2 (Fig. 8)"
units: {voltage: V, position: nm}
voltage_range_v: [0.0, 3.141592653589793]
z_init: 0.0
bouc_wen:
  alpha: 0.5
  k: 1.0
  D: 1.0
  A: 2.0
  beta: 0.5
  gamma: 0.1
  n: 1.1
