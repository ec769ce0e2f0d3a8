"""Issue 10: tsopt-gather never crashes on one bad job, and counts failed simulations of
simulation studies (the tether runs)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from hydra import compose, initialize_config_module

from tsopt.config import register_configs
from tsopt.studies.run import run
from tsopt.studies.tracking.gather import gather, main

GOOD = {"experiment": "single", "status": "completed", "runs": [
    {"concept": "global", "optimizer": "lbfgsb", "psi": 0.6, "psi_initial": 2.0, "n_simulations": 5,
     "n_gradients": 5, "n_failed": 0, "wall_s": 1.0, "stop_reason": "ok", "params": {"c": 20.0}}]}


def _job(root: Path, name: str, **files: str) -> Path:
    d = root / name
    d.mkdir(parents=True)
    for fname, text in files.items():
        (d / fname.replace("_json", ".json")).write_text(text)
    return d


def test_bad_jobs_are_corrupt_rows_and_the_good_rows_are_written(tmp_path, capsys):
    sweep = tmp_path / "multirun"
    _job(sweep, "0", results_json=json.dumps(GOOD))
    _job(sweep, "1", results_json='{"experiment": "single", "runs": [')  # killed while written by hand
    _job(sweep, "2", results_json="null")
    (_job(sweep, "3") / "results.json").mkdir()  # a folder where the file belongs
    _job(sweep, "4", results_json=json.dumps({"runs": [None]}))
    _job(sweep, "5", results_json=json.dumps(GOOD), failed_json=json.dumps({"error": "ValueError: boom"}))
    _job(sweep, "6", failed_json="[]")
    rows = {Path(r["run_dir"]).name: r for r in gather(sweep)}
    assert {k: r["status"] for k, r in rows.items()} == {"0": "completed", **{str(i): "corrupt" for i in range(1, 7)}}
    assert "JSONDecodeError" in rows["1"]["error"]
    assert "holds NoneType, not a JSON object" in rows["2"]["error"]
    assert "IsADirectoryError" in rows["3"]["error"]
    assert "side by side" in rows["5"]["error"] and "boom" in rows["5"]["error"]
    assert main([str(sweep)]) == 0
    assert "7 rows (6 failed, corrupt or incomplete" in capsys.readouterr().out
    written = list(csv.DictReader((sweep / "gathered.csv").open()))
    assert [r["status"] for r in written] == ["completed"] + ["corrupt"] * 6
    assert written[0]["psi"] == "0.6" and written[0]["param.c"] == "20.0"


def test_a_file_instead_of_a_directory_is_a_clear_error(tmp_path, capsys):
    f = _job(tmp_path, "run", results_json=json.dumps(GOOD)) / "results.json"
    assert main([str(f)]) == 2
    err = capsys.readouterr().err
    assert "is a file, not a run or multirun directory" in err and str(f.parent) in err


def test_a_tether_run_whose_simulation_failed_is_counted(tmp_path):
    register_configs()
    with initialize_config_module(config_module="tsopt.conf", version_base=None):
        cfg = compose("config", overrides=["experiment=tss_swing", "system.n=2", "system.model.t_end=40",
                                           "solver.max_steps=3", "analysis.convergence_horizon=0", "figures=false",
                                           "progress=false"])
    record = run(cfg, tmp_path)
    assert record["failed"] and record["n_failed"] == 1
    (row,) = gather(tmp_path)
    assert row["status"] == "completed" and row["n_failed"] == 1
    assert row["error"].startswith("simulation failed: ") and "max_steps=3" in row["error"]
