"""Scripts under experiments/ run with tiny arguments, so that none can rot unnoticed."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def load(relpath: str):
    spec = importlib.util.spec_from_file_location(Path(relpath).stem, ROOT / relpath)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_pendulum_landscape_tiny(tmp_path, capsys):
    load("experiments/pendulum/landscape.py").main(["--n", "3", "--out", str(tmp_path)])
    for name in ("landscape.png", "landscape_readings.png", "landscape.md", "landscape.npz"):
        assert (tmp_path / name).stat().st_size > 0, name
    md = (tmp_path / "landscape.md").read_text()
    assert md.count("## W_ini_reading") == 3 and "| structural | 25.08, 0.387, 1.0 |" in md
    data = np.load(tmp_path / "landscape.npz")
    assert data["literal_compressed_cd_k1"].shape == (3, 3) and len(data["ks"]) == 13
    # the paper's structural design scores the same here as in the benchmark's table (0.838763
    # at rtol 1e-11; the scan runs at rtol 1e-9)
    assert "| structural | 25.08, 0.387, 1.0 | 0.83876" in md


def test_pendulum_landscape_rejects_a_too_small_grid(tmp_path):
    with pytest.raises(SystemExit):
        load("experiments/pendulum/landscape.py").main(["--n", "2", "--out", str(tmp_path)])
