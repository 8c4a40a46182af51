# Seed paper, Example 1: an unstable Bouc-Wen model (seed Fig. 7).
# gamma < 0 with beta + gamma = -1 < 0 puts it outside every class of Table 2. With the seed's
# input u = pi/2 sin t from z(0) = 0 the voltage x = pi/2 (1 - cos t) spans 0..pi V, and on the
# rising branch dz/dx = 1 + z^2, so z = tan x escapes at x = pi/2 V (t = pi/2 s).
# `piezocal check` exits 1 on this profile.
spec: 1
name: paper-example1
description: Seed Example 1, not BIBO stable (finite escape at x = pi/2 V).
source: "Chen et al., Example 1 (Fig. 7)"
units: {voltage: V, position: nm}
voltage_range_v: [0.0, 3.141592653589793]
z_init: 0.0
bouc_wen:
  alpha: 0.5
  k: 1.0
  D: 1.0
  A: 1.0
  beta: 0.5
  gamma: -1.5
  n: 2.0
