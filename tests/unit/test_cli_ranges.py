"""``--range -10:10`` reaches piezocal and piezoctl as a range, not as an unknown option."""

import pytest

from piezod.cli import join_ranges
from piezod.cli.piezocal import build_parser as piezocal_parser
from piezod.cli.piezoctl import build_parser as piezoctl_parser


@pytest.mark.parametrize(("argv", "want"), [
    (["collect", "--range", "-10:10", "--out", "x.csv"], ["collect", "--range=-10:10", "--out", "x.csv"]),
    (["collect", "--range=-3:4"], ["collect", "--range=-3:4"]),
    (["collect", "--range", "0:5"], ["collect", "--range", "0:5"]),
    (["collect", "--range", "--json"], ["collect", "--range", "--json"]),  # no value: argparse says so
    (["--range"], ["--range"]),
])
def test_join_ranges(argv, want):
    assert join_ranges(argv) == want


def test_both_clis_take_a_negative_range():
    a = piezocal_parser().parse_args(join_ranges(["collect", "--range", "-10:10", "--out", "x.csv"]))
    assert a.range == "-10:10"
    b = piezoctl_parser().parse_args(join_ranges(["calibrate", "--range", "-8:8"]))
    assert b.range == "-8:8"
