"""Studies driven by a composed config: single optimization runs and the pendulum benchmark.

``run(cfg)`` is a plain function: the Hydra entry point calls it, and so do tests and scripts.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig

from tsopt.criteria import AbstractCriterion
from tsopt.dynamics.base import AbstractSystem
from tsopt.optim import CMAES, DesignProblem, OptimizationResult, minimize_lockstep
from tsopt.params import GROUPS, DesignSpace, design_parameters
from tsopt.plots import plot_convergence, plot_pendulum, plot_pendulum_designs
from tsopt.sensitivity import METHODS, full_params
from tsopt.simulate import Solver, simulate
from tsopt.systems.pendulum import TABLE4

log = logging.getLogger("tsopt")


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file and a rename: never a half-written file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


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
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device={device} but torch sees no CUDA device; use device=cpu")
    method = cfg.sensitivity.method
    if method not in METHODS:
        raise ValueError(f"sensitivity.method={method} is unknown; allowed: {list(METHODS)}")
    solver: Solver = instantiate(cfg.solver)
    if method in ("backprop", "adjoint") and solver.backend != "torchdiffeq":
        raise ValueError(
            f"sensitivity={method} differentiates through the integrator: use a torchdiffeq "
            f"solver, e.g. solver=dopri8 (got solver.backend={solver.backend})"
        )
    system: AbstractSystem = instantiate(cfg.system.model).to(device)
    criterion: AbstractCriterion = instantiate(cfg.system.criterion)
    tight = Solver(backend="scipy", method="DOP853", rtol=float(cfg.tight.rtol), atol=float(cfg.tight.atol))
    return system, criterion, solver, tight


def _problem(system, criterion, solver, cfg, name: str, groups: Sequence[str]) -> DesignProblem:
    for g in groups:
        if g not in GROUPS:
            raise ValueError(f"concept '{name}': group '{g}' is unknown; allowed: {list(GROUPS)}")
    space = DesignSpace(system, groups)
    return DesignProblem(
        system, criterion, space, solver, sensitivity=cfg.sensitivity.method,
        fd_step=float(cfg.sensitivity.fd_step), name=name,
    )


def _tight_psi(problems: Sequence[DesignProblem], xs: Sequence[np.ndarray], tight: Solver) -> list[float]:
    """psi of designs (one per problem) at tight tolerances, in one batched solve."""
    pr = problems[0]
    parts = [full_params(p.space, np.asarray(x)[None]) for p, x in zip(problems, xs)]
    merged = {k: torch.cat([part[k].reshape(-1)[:1].expand(1) for part in parts]) for k in parts[0]}
    tr = simulate(pr.system, pr.criterion, merged, solver=tight)
    return [float(v) for v in tr.psi]


def _run_all(cfg, system, criterion, solver, jobs: Sequence[tuple[str, Sequence[str], str, DictConfig]], lockstep: bool):
    """Run (concept, groups, optimizer name, optimizer cfg) jobs; CMA-ES ones in lockstep."""
    results: dict[int, OptimizationResult] = {}
    problems: dict[int, DesignProblem] = {}
    cma_runs = []
    for i, (concept, groups, opt_name, opt_cfg) in enumerate(jobs):
        problems[i] = _problem(system, criterion, solver, cfg, concept, groups)
        opt = instantiate(opt_cfg)
        if lockstep and isinstance(opt, CMAES):
            cma_runs.append((i, opt.begin(problems[i])))
            continue
        log.info("== %s optimization with %s", concept, opt_name or type(opt).__name__)
        results[i] = opt.minimize(problems[i])
    if cma_runs:
        log.info("== CMA-ES for %s in lockstep (one batched solve per generation)", [problems[i].name for i, _ in cma_runs])
        for (i, _), res in zip(cma_runs, minimize_lockstep([r for _, r in cma_runs])):
            results[i] = res
    for i, (_, _, opt_name, _) in enumerate(jobs):
        if opt_name:
            results[i].optimizer = opt_name
    return [results[i] for i in range(len(jobs))], [problems[i] for i in range(len(jobs))]


def _markdown(experiment: str, runs: Sequence[Mapping], paper: Sequence[Mapping] | None) -> str:
    lines = [f"# {experiment}", "", "psi = int_0^T theta^2 dt (rad^2 s), re-evaluated at tight tolerance (psi_tight).", ""]
    lines += [
        "| concept | optimizer | c (N/m) | d (N s/m) | k | psi | psi start | simulations | gradients | failed | wall (s) | stop |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        p = r["params"]
        psi = r["psi_tight"] if r.get("psi_tight") is not None else r["psi"]
        psi0 = r["psi_initial_tight"] if r.get("psi_initial_tight") is not None else r["psi_initial"]
        lines.append(
            f"| {r['concept']} | {r['optimizer']} | {p.get('c', float('nan')):.4g} | {p.get('d', float('nan')):.4g} | "
            f"{p.get('k', float('nan')):.4g} | {psi:.6g} | {psi0:.6g} | {r['n_simulations']} | {r['n_gradients']} | "
            f"{r['n_failed']} | {r['wall_s']:.1f} | {r['stop_reason']} |"
        )
    if paper:
        lines += ["", "Paper, Table 4 (parameters as printed; psi of those parameters evaluated in this model):", ""]
        lines += ["| concept | c (N/m) | d (N s/m) | k | psi in this model |", "|---|---|---|---|---|"]
        for r in paper:
            p = r["params"]
            lines.append(f"| {r['concept']} | {p['c']:g} | {p['d']:g} | {p['k']:g} | {r['psi']:.6g} |")
    return "\n".join(lines) + "\n"


def _figures(out: Path, system, criterion, solver, runs: Sequence[Mapping], n_points: int) -> None:
    """Trajectories of the original and every optimized design (one batched solve), convergence."""
    nominal = {k: p.nominal.item() for k, p in design_parameters(system).items()}
    names = list(nominal)
    designs = [nominal] + [r["params"] for r in runs]
    params = {k: torch.tensor([d[k] for d in designs], dtype=torch.float64) for k in names}
    t_eval = np.linspace(0.0, float(system.t_end), int(n_points))
    tr = simulate(system, criterion, params, t_eval=t_eval, solver=solver)
    x = tr.x.cpu().numpy()
    np.savez_compressed(out / "trajectories.npz", t=t_eval, x=x, state_names=np.array(system.state_names),
                        labels=np.array(["original"] + [f"{r['concept']}/{r['optimizer']}" for r in runs]))
    if system.state_names[:2] == ("theta", "r"):
        plot_pendulum(t_eval, x[:, 0], "Original design (cf. paper Figure 7)", out / "fig7_original.png")
        curves: dict[str, dict[str, np.ndarray]] = {}
        for i, r in enumerate(runs, start=1):
            curves.setdefault(r["concept"], {"original": x[:, 0]})[f"{r['optimizer']} psi={r['psi']:.4g}"] = x[:, i]
        plot_pendulum_designs(t_eval, curves, out / "fig8_optimized.png", "Optimized designs (cf. paper Figure 8)")
    plot_convergence(runs, out / "convergence.png")


def run(cfg: DictConfig, output_dir: str | os.PathLike | None = None) -> dict:
    """Run the study a config describes; write results into ``output_dir`` (Hydra's run dir).

    Returns the ``results.json`` content.
    """
    torch.set_num_threads(int(cfg.threads))
    log.setLevel(logging.INFO if cfg.progress else logging.WARNING)
    out = _output_dir(output_dir)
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
    results, problems = _run_all(cfg, system, criterion, solver, jobs, lockstep)

    psi_opt = _tight_psi(problems, [np.asarray(r.x) for r in results], tight)
    psi_start = _tight_psi(problems, [p.space.start() for p in problems], tight)
    for r, a, b in zip(results, psi_opt, psi_start):
        r.psi_tight, r.psi_initial_tight = a, b
    runs = [r.to_dict() for r in results]

    paper = None
    if cfg.system.name == "pendulum":
        concepts = [c for c in dict.fromkeys(r["concept"] for r in runs) if c in TABLE4]
        if concepts:
            params = {k: torch.tensor([TABLE4[c][k] for c in concepts], dtype=torch.float64) for k in ("c", "d", "k")}
            tr = simulate(system, criterion, params, solver=tight)
            paper = [{"concept": c, "params": TABLE4[c], "psi": float(v)} for c, v in zip(concepts, tr.psi)]
    record = {
        "experiment": str(cfg.experiment_name),
        "system": str(cfg.system.name),
        "solver": {"backend": solver.backend, "method": solver.method, "rtol": solver.rtol, "atol": solver.atol},
        "tight_solver": {"rtol": tight.rtol, "atol": tight.atol},
        "sensitivity": str(cfg.sensitivity.method),
        "runs": runs,
    }
    if paper is not None:
        record["paper_table4"] = paper
    write_atomic(out / "results.json", json.dumps(record, indent=2))
    write_atomic(out / "results.md", _markdown(record["experiment"], runs, paper))
    if cfg.figures:
        _figures(out, system, criterion, solver, runs, int(cfg.plot_points))
    log.info("results written to %s", out)
    return record
