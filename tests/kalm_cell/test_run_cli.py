"""`kalm run`'s sim graph: what it launches, from the command line's options."""

from __future__ import annotations

import argparse

import pytest

from kalm_cell import run_cli


class FakeProcess:
    def __init__(self, cmd, **_):
        self.cmd = cmd

    def poll(self):
        return 0


def launched(monkeypatch, tmp_path, **options) -> list[str]:
    started = []
    monkeypatch.setattr(run_cli.subprocess, "Popen", lambda cmd, **kw: started.append(FakeProcess(cmd)) or started[-1])
    with run_cli.sim_graph(tmp_path, "drawer-open", tmp_path / "graph.log", 1000, **options):
        pass
    [process] = started
    return process.cmd


def test_the_camera_runs_at_the_trial_rate_unless_told(monkeypatch, tmp_path):
    assert f"camera_rate:={run_cli.TRIAL_CAMERA_RATE}" in launched(monkeypatch, tmp_path)
    assert "camera_rate:=30.0" in launched(monkeypatch, tmp_path, camera_rate=30.0)


def test_the_executive_watches_the_object_only_when_asked(monkeypatch, tmp_path):
    assert "watch_object:=false" in launched(monkeypatch, tmp_path)
    assert "watch_object:=true" in launched(monkeypatch, tmp_path, closed_loop=True)


def test_camera_rate_option_takes_positive_rates_only():
    parser = argparse.ArgumentParser()
    run_cli.add_arguments(parser)
    assert parser.parse_args(["skill", "--camera-rate", "30"]).camera_rate == 30.0
    assert parser.parse_args(["skill"]).camera_rate == run_cli.TRIAL_CAMERA_RATE
    with pytest.raises(SystemExit):
        parser.parse_args(["skill", "--camera-rate", "0"])


def test_perturb_options_make_the_trials_nudge(monkeypatch):
    from kalm_cell.cell_client import Perturb
    from kalm_runtime.errors import CliError

    parser = argparse.ArgumentParser()
    run_cli.add_arguments(parser)
    assert run_cli.perturb_option(parser.parse_args(["skill"])) is None
    assert run_cli.perturb_option(parser.parse_args(["skill", "--perturb", "execute", "--perturb-delay", "0.2"])) == \
        Perturb("execute", 0.2)
    assert run_cli.perturb_option(parser.parse_args(["skill", "--perturb", "approach"])) == Perturb("approach", 0.5)
    with pytest.raises(CliError, match="--perturb-delay -1.0: must be >= 0 s"):
        run_cli.perturb_option(parser.parse_args(["skill", "--perturb", "approach", "--perturb-delay", "-1"]))
    with pytest.raises(SystemExit):
        parser.parse_args(["skill", "--perturb", "grasp"])
