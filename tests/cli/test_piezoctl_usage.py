"""piezoctl as a new user meets it: the usage in --help is the parser's, --json goes before or
after the subcommand, replay says what to do on a headless machine, the text output keeps keys
and values apart, and the run index's paths resolve from any working directory."""

from __future__ import annotations

import io
import json
import os
import re
import sys
from contextlib import redirect_stdout
from pathlib import Path

import pytest

from piezod.cli import piezoctl
from piezod.runlog.disk import fit_path
from piezod.runlog.index import RunIndex
from piezod.testing import tied_run

PIEZOCTL = Path(sys.executable).parent / "piezoctl"


def subcommands() -> set[str]:
    p = piezoctl.build_parser()
    action = next(a for a in p._actions if isinstance(a, type(p._subparsers._group_actions[0])))
    return set(action.choices)


def test_the_usage_names_every_subcommand_and_nothing_else():
    doc = piezoctl.__doc__
    usage = doc[doc.index("COMMAND"):doc.index("--axis (or --stage)")]
    named = set()
    for line in usage.splitlines():
        if re.match(r"^ {4}[a-z]", line):  # a command's line: its first word (or "stop | hold | …")
            words = line.split()
            named.add(words[0])
            if re.fullmatch(r"[a-z]+( \| [a-z]+)+", line.strip()):
                named.update(words[::2])
    assert named == subcommands()
    assert "stream [SOURCE]" in usage and "--from" not in doc  # the source is positional
    help_text = piezoctl.build_parser().format_help()
    for name in subcommands():
        assert name in help_text


@pytest.mark.parametrize("argv", [["--json", "runs"], ["runs", "--json"], ["profile", "list", "--json"],
                                  ["--json", "profile", "list"], ["run", "square", "--follow", "--json"]])
def test_json_goes_before_or_after_the_subcommand(argv):
    assert piezoctl.build_parser().parse_args(argv).json is True


def test_without_json_the_output_is_text():
    assert piezoctl.build_parser().parse_args(["runs"]).json is False


def test_a_long_key_never_runs_into_its_value():
    out = io.StringIO()
    with redirect_stdout(out):
        piezoctl._print({"peak_voltage_v": 6.397, "rms_error_nm": 0.4, "x": {"a": 1}}, False)
    lines = out.getvalue().splitlines()
    assert [ln.split(None, 1)[0] for ln in lines] == ["peak_voltage_v", "rms_error_nm", "x"]
    assert lines[0].split(None, 1)[1] == "6.397" and json.loads(lines[2].split(None, 1)[1]) == {"a": 1}


def recorded_run(tmp_path: Path, axis: str = "x") -> str:
    index = RunIndex(tmp_path / "runs", axis)
    run_id = f"{axis}-20261214T101010-0001"
    index.started(run_id, axis, {"kind": "square"}, 0.1, {})
    index.rrd_path(run_id).write_bytes(b"")  # the viewer is never started in these tests
    return run_id


def test_replay_on_a_headless_machine_says_so_and_offers_web_and_print(tmp_path):
    run_id = recorded_run(tmp_path)
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    r = tied_run([str(PIEZOCTL), "replay", run_id, "--runs-dir", str(tmp_path / "runs")], env=env,
                 capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert "no display is available" in r.stderr and "--web" in r.stderr and "--print" in r.stderr
    assert "Traceback" not in r.stderr
    p = tied_run([str(PIEZOCTL), "replay", run_id, "--runs-dir", str(tmp_path / "runs"), "--print", "--web"],
                 env=env, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and p.stdout.startswith("rerun --serve-web --bind 127.0.0.1 ")


def test_replay_of_a_calibration_gives_the_viewer_its_fitted_model_too(tmp_path):
    run_id = recorded_run(tmp_path)
    rrd = RunIndex(tmp_path / "runs", "x").rrd_path(run_id)
    cmd = [str(PIEZOCTL), "replay", run_id, "--runs-dir", str(tmp_path / "runs"), "--print"]
    alone = tied_run(cmd, capture_output=True, text=True, timeout=60)
    assert alone.returncode == 0 and alone.stdout.split() == ["rerun", str(rrd)]
    fit_path(rrd).write_bytes(b"")  # the identification wrote the companion file
    both = tied_run(cmd, capture_output=True, text=True, timeout=60)
    assert both.returncode == 0 and both.stdout.split() == ["rerun", str(rrd), str(fit_path(rrd))]


def test_replay_of_an_unknown_run_lists_the_latest(tmp_path):
    recorded_run(tmp_path)
    r = tied_run([str(PIEZOCTL), "--json", "replay", "x-nope", "--runs-dir", str(tmp_path / "runs")],
                 capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no recording for run 'x-nope'" in r.stderr and "x-20261214T101010-0001" in r.stderr


def test_index_paths_resolve_from_any_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    run_id = recorded_run(Path("."))  # a relative runs_dir, as a config's ./runs
    index = RunIndex("runs", "x")
    # an index line from an older piezod, which stored the path as the daemon's cwd saw it
    with index.path.open("a") as fh:
        fh.write(json.dumps({"event": "started", "run_id": "x-old", "axis": "x", "file": "runs/x/x-old.rrd"}) + "\n")
    (tmp_path / "runs" / "x" / "x-old.rrd").touch()  # its file is there (one that is not: the file field says None)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    files = {r["run_id"]: r["file"] for r in RunIndex(tmp_path / "runs", "x").runs()}
    assert Path(files[run_id]).is_absolute() and Path(files[run_id]).exists()
    assert files["x-old"] == str(tmp_path / "runs" / "x" / "x-old.rrd")
