"""Identification from measured data, the core behind ``piezocal sweep``, ``collect`` and ``identify``:

* ``modes``: the plate's modes from a frequency sweep (the base mode to excite, its Q);
* ``collect``: the collect policy on a rig (the lag sweep, the full-range excitation);
* ``data``: the CSV that collect writes and identify reads, and the excitation itself;
* ``pso``: the search (PSO over the identifiable parameters, the polish, the data's noise floor);
* ``calibrate``: from a dataset to a profile with its provenance, and the fit's verdict.
"""
