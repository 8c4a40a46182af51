"""Read a run's .rrd back with Rerun's own reader (tests, tools): scalars per entity on the tick
timeline, the recording properties and the text log."""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field

import numpy as np
from rerun.chunk import RrdReader


@dataclass
class RunFile:
    recording_id: str
    application_id: str
    properties: dict
    scalars: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]  # entity → (tick, time_s, value)
    points: dict[str, tuple[np.ndarray, np.ndarray]]  # entity → (tick, (n, 2) positions)
    texts: list[str]
    timelines: set[str]
    static_points: dict[str, np.ndarray] = field(default_factory=dict)  # entity → (n, 2): logged static


def read_run(path) -> RunFile:
    """Everything in the file, in memory (for tests and tools: not for hour-long runs). A file
    without a footer (a killed writer's) is read by scanning it; Rerun's reader refuses a file cut
    mid-message (RuntimeError) until it is repaired (piezod/runlog/repair.py)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*no footer.*")  # expected of a crash's file
        reader = RrdReader(path)
    store = reader.recordings()[0]
    props: dict = {}
    scal: dict[str, list] = {}
    pts: dict[str, list] = {}
    static_pts: dict[str, np.ndarray] = {}
    texts: list[str] = []
    timelines: set[str] = set()
    for ch in reader.stream():
        rb = ch.to_record_batch()
        names = rb.schema.names
        path_ = ch.entity_path.lstrip("/")
        timelines.update(ch.timeline_names)
        if path_.startswith("__properties/"):
            key = path_.split("/", 1)[1]
            val = rb.column(names.index("value")).to_pylist()[0][0] if "value" in names else None
            try:
                props[key] = json.loads(val) if isinstance(val, str | bytes | bytearray) else val
            except json.JSONDecodeError:
                props[key] = val
            continue
        if "Scalars:scalars" in names:
            vals = np.array([v[0] for v in rb.column(names.index("Scalars:scalars")).to_pylist()], dtype=float)
            tick = np.asarray(rb.column(names.index("tick")).to_numpy(), dtype=np.int64)
            t = rb.column(names.index("time")).cast("int64").to_numpy() * 1e-9
            scal.setdefault(path_, []).append((tick, t, vals))
        elif "Points2D:positions" in names and "tick" not in names:
            rows = rb.column(names.index("Points2D:positions")).to_pylist()
            if rows and rows[-1]:  # the last static write wins
                static_pts[path_] = np.array(rows[-1], dtype=float)
        elif "Points2D:positions" in names:
            tick = np.asarray(rb.column(names.index("tick")).to_numpy(), dtype=np.int64)
            pos = np.array([p[0] for p in rb.column(names.index("Points2D:positions")).to_pylist()], dtype=float)
            pts.setdefault(path_, []).append((tick, pos))
        elif "TextLog:text" in names:
            texts += [v[0] for v in rb.column(names.index("TextLog:text")).to_pylist()]
    scalars = {}
    for k, parts in scal.items():
        tick = np.concatenate([p[0] for p in parts])
        order = np.argsort(tick, kind="stable")
        scalars[k] = (tick[order], np.concatenate([p[1] for p in parts])[order],
                      np.concatenate([p[2] for p in parts])[order])
    points = {}
    for k, parts in pts.items():
        tick = np.concatenate([p[0] for p in parts])
        order = np.argsort(tick, kind="stable")
        points[k] = (tick[order], np.concatenate([p[1] for p in parts])[order])
    return RunFile(recording_id=store.recording_id, application_id=store.application_id, properties=props,
                   scalars=scalars, points=points, texts=texts, timelines=timelines, static_points=static_pts)
