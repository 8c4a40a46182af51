"""The emulated vibrometer's Gaussian noise: xoshiro256** and Marsaglia's polar method, compiled.
The kernels live in piezod.model.twin (a compiled tick runs them); this module keeps their names."""

from piezod.model.twin import N_STATE, _next_u64, fill_normal, seed_state  # noqa: F401 - re-exported
