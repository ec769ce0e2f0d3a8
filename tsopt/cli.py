"""The ``tsopt`` console script: a thin Hydra entry point around :func:`tsopt.studies.run.run`.

Besides calling :func:`~tsopt.studies.run.run` it owns what Hydra does before tsopt runs: the run
(or sweep) directory Hydra creates and logs into is checked first (:class:`RunDirCheck`, a Hydra
callback named in ``conf/config.yaml``), ``resume=<dir>`` makes ``<dir>`` Hydra's run directory
(:func:`resume_overrides`), and a job of a parallel sweep caps its threads at its share of the cores
(:func:`job_threads`).
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import tempfile
from importlib.resources import files
from pathlib import Path
from typing import Any

import hydra
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from tsopt.config import register_configs
from tsopt.studies.termination import Terminated, check, pending, raise_terminated, reset

register_configs()


def _config_groups() -> str:
    """The config groups and their choices for ``tsopt --help`` (``${tsopt_groups:}`` in the
    ``hydra.help`` template of ``conf/config.yaml``), the choice in use marked ``*``.

    Read from the YAML files of ``tsopt.conf``: Hydra's ``$APP_CONFIG_GROUPS`` would also list
    the typed ``*_schema`` entries of the ConfigStore, which are no choices for a user.
    """
    from hydra.core.hydra_config import HydraConfig

    choices = HydraConfig.get().runtime.choices if HydraConfig.initialized() else {}
    groups = sorted((d.name, sorted(f.name.removesuffix(".yaml") for f in d.iterdir() if f.name.endswith(".yaml")))
                    for d in files("tsopt.conf").iterdir() if d.is_dir() and d.name != "hydra")
    width = max(len(name) for name, _ in groups) + 2
    return "\n".join(f"{name + ':':<{width}}" + ", ".join(c + "*" * (c == choices.get(name)) for c in options)
                     for name, options in groups if options)


OmegaConf.register_new_resolver("tsopt_groups", _config_groups, replace=True)


def _message(err: BaseException) -> str:
    # Hydra wraps errors raised while instantiating a config node; the cause names the key. One
    # line: the cause first, where Hydra met it after it.
    cause = err.__cause__ if err.__cause__ is not None else err
    text = f"{type(cause).__name__}: {cause}"
    if cause is not err:
        first = str(err).splitlines()[0].rstrip(":")
        text = f"{text} ({first})"
    return text


#: exit status of a run that completed although every evaluation of one of its optimizations
#: failed (results.json is written, its ``every_evaluation_failed`` names them)
EXIT_NOTHING_SUCCEEDED = 3


def _refuse(text: str) -> None:
    """End the process as a refused run does: one line, exit status 1 (the traceback with
    ``HYDRA_FULL_ERROR=1``)."""
    if os.environ.get("HYDRA_FULL_ERROR") == "1":
        raise ValueError(text)
    print(f"tsopt: error: {text}", file=sys.stderr)
    sys.exit(1)


def check_directory(key: str, value: str) -> None:
    """Refuse, in one line naming ``key=value``, a directory a run cannot write into: a regular
    file, a path below one, or a directory (or the parent of one to create) that this user cannot
    write. Creates the directory (as Hydra would a moment later) and removes a probe file in it."""
    path = Path(value)
    fix = f"give a directory this user can write ({key}=<dir>)"
    if path.exists() and not path.is_dir():
        _refuse(f"{key}={value} is a regular file, not a directory; {fix}")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        _refuse(f"{key}={value} cannot be created ({err.strerror or err}); {fix}")
    try:
        with tempfile.NamedTemporaryFile(dir=path, prefix=".tsopt-probe-"):  # named: as Hydra's log is
            pass
    except OSError as err:
        _refuse(f"{key}={value} is not writable ({err.strerror or err}); {fix}")


class RunDirCheck(Callback):
    """Hydra creates the run directory (a sweep: the sweep directory) and opens its log there before
    it calls tsopt, and answers an unusable one with its traceback; this callback checks it first
    (:func:`check_directory`). Registered in ``conf/config.yaml`` (``hydra.callbacks``)."""

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        check_directory("hydra.run.dir", str(config.hydra.run.dir))

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        check_directory("hydra.sweep.dir", str(config.hydra.sweep.dir))


def resume_overrides(args: list[str]) -> list[str]:
    """The command line ``args`` with, where it says ``resume=<dir>`` of an existing directory and
    names no ``hydra.run.dir`` (and is no sweep), ``hydra.run.dir=<dir>`` and
    ``hydra.output_subdir=null`` added: the resumed run is Hydra's run directory, so no stray
    ``outputs/<date>/<time>/`` is left beside it (which tsopt-gather would list as an incomplete
    job), and the run's own ``.hydra/`` (its overrides) stays as it was. Its log is appended to."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    if "-m" in args or "--multirun" in args:
        return args
    parser = OverridesParser.create()
    found = {}
    for arg in args:
        if arg.startswith("-") or "=" not in arg:
            continue
        try:
            override = parser.parse_override(arg)
        except HydraException:  # Hydra reports it
            continue
        if override.package is None and not override.is_delete():
            found[override.key_or_group] = override
    resume = found.get("resume")
    if resume is None or "hydra.run.dir" in found or resume.is_sweep_override():
        return args
    value = resume.value()
    if not isinstance(value, str) or value.lower() in ("true", "false") or not Path(value).is_dir():
        return args  # resume=true, or a directory that is not there (run() says so)
    extra = [f"hydra.run.dir={resume.get_value_element_as_str()}"]
    if "hydra.output_subdir" not in found:
        extra.append("hydra.output_subdir=null")
    return [*args, *extra]


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def job_threads() -> tuple[int, str] | None:
    """The threads one job of a parallel sweep on this machine may use: ``max(1, cores // workers)``,
    ``workers`` the launcher's ``n_jobs`` (``hydra/launcher=joblib``; a negative one counts back
    from the cores, as joblib does), with the reason; None outside such a sweep."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    hc = HydraConfig.get()
    n_jobs = OmegaConf.select(hc, "launcher.n_jobs")
    if hc.mode != RunMode.MULTIRUN or isinstance(n_jobs, bool) or not isinstance(n_jobs, int) or n_jobs == 0:
        return None
    cores = _cores()
    workers = n_jobs if n_jobs > 0 else max(1, cores + 1 + n_jobs)
    return max(1, cores // workers), f"{cores} cores // {workers} parallel jobs (hydra.launcher.n_jobs={n_jobs})"


def _env_int(name: str) -> int | None:
    try:
        return max(1, int(os.environ[name]))
    except (KeyError, ValueError):
        return None


def cap_threads(cfg: DictConfig) -> None:
    """A job of a parallel sweep uses at most its share of the cores (:func:`job_threads`), so that
    the jobs do not oversubscribe them: numba's thread count (the compiled backend's threads where
    ``solver.threads`` is null; recorded in every solve's path, ``results.json`` ``runs[i]["paths"]``)
    and torch's (``provenance.json`` ``torch_threads``; the run then takes ``threads``, default 1).
    The environment (joblib sets ``NUMBA_NUM_THREADS`` and ``OMP_NUM_THREADS`` unless they are set
    already) is lowered, never raised. An explicit ``threads`` or ``solver.threads`` above the share
    is taken as given, with a warning."""
    share = job_threads()
    if share is None:
        return
    cap, why = share
    import torch

    if "numba" in sys.modules:  # set in this process already: this thread's count (numba's is per thread)
        import numba

        numba.set_num_threads(min(cap, numba.get_num_threads()))
    else:  # every thread of this process, from numba's import on
        os.environ["NUMBA_NUM_THREADS"] = str(min(cap, _env_int("NUMBA_NUM_THREADS") or cap))
    torch.set_num_threads(min(cap, torch.get_num_threads()))
    for key in ("threads", "solver.threads"):
        asked = OmegaConf.select(cfg, key)
        if isinstance(asked, int) and asked > cap:
            logging.getLogger("tsopt").warning("%s=%d is more than this job's share of the cores, %d (%s): the jobs "
                                               "oversubscribe the cores", key, asked, cap, why)


@hydra.main(config_path="pkg://tsopt.conf", config_name="config", version_base=None)
def _main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    from tsopt.studies.run import run

    output_dir = HydraConfig.get().runtime.output_dir
    cap_threads(cfg)

    def terminate(signum, frame):
        raise_terminated(signum, output_dir)

    reset()
    previous = {sig: signal.signal(sig, terminate) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        record = run(cfg)
        check()  # a signal whose exception a finalizer swallowed after the last iteration
    except Terminated as err:
        print(f"tsopt: {err}", file=sys.stderr)
        sys.exit(128 + err.signum)
    except Exception as err:
        if (term := pending()) is not None:  # the signal surfaced as another error (compiled code)
            print(f"tsopt: {term}", file=sys.stderr)
            sys.exit(128 + term.signum)
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        print(f"tsopt: error: {_message(err)}", file=sys.stderr)
        print("(set HYDRA_FULL_ERROR=1 for the traceback)", file=sys.stderr)
        sys.exit(1)
    finally:  # an in-process caller (a test, a notebook) gets its own handlers back
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    nothing = (record or {}).get("every_evaluation_failed") or []
    if nothing:
        print(f"tsopt: error: every evaluation of {', '.join(nothing)} failed (see stop_reason in "
              f"{output_dir}/results.json)", file=sys.stderr)
        if HydraConfig.get().mode == RunMode.RUN:  # a sweep goes on; its job's record says it
            sys.exit(EXIT_NOTHING_SUCCEEDED)


def main() -> None:
    """Entry point of ``tsopt ...`` (Hydra command line: ``key=value`` overrides)."""
    sys.argv[1:] = resume_overrides(sys.argv[1:])
    _main()


if __name__ == "__main__":
    main()
