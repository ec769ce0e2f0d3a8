"""Issue 13: what users see. The README's set-up, ``tsopt --help``, the README's config-group
table and MLflow metric list against what the code does, and the permissions of a run's files."""

from __future__ import annotations

import os
import re
import stat
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf

from tsopt.config import register_configs
from tsopt.studies.run import run

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
TINY = ["concept=controller", "optimizer=lbfgsb", "optimizer.maxiter=2", "system.model.t_end=4", "progress=false"]


def _cfg(overrides):
    register_configs()
    with initialize_config_module(config_module="tsopt.conf", version_base=None):
        return compose("config", overrides=overrides)


def _conf_groups() -> dict[str, list[str]]:
    """``{group: choices}`` from the YAML files of ``conf/``."""
    return {d.name: sorted(f.stem for f in d.glob("*.yaml")) for d in sorted((ROOT / "conf").iterdir())
            if d.is_dir() and list(d.glob("*.yaml"))}


def _conf_defaults() -> dict[str, str | None]:
    """``{group: default choice}`` of ``conf/config.yaml``'s defaults list."""
    entries = OmegaConf.to_container(OmegaConf.load(ROOT / "conf" / "config.yaml").defaults)
    return {k: v for e in entries if isinstance(e, dict) for k, v in e.items()}


def test_readme_says_to_activate_the_environment_before_the_first_bare_tsopt():
    first = re.search(r"(?<![\w/.-])tsopt(?= +[\w./-]+=| +-)", README)  # a command: tsopt key=value / tsopt -m
    activate = README.find("source .venv/bin/activate")
    assert first is not None
    assert 0 <= activate < first.start(), f"first bare tsopt at {README[first.start():first.start() + 40]!r}"


def test_help_names_tsopt_lists_the_groups_and_hides_the_schemas():
    script = Path(sys.executable).with_name("tsopt")
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "tsopt.cli"]
    proc = subprocess.run([*cmd, "--help"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    text = proc.stdout
    assert text.startswith("tsopt: "), text[:200]
    assert "_schema" not in text and "powered by Hydra" not in text
    lines = {line.split(":")[0]: line for line in text.splitlines() if re.match(r"^\w+: +\w", line)}
    defaults = _conf_defaults()
    for group, choices in _conf_groups().items():
        assert group in lines, f"group {group} missing from --help"
        listed = [c.strip() for c in lines[group].split(":", 1)[1].split(",")]
        assert [c.rstrip("*") for c in listed] == choices
        marked = [c.rstrip("*") for c in listed if c.endswith("*")]
        assert marked == ([defaults[group]] if defaults.get(group) else []), group


def test_readme_group_table_shows_every_choice_and_the_defaults():
    rows = re.findall(r"^\| `(\w+)` \| ([^|]+) \| ((?:[^|\\]|\\\|)+) \|", README, flags=re.M)
    table = {g: (d.strip(), c) for g, d, c in rows}
    defaults = _conf_defaults()
    for group, choices in _conf_groups().items():
        assert group in table, f"README's group table lacks {group}"
        default, listed = table[group]
        # the choices column names each choice in backticks first, then may explain it in parentheses
        named = re.findall(r"(?:^|, )`(\w+)`", listed)
        assert sorted(named) == choices, group
        assert default == (f"`{defaults[group]}`" if defaults.get(group) else "none"), group


def test_mlflow_child_run_holds_every_metric_the_readme_names(tmp_path):
    pytest.importorskip("mlflow")
    pytest.importorskip("sqlalchemy")
    from mlflow.tracking import MlflowClient

    child_list = re.search(r"a child run per optimization \((.*?)\)\.", README, flags=re.S)
    assert child_list is not None, "README's MLflow paragraph moved"
    metrics = re.findall(r"`(\w+)`", child_list.group(1))
    assert {"psi_best", "psi", "psi_tight", "wall_s"} <= set(metrics)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    with warnings.catch_warnings(record=True) as caught:  # under pytest's filters: only unfiltered ones
        record = run(_cfg([*TINY, "figures=false", "tracking=mlflow", f"tracking.uri={uri}",
                           "tracking.experiment=promises"]), output_dir=tmp_path / "run")
    client = MlflowClient(tracking_uri=uri)
    runs = client.search_runs([client.get_experiment_by_name("promises").experiment_id])
    child = next(r for r in runs if "mlflow.parentRunId" in r.data.tags)
    assert child.info.status == "FINISHED"
    missing = [m for m in metrics if m not in child.data.metrics]
    assert not missing, f"the README promises {missing} in each child run"
    assert child.data.metrics["psi_tight"] == pytest.approx(record["runs"][0]["psi_tight"], rel=1e-12)
    assert child.data.metrics["psi_initial_tight"] == pytest.approx(record["runs"][0]["psi_initial_tight"], rel=1e-12)
    deprecated = [str(w.message)[:120] for w in caught if issubclass(w.category, DeprecationWarning)]
    assert not deprecated


def test_run_directory_files_follow_the_umask(tmp_path):
    out = tmp_path / "run"
    old = os.umask(0o027)
    try:
        run(_cfg([*TINY, "plot_points=51"]), output_dir=out)
    finally:
        os.umask(old)
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in out.iterdir() if p.is_file()}
    assert {"results.json", "config.yaml", "provenance.json", "checkpoint.json", "history.csv"} <= set(modes)
    assert any(name.endswith(".png") for name in modes)
    assert {name: oct(m) for name, m in modes.items() if m != 0o640} == {}


def test_show_progress_prints_the_iterations_once(capsys):
    import io
    import logging

    import tsopt

    buf = io.StringIO()
    try:
        tsopt.show_progress(stream=buf)
        tsopt.show_progress(stream=buf)  # a second call replaces the handler instead of doubling the lines
        system = tsopt.ElasticPendulum(t_end=2.0)
        problem = tsopt.DesignProblem(system, tsopt.SquaredStateIntegral("theta"),
                                      tsopt.DesignSpace.for_concept(system, "controller"), name="controller")
        tsopt.LBFGSB(maxiter=2).minimize(problem)
    finally:
        logger = logging.getLogger("tsopt")
        for h in list(logger.handlers):
            if h.get_name() == "tsopt.show_progress":
                logger.removeHandler(h)
        logger.setLevel(logging.NOTSET)
    lines = [line for line in buf.getvalue().splitlines() if "[controller lbfgsb] iter" in line]
    assert [line.split("iter")[1].split()[0] for line in lines] == ["1", "2"], buf.getvalue()


def test_results_md_names_a_single_run_and_marks_lockstep_wall_times(tmp_path):
    run(_cfg([*TINY, "figures=false"]), output_dir=tmp_path / "single")
    md = (tmp_path / "single" / "results.md").read_text()
    assert md.startswith("# ElasticPendulum: controller concept, lbfgsb\n"), md.splitlines()[0]
    assert "lockstep" not in md
    run(_cfg(["experiment=pendulum_benchmark", "benchmark.concepts=[controller,structural]", "benchmark.optimizers=[cmaes]",
              "benchmark.optimizer_configs.cmaes.maxiter=2", "benchmark.optimizer_configs.cmaes.popsize=4",
              "system.model.t_end=4", "progress=false", "figures=false"]), output_dir=tmp_path / "bench")
    md = (tmp_path / "bench" / "results.md").read_text()
    assert md.startswith("# pendulum_benchmark (ElasticPendulum)\n")
    rows = [line for line in md.splitlines() if line.startswith("| controller | cmaes") or line.startswith("| structural | cmaes")]
    assert len(rows) == 2 and all("(lockstep group)" in r for r in rows), rows
    assert "controller/cmaes, structural/cmaes advanced together" in md


def test_readme_names_every_experiment():
    """The README's table of experiments lists every experiment config (each one's smoke test
    checks its run directory against the table: ``readme_promises.assert_readme_outputs``)."""
    from readme_promises import readme_experiments

    experiments = sorted(f.stem for f in (ROOT / "conf" / "experiment").glob("*.yaml"))
    assert sorted(readme_experiments()) == experiments
