"""Extending without editing the package: an installed distribution's entry points register its parts,
and the example script composes a closed loop by hand."""

import json
import runpy
import sys
from pathlib import Path

import pytest

from dynamics.learned.buffers import STRATEGIES
from experiments.cli import main

ROOT = Path(__file__).resolve().parents[1]

PLUGIN = '''
from dataclasses import dataclass

import numpy as np

from dynamics.learned.buffers import BaseStrategy


@dataclass
class LIFO(BaseStrategy):
    """Always store; drop the newest stored point."""

    def select(self, buffer, u):
        return int(np.argmax(buffer.arrival))
'''


@pytest.fixture
def installed_plugin(tmp_path, monkeypatch):
    """A distribution 'auv-lifo' on sys.path, as pip would leave it, with an auv.strategies entry point."""
    (tmp_path / "auv_lifo").mkdir()
    (tmp_path / "auv_lifo" / "__init__.py").write_text(PLUGIN)
    dist = tmp_path / "auv_lifo-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: auv-lifo\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[auv.strategies]\nlifo = auv_lifo:LIFO\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    STRATEGIES.load_plugins(force=True)
    yield
    STRATEGIES.unregister("lifo")
    sys.modules.pop("auv_lifo", None)


def test_an_installed_strategy_plugs_in_through_its_entry_point(installed_plugin, tmp_path, capsys, dagon_csv):
    assert "lifo" in STRATEGIES.names() and STRATEGIES.get("lifo").registry_name == "lifo"
    out = tmp_path / "r"
    code = main(
        [
            "replay",
            "--data",
            str(dagon_csv),
            "--strategy",
            "lifo,fifo",
            "--limit",
            "15",
            "--workers",
            "0",
            "--hidden",
            "8",
            "--members",
            "3",
            "--max-epochs",
            "3",
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    assert code == 0, capsys.readouterr().err
    s = json.loads((out / "ensemble/lifo/seed0/summary.json").read_text())
    assert s["retrains"] == 15 and s["dataset_use"] == 1.0  # it always stores, like FIFO
    assert "lifo" in (out / "table.md").read_text()


def test_a_broken_entry_point_is_one_line(tmp_path, monkeypatch, capsys):
    dist = tmp_path / "auv_broken-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: auv-broken\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[auv.strategies]\nbroken = no_such_module:Thing\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        STRATEGIES._plugins_loaded = False
        code = main(["replay", "--strategy", "broken"])
        err = capsys.readouterr().err
        assert code == 2 and "auv.strategies entry point 'broken'" in err and err.count("\n") == 1
    finally:
        STRATEGIES._plugins_loaded = True


def test_the_example_composes_a_closed_loop_by_hand(capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["compose.py", "75"])
    runpy.run_path(str(ROOT / "examples" / "compose.py"), run_name="__main__")
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("RMSE total after 60 s:")
    rmse = float(line.split(":")[1].split()[0])
    assert 0 < rmse < 0.02  # the learned linear MPC tracks the survey (PID's RMSE is about 0.01)
