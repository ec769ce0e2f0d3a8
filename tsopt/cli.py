"""The ``tsopt`` console script: a thin Hydra entry point around :func:`tsopt.study.run`."""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from tsopt.config import register_configs

register_configs()


@hydra.main(config_path="pkg://tsopt.conf", config_name="config", version_base=None)
def _main(cfg: DictConfig) -> None:
    from tsopt.study import run

    run(cfg)


def main() -> None:
    """Entry point of ``tsopt ...`` (Hydra command line: ``key=value`` overrides)."""
    _main()


if __name__ == "__main__":
    main()
