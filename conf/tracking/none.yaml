# No tracker: results.json, history.csv and provenance.json in the run directory only.
defaults:
  - none_schema
  - _self_
