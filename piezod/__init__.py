"""piezod: hardware-in-the-loop controller for piezoelectric nano-positioning.

The method is the seed paper's (Chen et al., "Nano-Scale Positioning Design with Piezoelectric
Materials"): Bouc–Wen model (eq. 1) → PSO identification → BIBO stability check (Table 2) →
feedback-linearization tracking (eq. 5–8).
"""

__version__ = "0.1.0"

from piezod import _kernelcache

_kernelcache.configure()  # before any kernel compiles: numba's cache keyed by every piezod source file
