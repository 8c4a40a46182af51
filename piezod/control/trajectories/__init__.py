"""Reference trajectories y_m(t) [nm] and their rates ẏ_m(t) [nm/s], for one axis or every axis of a
stage, validated before use. One model: every reference is a 1-D ``Trajectory`` (``base``); a stage
path maps axes to them.

* ``base`` — ``Trajectory``, ``StagePath``, ``TrajectoryError``, the size bounds
* ``checks`` — the spec-value checks (numbers, ranges, axes, fields) of every spec
* ``periodic`` — square, trapezoid (the seed's Trajectories 1 and 2), sine, triangle
* ``tables`` — staircase, point tables (from specs, arrays or CSV)
* ``spec`` — 1-D specs and files: ``from_spec``, ``load_trajectory``, ``named_or_file``
* ``raster``, ``spiral``, ``lissajous`` — the stage kinds, each with its spec builder
* ``stage`` — stage specs and files: ``stage_from_spec``, ``load_stage_path``, ``named_stage``
* ``limits`` — the one validator: ``TrajectoryLimits``, the loop's samples, ``validate`` (one
  axis) and ``validate_stage`` (each axis of a stage)

Import from its modules, or from ``piezod.control.trajectory`` (the 1-D names) and
``piezod.control.paths`` (the stage names), which re-export them.
"""
