"""Evaluation: what the report's tables and figures are made of.

* ``prediction``: Table I, the prediction RMSE of every estimator;
* ``tracking``: Table II, the wind and stress sweeps, the disturbance matrix;
* ``paper``: the paper's published tables, and which of its claims our records reproduce;
* ``plots``: the figures (matplotlib, imported when one is drawn);
* ``reproduce``: collect, train, evaluate and write the report.
"""

from piwan_jax.evaluation import paper, plots, prediction, reproduce, tracking

__all__ = ["paper", "plots", "prediction", "reproduce", "tracking"]
