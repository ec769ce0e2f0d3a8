"""The ``tsopt`` console script: a thin Hydra entry point around :func:`tsopt.studies.run.run`."""

from __future__ import annotations

import os
import signal
import sys
from importlib.resources import files

import hydra
from omegaconf import DictConfig, OmegaConf

from tsopt.config import register_configs
from tsopt.studies.termination import Terminated, pending, raise_terminated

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
    # Hydra wraps errors raised while instantiating a config node; the cause names the key.
    cause = err.__cause__ if err.__cause__ is not None else err
    text = f"{type(cause).__name__}: {cause}"
    if cause is not err:
        first = str(err).splitlines()[0]
        text = f"{first}\n  {text}"
    return text


#: exit status of a run that completed although every evaluation of one of its optimizations
#: failed (results.json is written, its ``every_evaluation_failed`` names them)
EXIT_NOTHING_SUCCEEDED = 3


@hydra.main(config_path="pkg://tsopt.conf", config_name="config", version_base=None)
def _main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    from tsopt.studies.run import run

    output_dir = HydraConfig.get().runtime.output_dir

    def terminate(signum, frame):
        raise_terminated(signum, output_dir)

    previous = {sig: signal.signal(sig, terminate) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        record = run(cfg)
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
    _main()


if __name__ == "__main__":
    main()
