"""The elastic pendulum benchmark of section 4: the model (eqs. 32-42) and Tables 3-4 in
``model``; the study's report (Table 4 beside the results, Figures 7-8) in ``report``, which a
config names as ``system.report._target_`` (imported only by studies, so that the model does
not pull in matplotlib)."""

from tsopt.systems.pendulum.model import TABLE3, TABLE4, W_INI_READINGS, ElasticPendulum

__all__ = ["TABLE3", "TABLE4", "W_INI_READINGS", "ElasticPendulum"]
