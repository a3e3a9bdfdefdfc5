"""Evaluation: what the report's tables and figures are made of.

* ``prediction``: Table I, the prediction RMSE of every estimator;
* ``tracking``: Table II, the wind and stress sweeps, the disturbance matrix;
* ``plots``: the figures (matplotlib, imported when one is drawn);
* ``reproduce``: collect, train, evaluate and write the report.
"""

from piwan_jax.evaluation import plots, prediction, reproduce, tracking

__all__ = ["plots", "prediction", "reproduce", "tracking"]
