# Hydra config tree of tsopt; installed as the package ``tsopt.conf`` (see pyproject.toml).
