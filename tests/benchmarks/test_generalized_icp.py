"""The generalized-ICP benchmark runs and prints its table row."""

from __future__ import annotations

from benchmarks.generalized_icp import main


def test_it_times_both_ways_and_prints_one_row(capsys):
    assert main(["--source", "300", "--target", "200", "--repeats", "2"]) == 0
    row = capsys.readouterr().out.strip().splitlines()[-1]
    cells = [cell.strip() for cell in row.strip("|").split("|")]
    assert cells[0] == "300 x 200" and all(cell.endswith(" ms") and float(cell[:-3]) > 0 for cell in cells[1:])
