"""Studies driven by a composed config: single optimization runs and benchmarks (concepts x optimizers).

``run(cfg)`` is a plain function: the Hydra entry point calls it, and so do tests and scripts.
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from hydra.utils import get_method, instantiate
from omegaconf import DictConfig, OmegaConf

from tsopt.criteria import AbstractCriterion, AbstractMultiCriterion, UntilEvent
from tsopt.dynamics.base import AbstractSystem
from tsopt.integrate import Solver, simulate
from tsopt.optim import DesignProblem, OptimizationResult, minimize_lockstep, psi_and_reasons_at_many
from tsopt.optim.gradients import check_sensitivity
from tsopt.optim.multicriteria import criteria_at_many
from tsopt.params import GROUPS, DesignSpace, design_parameters
from tsopt.studies.report import StudyReport, best_per_concept
from tsopt.studies.report import tight as tight_psi
from tsopt.studies.rundir import (
    CHECKPOINT,
    RunDirError,
    RunDirLock,
    check_same_code,
    check_same_config,
    config_items,
    empty_checkpoint,
    load_checkpoint,
    resume_history,
    save_checkpoint,
    stored_config,
)
from tsopt.studies.termination import check as check_terminated
from tsopt.studies.termination import pending
from tsopt.studies.tracking.records import (
    TEMPORARY,
    AbstractTracker,
    HistoryCSV,
    NullTracker,
    ObservedTracker,
    code_version,
    provenance,
    write_atomic,
    write_json,
)

log = logging.getLogger("tsopt")


def _output_dir(output_dir) -> Path:
    if output_dir is None:
        try:
            from hydra.core.hydra_config import HydraConfig

            output_dir = HydraConfig.get().runtime.output_dir
        except ValueError:  # not inside a Hydra app
            output_dir = os.getcwd()
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    return out


def build(cfg: DictConfig) -> tuple[AbstractSystem, AbstractCriterion, Solver, Solver]:
    """System, criterion, optimization solver and tight re-evaluation solver of a config."""
    device = str(cfg.device)
    _check_cuda(device)
    solver: Solver = instantiate(cfg.solver)
    check_sensitivity(cfg.sensitivity.method, solver)
    system: AbstractSystem = instantiate(cfg.system.model).to(device)
    criterion: AbstractCriterion = instantiate(cfg.system.criterion)
    if cfg.system.get("final_condition") is not None:  # eq. (3): psi at the event, not at t_end
        criterion = UntilEvent(criterion, instantiate(cfg.system.final_condition))
        criterion.bind(system)  # a misspelled state fails here, before any run starts
    tight = Solver(backend="auto", method="DOP853", rtol=float(cfg.tight.rtol), atol=float(cfg.tight.atol), key="tight")
    return system, criterion, solver, tight


def _check_cuda(device: str) -> None:
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device={device} but torch sees no CUDA device; use device=cpu")


def _problem(system, criterion, solver, cfg, name: str, groups: Sequence[str]) -> DesignProblem:
    for g in groups:
        if g not in GROUPS:
            raise ValueError(f"concept '{name}': group '{g}' is unknown; allowed: {list(GROUPS)}")
    space = DesignSpace(system, groups)
    constraints = [OmegaConf.to_container(c, resolve=True) for c in cfg.get("constraints") or []]
    return DesignProblem(
        system, criterion, space, solver, sensitivity=cfg.sensitivity.method,
        fd_step=float(cfg.sensitivity.fd_step), name=name, constraints=constraints,
    )


START_KINDS = ("nominal", "random")


def _start(cfg, problem: DesignProblem) -> np.ndarray:
    """The scaled start of a problem: the nominal design, or a seeded uniform draw (``start``)."""
    kind = str(cfg.start.kind)
    if kind not in START_KINDS:
        raise ValueError(f"start.kind='{kind}' is unknown; allowed: {list(START_KINDS)}")
    if kind == "nominal":
        return problem.space.start()
    _integer_at_least_one("start.seed", cfg.start.seed)
    return problem.space.random_start(int(cfg.start.seed))


def _label(concept: str, optimizer: str) -> str:
    return f"{concept}/{optimizer}"


class _Checkpoint:
    """``checkpoint.json`` of a study (data only, see :mod:`tsopt.studies.rundir`): finished results and
    optimizer states, tagged with the config they belong to, saved atomically."""

    def __init__(self, out: Path, data: dict) -> None:
        self.out, self.data = out, data

    def save(self) -> None:
        save_checkpoint(self.out, self.data)


def _run_all(cfg, system, criterion, solver, jobs, lockstep: bool, callbacks, ckpt: _Checkpoint, tracker):
    """Run (concept, groups, optimizer name, optimizer cfg) jobs; CMA-ES ones in lockstep."""
    results: dict[int, OptimizationResult] = {}
    problems: dict[int, DesignProblem] = {}
    cma_runs = []
    every = int(cfg.checkpoint_every)
    for i, (concept, groups, opt_name, opt_cfg) in enumerate(jobs):
        problems[i] = pr = _problem(system, criterion, solver, cfg, concept, groups)
        pr.x0 = x0 = _start(cfg, pr)
        opt = instantiate(opt_cfg)
        name = opt_name or opt.name
        label = _label(concept, name)
        if label in ckpt.data["done"]:
            results[i] = OptimizationResult(**ckpt.data["done"][label])
            continue
        # history rows and tracker metrics under the run's own name (a benchmark's optimizer key)
        pr.callbacks = [lambda c, _o, e, cb=cb, name=name: cb(c, name, e) for cb in callbacks]
        tracker.start_run(concept, name, pr.space.physical(x0))
        if opt.lockstep:
            cma_runs.append((i, label, opt.begin(pr, x0)))
            continue
        log.info("== %s optimization with %s", concept, name)

        def save(state, label=label):
            ckpt.data["lbfgs"][label] = state
            ckpt.save()

        results[i] = opt.minimize(pr, x0, checkpoint=save, resume=ckpt.data["lbfgs"].get(label))
        ckpt.data["done"][label] = results[i].to_dict()
        ckpt.save()
        tracker.end_run(concept, name, results[i].to_dict())
    # CMA-ES runs: all in one lockstep group (one batched solve per generation) or one by one.
    groups = [cma_runs] if lockstep else [[job] for job in cma_runs]
    for group in (g for g in groups if g):
        runs = [r for _, _, r in group]
        labels = [label for _, label, _ in group]
        key = "+".join(labels)
        saved = ckpt.data["cma"].get(key)
        if saved is not None:
            for r, state in zip(runs, saved):
                r.load_state_dict(state)
        log.info("== CMA-ES for %s%s", labels, " in lockstep (one batched solve per generation)" if len(runs) > 1 else "")

        def save_cma(states, key=key):
            ckpt.data["cma"][key] = states
            ckpt.save()

        for (i, label, _), res in zip(group, minimize_lockstep(runs, save_cma, every, saved is not None)):
            if len(group) > 1:
                res.wall_shared_with = labels
            results[i] = res
            ckpt.data["done"][label] = res.to_dict()
            tracker.end_run(res.concept, res.optimizer, res.to_dict())
        ckpt.data["cma"].pop(key, None)
        ckpt.save()
    for i, (_, _, opt_name, _) in enumerate(jobs):
        if opt_name:
            results[i].optimizer = opt_name
        results[i].x_start = problems[i].x0.tolist()
    return [results[i] for i in range(len(jobs))], [problems[i] for i in range(len(jobs))]


def _design_batch(system, designs: Sequence[Mapping[str, float]]) -> dict[str, torch.Tensor]:
    """Overrides ``{name: (B,)}`` for a list of full designs ``{name: value}`` (one solve for all)."""
    return {k: torch.tensor([d[k] for d in designs], dtype=torch.float64) for k in design_parameters(system)}


def _separate_optima_combined(system, criterion, runs: Sequence[Mapping], tight: Solver) -> dict | None:
    """The paper's question of section 4.3: do the separate optima, applied together, reach the
    global one? The best structural run's structural parameters with the best controller run's
    control parameters, evaluated at tight tolerance; None unless all three concepts ran."""
    best = {c: r for c, r in best_per_concept(runs).items() if c in ("controller", "structural", "global")}
    if len(best) < 3:
        return None
    groups = {name: p.group for name, p in design_parameters(system).items()}
    params = {name: best["controller" if g == "control" else "structural"]["params"][name] for name, g in groups.items()}
    tr = simulate(system, criterion, _design_batch(system, [params]), solver=tight)
    failed = bool(tr.failed[0])
    return {"params": params, "psi": None if failed else float(tr.psi[0]), "failed": failed,
            "failure_reason": tr.reasons[0] if failed else "", "psi_global": tight_psi(best["global"]),
            "from": {c: best[c]["optimizer"] for c in ("controller", "structural", "global")}}


def _reference_psi(system, criterion, report: StudyReport, runs: Sequence[Mapping], tight: Solver) -> list[dict] | None:
    """The report's reference designs of the concepts that ran, with their psi in this model."""
    designs = report.reference_designs(system)
    concepts = [c for c in dict.fromkeys(r["concept"] for r in runs) if c in designs]
    if not concepts:
        return None
    tr = simulate(system, criterion, _design_batch(system, [designs[c] for c in concepts]), solver=tight)
    out = []
    for c, v, failed, reason in zip(concepts, tr.psi.tolist(), tr.failed.tolist(), tr.reasons):
        ok = not failed and math.isfinite(v)
        out.append({"concept": c, "params": designs[c], "psi": v if ok else None,
                    "failure_reason": "" if ok else (reason or "the criterion is not finite")})
    return out


def _figures(out: Path, report: StudyReport, system, criterion, solver, runs: Sequence[Mapping], n_points: int) -> None:
    """Trajectories of the original and every optimized design (one batched solve), then the
    report's figures of them."""
    nominal = {k: p.nominal.item() for k, p in design_parameters(system).items()}
    t_eval = np.linspace(0.0, float(system.t_end), int(n_points))
    tr = simulate(system, criterion, _design_batch(system, [nominal] + [r["params"] for r in runs]), t_eval=t_eval, solver=solver)
    x = tr.x.cpu().numpy()
    labels = ["original"] + [f"{r['concept']}/{r['optimizer']}" for r in runs]
    np.savez_compressed(out / "trajectories.npz", t=t_eval, x=x, state_names=np.array(system.state_names),
                        labels=np.array(labels))
    report.figures(out, system, t_eval, x, labels, runs)


def _resume_dir(cfg) -> Path | None:
    r = cfg.resume
    if isinstance(r, bool) or r is None or str(r).lower() in ("true", "false"):
        return None
    return Path(str(r))


def _integer_at_least_one(key: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{key}={value} must be an integer >= 1")


def _check_run_settings(cfg: DictConfig) -> None:
    """Top-level settings that torch or the runner would otherwise refuse without naming the key."""
    _integer_at_least_one("threads", cfg.threads)
    _integer_at_least_one("checkpoint_every", cfg.checkpoint_every)
    points = cfg.get("plot_points")
    if points is not None and (isinstance(points, bool) or not isinstance(points, int) or points < 2):
        raise ValueError(f"plot_points={points} must be an integer >= 2 (the output points of the figures' trajectories)")
    device = str(cfg.device)
    if not (device == "cpu" or device == "cuda" or (device.startswith("cuda:") and device[5:].isdigit())):
        raise ValueError(f"device='{device}' is unknown; allowed: cpu, cuda, cuda:<index>")
    _check_cuda(device)  # an analysis never reaches build(): checked here, before any work
    if cfg.benchmark is not None:
        for key in ("concepts", "optimizers"):
            names = list(cfg.benchmark[key])
            if not names:
                raise ValueError(f"benchmark.{key} is empty; give at least one of {sorted(cfg.benchmark[key[:-1] + '_configs'])}")
            twice = sorted({n for n in names if names.count(n) > 1})
            if twice:
                raise ValueError(f"benchmark.{key}: {twice} given more than once; each runs once")


def _preflight(cfg: DictConfig, out: Path, resume: bool) -> dict:
    """Checks before a run writes into ``out`` (which it owns already); returns the checkpoint
    data to start from. A refusal leaves the directory as it was."""
    items = config_items(cfg)
    overwrite = bool(cfg.get("overwrite", False))
    if resume and overwrite:
        raise RunDirError("resume and overwrite=true contradict each other: resume continues the run in the "
                          "directory, overwrite=true replaces it; give one of them")
    if not resume:
        if (out / "results.json").exists() and not overwrite:
            raise RunDirError(
                f"{out} already holds a completed run (results.json); pass overwrite=true to replace it, "
                f"resume={out} to continue it with the same config, or give this run its own hydra.run.dir"
            )
        return empty_checkpoint(items)
    data = load_checkpoint(out)
    if data is not None:
        check_same_config(out, data["config"], items, "its checkpoint.json")
        if check_same_code(out, data.get("code"), bool(cfg.resume_other_version)):
            log.warning("resume=%s: continuing a checkpoint of other code (resume_other_version=true): %s",
                        out, data.get("code"))
            other = data.get("code")
            data["code"] = code_version()
            save_checkpoint(out, data)  # from here on the checkpoint is this code's
            data["resumed_from_code"] = other  # provenance.json's resumption says so
        log.info("resuming from %s: finished %s", out / CHECKPOINT, sorted(data["done"]))
    else:
        stored = stored_config(out)
        if stored is not None:
            check_same_config(out, stored, items, "its config.yaml")
        log.warning("resume requested but %s does not exist: starting from scratch", out / CHECKPOINT)
        data = empty_checkpoint(items)
    if cfg.analysis is None:
        resume_history(out / "history.csv", data)
    return data


def _provenance(out: Path, cfg, seeds: Mapping, resume: bool, other_code: Mapping | None) -> dict:
    """provenance.json: the first start's provenance; a resume keeps it and appends its own to
    ``resumptions`` (with ``other_code``: the code version of the checkpoint it continued, where
    ``resume_other_version=true`` let it differ)."""
    now = provenance(cfg, seeds)
    path = out / "provenance.json"
    if not resume or not path.is_file():
        return now
    try:
        first = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        first = None
    if not isinstance(first, dict):
        log.warning("resume: %s cannot be read; it is replaced by this start's provenance", path)
        return now
    resumption = {k: now[k] for k in ("started", "git", "sources", "tsopt", "host", "argv")}
    resumption["other_version"] = other_code is not None
    if other_code is not None:
        resumption["checkpoint_code"] = dict(other_code)
    return {**first, "resumptions": [*first.get("resumptions", []), resumption]}


def run(cfg: DictConfig, output_dir: str | os.PathLike | None = None) -> dict:
    """Run the study a config describes; write results into ``output_dir`` (Hydra's run dir).

    ``resume=true`` continues the study whose ``checkpoint.json`` is in the output directory
    (e.g. ``hydra.run.dir=<old run>``); ``resume=<dir>`` continues the one in ``<dir>``; the
    config must be the one that run had (:mod:`tsopt.studies.rundir`). A directory holding a completed
    run is refused unless ``overwrite=true``, one that another process runs in always.
    Returns the ``results.json`` content.
    """
    if log.level != logging.DEBUG:  # hydra.verbose=tsopt asked for every solve's path: keep it
        log.setLevel(logging.INFO if cfg.progress else logging.WARNING)
    resume_dir = _resume_dir(cfg)
    if resume_dir is not None and not resume_dir.is_dir():
        raise ValueError(f"resume={resume_dir}: no such run directory; give the directory of the run to continue "
                         f"(the one holding its {CHECKPOINT}), or resume=true with hydra.run.dir=<it>")
    out = _output_dir(resume_dir if resume_dir is not None else output_dir)
    resume = resume_dir is not None or cfg.resume is True
    with RunDirLock(out):
        data = _preflight(cfg, out, resume)
        # from here on the directory is this run's: no record of an earlier run may stand beside it
        stale = ["failed.json", "results.json"] + ([] if resume else [CHECKPOINT, "checkpoint.pkl"])
        for name in stale:
            (out / name).unlink(missing_ok=True)
        for tmp in out.glob(".*.tmp"):  # a temporary file of a write that a kill interrupted
            if TEMPORARY.fullmatch(tmp.name):
                tmp.unlink(missing_ok=True)
        write_atomic(out / "config.yaml", OmegaConf.to_yaml(cfg))
        seeds = {k: v.seed for k, v in (cfg.benchmark.optimizer_configs.items() if cfg.benchmark else
                                        [("optimizer", cfg.optimizer)] if cfg.optimizer is not None else [])
                 if v is not None and "seed" in v}
        write_json(out / "provenance.json", _provenance(out, cfg, seeds, resume, data.pop("resumed_from_code", None)))
        try:
            _check_run_settings(cfg)
            torch.set_num_threads(int(cfg.threads))
            if cfg.analysis is not None:
                return get_method(str(cfg.analysis.fn))(cfg, out)
            return _optimize(cfg, out, data, resume)
        except BaseException as err:
            reason = pending() or err  # a signal inside compiled code arrives as a SystemError
            write_json(out / "failed.json", {"status": "failed", "error": f"{type(reason).__name__}: {reason}"})
            raise


def _optimize(cfg: DictConfig, out: Path, data: dict, resume: bool) -> dict:
    system, criterion, solver, tight = build(cfg)
    bench = cfg.benchmark
    if bench is not None:
        jobs = []
        for concept in bench.concepts:
            if concept not in bench.concept_configs:
                raise ValueError(f"benchmark.concepts: '{concept}' is unknown; allowed: {sorted(bench.concept_configs)}")
            for opt_name in bench.optimizers:
                if opt_name not in bench.optimizer_configs:
                    raise ValueError(
                        f"benchmark.optimizers: '{opt_name}' is unknown; allowed: {sorted(bench.optimizer_configs)}"
                    )
                jobs.append((concept, list(bench.concept_configs[concept].groups), opt_name, bench.optimizer_configs[opt_name]))
        lockstep = bool(bench.lockstep)
    else:
        if cfg.optimizer is None:
            raise ValueError("no optimizer selected: add optimizer=lbfgsb|slsqp|cmaes")
        jobs = [(cfg.concept.name, list(cfg.concept.groups), None, cfg.optimizer)]
        lockstep = False
    # an observer: a tracking failure is a warning, never the end of the run
    tracker: AbstractTracker = (ObservedTracker(lambda: instantiate(cfg.tracking)) if cfg.tracking is not None
                                else NullTracker())
    tracker.start_study(str(cfg.experiment_name), OmegaConf.to_container(cfg, resolve=True), out)
    history = HistoryCSV(out / "history.csv", keep=resume)
    ckpt = _Checkpoint(out, data)
    if not resume:  # the resolved config and the code version are on disk before the first iteration
        ckpt.save()
    status = "FAILED"
    try:
        results, problems = _run_all(cfg, system, criterion, solver, jobs, lockstep,
                                     [check_terminated, history, tracker.log_iteration], ckpt, tracker)
        record = _finish(cfg, out, system, criterion, solver, tight, results, problems)
        for r in record["runs"]:  # the tight re-evaluation comes after the runs have ended
            tracker.update_run(r["concept"], r["optimizer"], {k: r[k] for k in ("psi_tight", "psi_initial_tight")})
        status = "FINISHED"
    finally:
        tracker.end_study(out, status)
    return record


def _finish(cfg, out, system, criterion, solver, tight, results, problems) -> dict:
    log.info("re-evaluating the optima and starts of %d run(s) at the tight tolerance (rtol %g) ...", len(results), tight.rtol)
    psi_opt, why_opt = psi_and_reasons_at_many(problems, [np.asarray(r.x) for r in results], tight)
    psi_start, why_start = psi_and_reasons_at_many(problems, [p.x0 for p in problems], tight)
    for r, a, b, why_a, why_b in zip(results, psi_opt, psi_start, why_opt, why_start):
        r.psi_tight, r.psi_initial_tight = a, b
        r.psi_tight_failure, r.psi_initial_tight_failure = why_a, why_b
    runs = [r.to_dict() for r in results]
    multi = criterion.criterion if isinstance(criterion, UntilEvent) else criterion
    if isinstance(multi, AbstractMultiCriterion):  # psi_1..psi_n of every optimum, one tight solve
        for r, v in zip(runs, criteria_at_many(problems, [np.asarray(r["x"]) for r in runs], tight)):
            r["psi_components"] = {"criteria": multi.names(), "values": v}
    if hasattr(system, "physical_values"):  # a system whose design variables are normalized
        for r in runs:
            r["params_physical"] = system.physical_values(r["params"])
    report: StudyReport = instantiate(cfg.system.report) if cfg.system.get("report") is not None else StudyReport()
    reference = _reference_psi(system, criterion, report, runs, tight)
    combined = _separate_optima_combined(system, criterion, runs, tight)
    record = {
        "experiment": str(cfg.experiment_name),
        "status": "completed",
        "system": str(cfg.system.name),
        "solver": {"backend": solver.backend, "method": solver.method, "rtol": solver.rtol, "atol": solver.atol},
        "tight_solver": {"rtol": tight.rtol, "atol": tight.atol},
        "sensitivity": str(cfg.sensitivity.method),
        "n_failed": sum(r["n_failed"] for r in runs),
        # runs that saw no successful simulation (their stop_reason says why); the CLI exits 3
        "every_evaluation_failed": [_label(r["concept"], r["optimizer"]) for r in runs if r["every_evaluation_failed"]],
        "start": {"kind": str(cfg.start.kind), "seed": int(cfg.start.seed) if cfg.start.kind == "random" else None},
        "runs": runs,
    }
    if reference is not None:
        record[report.reference_key] = reference
    if combined is not None:
        record["separate_optima_combined"] = combined
    if cfg.figures:
        log.info("drawing figures into %s ...", out)
        _figures(out, report, system, criterion, solver, runs, int(cfg.plot_points))
    write_atomic(out / "results.md", report.markdown(record["experiment"], system, criterion, runs, reference, combined))
    write_json(out / "results.json", record)  # last: its presence means the run completed
    log.info("results written to %s", out)
    return record
