# MLflow tracking (pip install -e ".[mlflow]"). uri: null logs to the SQLite store
# outputs/mlflow.db below the working directory; set tracking.uri=http://host:5000 for a server.
defaults:
  - mlflow_schema
  - _self_

uri: null
experiment: tsopt
