"""Issue 10: tsopt-gather never crashes on one bad job, and counts failed simulations of
simulation studies (the tether runs). Issue 22: non-UTF-8 names, a directory with no run,
numbers written as strings, an output directory that cannot be written."""

from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module

from tsopt.config import register_configs
from tsopt.studies.run import run
from tsopt.studies.tracking.gather import FIELDS, gather, main, write_gathered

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


# -- issue 22, item 7: names, empty directories, string numbers, unwritable output ----------
def test_a_non_utf8_directory_name_is_a_readable_row_and_the_tables_are_written(tmp_path, capsys):
    sweep = tmp_path / "multirun"
    _job(sweep, "0", results_json=json.dumps(GOOD))
    bad = os.fsencode(sweep) + b"/bad\xff"  # a name no UTF-8 decoder accepts (Linux allows any bytes)
    os.mkdir(bad)
    with open(bad + b"/results.json", "w") as fh:
        fh.write(json.dumps(GOOD))
    lone = {**GOOD, "runs": [{**GOOD["runs"][0], "stop_reason": "\udcff"}]}  # valid JSON, no UTF-8 text
    _job(sweep, "c", results_json=json.dumps(lone))
    assert main([str(sweep)]) == 0
    written = list(csv.DictReader(io.StringIO((sweep / "gathered.csv").read_bytes().decode("utf-8"))))
    assert [(Path(r["run_dir"]).name, r["status"]) for r in written] == [
        ("0", "completed"), ("bad\\xff", "completed"), ("c", "completed")]
    assert written[2]["stop_reason"] == "\\udcff"
    assert "bad\\xff" in (sweep / "gathered.md").read_bytes().decode("utf-8")
    capsys.readouterr()
    assert main([os.fsdecode(bad)]) == 0  # the summary line names the output path readably too
    assert "bad\\xff" in capsys.readouterr().out


def test_an_empty_directory_is_a_one_line_error_and_writes_nothing(tmp_path, capsys):
    empty = tmp_path / "multirun"
    (empty / "not-a-job").mkdir(parents=True)
    assert main([str(empty)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert f"no runs below {empty} (no results.json, failed.json, provenance.json or .hydra/config.yaml)" in err
    assert not list(empty.glob("gathered.*"))
    csv_path, md_path = write_gathered([], tmp_path / "api")  # the Python API writes valid header-only tables
    assert csv_path.read_text().splitlines() == [",".join(FIELDS)]
    header, rule = md_path.read_text().splitlines()
    assert header.startswith("| run_dir | status |") and rule.count("---|") == header.count(" | ") + 1


def test_string_numbers_are_numbers_and_a_non_number_is_corrupt_naming_the_key(tmp_path, capsys):
    sweep = tmp_path / "multirun"
    as_strings = {**GOOD["runs"][0], "psi": "0.6", "n_simulations": "5", "n_failed": "0"}  # hand-edited or another tool
    _job(sweep, "0", results_json=json.dumps({**GOOD, "runs": [as_strings]}))
    _job(sweep, "1", results_json=json.dumps({**GOOD, "runs": [{**as_strings, "n_failed": "lots"}]}))
    _job(sweep, "2", results_json=json.dumps({"experiment": "tss_swing", "runs": [], "n_failed": "0", "failed": False}))
    _job(sweep, "3", results_json=json.dumps({"experiment": "tss_swing", "runs": [], "n_failed": "2", "reasons": ["x"]}))
    rows = {Path(r["run_dir"]).name: r for r in gather(sweep)}
    assert rows["0"]["status"] == "completed" and (rows["0"]["n_failed"], rows["0"]["psi"], rows["0"]["n_simulations"]) == (0, 0.6, 5)
    assert rows["1"]["status"] == "corrupt" and "'n_failed'" in rows["1"]["error"] and "'lots'" in rows["1"]["error"]
    assert rows["2"]["n_failed"] == 0 and not rows["2"].get("error")
    assert rows["3"]["n_failed"] == 2 and rows["3"]["error"] == "simulation failed: x"
    assert main([str(sweep)]) == 0
    assert "4 rows (1 failed, corrupt or incomplete; 1 completed with failed simulations)" in capsys.readouterr().out


@pytest.mark.parametrize("where", ["read-only DIR", "--out below a regular file"])
def test_an_unwritable_output_is_one_line_suggesting_out(tmp_path, capsys, where):
    sweep = tmp_path / "multirun"
    _job(sweep, "0", results_json=json.dumps(GOOD))
    if where == "read-only DIR":
        sweep.chmod(0o500)
        if os.access(sweep, os.W_OK):  # root writes anyway; the other case covers root
            sweep.chmod(0o700)
            pytest.skip("running as root: a mode 0o500 directory is writable")
        out, argv = sweep, [str(sweep)]
    else:
        (tmp_path / "file").write_text("")
        out = tmp_path / "file" / "tables"
        argv = [str(sweep), "--out", str(out)]
    try:
        assert main(argv) == 2
    finally:
        sweep.chmod(0o700)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert f"cannot write gathered.csv and gathered.md into {out}" in err and "--out OTHER_DIR" in err
    assert not list(sweep.glob("gathered.*")) and not list(sweep.glob(".gathered.*"))


def test_symlink_loops_and_big_junk_files_are_gathered(tmp_path, capsys):
    sweep = tmp_path / "multirun"
    _job(sweep, "0", results_json=json.dumps(GOOD))
    (sweep / "0" / "up").symlink_to("..")
    (sweep / "self").symlink_to(".")
    (sweep / "a").symlink_to("b")
    (sweep / "b").symlink_to("a")
    (sweep / "dangling").symlink_to("nowhere")
    junk = _job(sweep, "1")
    (junk / "results.json").write_bytes(os.urandom(8 << 20))  # 8 MiB of random bytes where JSON belongs
    (sweep / "0" / "checkpoint.bin").write_bytes(os.urandom(8 << 20))  # big files that are no record: ignored
    rows = {Path(r["run_dir"]).name: r for r in gather(sweep)}
    assert {k: r["status"] for k, r in rows.items()} == {"0": "completed", "1": "corrupt"}
    assert "UnicodeDecodeError" in rows["1"]["error"] and len(rows["1"]["error"]) < 1000
    assert main([str(sweep)]) == 0
    assert "2 rows (1 failed, corrupt or incomplete" in capsys.readouterr().out
