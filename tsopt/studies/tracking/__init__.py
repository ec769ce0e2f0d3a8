"""Records of runs: atomic result files, history.csv and provenance (:mod:`~.records`), MLflow as an
observer (:mod:`~.mlflow`), and the gathering of a sweep's run directories (:mod:`~.gather`)."""
