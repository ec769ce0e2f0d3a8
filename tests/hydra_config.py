"""The composed config of ``tsopt ...`` with overrides, for tests that run studies through ``run(cfg)``,
and the record such a run returns without its wall-clock fields."""

from __future__ import annotations

import json

from hydra import compose, initialize_config_module

from tsopt.config import register_configs


def compose_config(overrides: list[str]):
    register_configs()
    with initialize_config_module(config_module="tsopt.conf", version_base=None):
        return compose("config", overrides=overrides)


def strip_times(record: dict) -> dict:
    """results.json without wall-clock fields (everything else must be bit for bit equal)."""
    rec = json.loads(json.dumps(record))
    for r in rec["runs"]:
        r.pop("wall_s")
        for h in r["history"]:
            h.pop("elapsed_s", None)
    return rec
