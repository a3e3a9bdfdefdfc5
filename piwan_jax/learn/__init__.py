"""Learning: datasets, data collection, training and tuning through the loop.

* ``dataset``: windows of ``[q, v, u]`` histories and their labels, saved atomically;
* ``collect``: fly Nom-MPC over a wind grid and record what a user would have;
* ``train``: ``make_train(cfg)(key)``, the supervised and physics-informed losses, resumable;
* ``tuning``: estimator gains learned by gradient through the differentiable loop.
"""

from piwan_jax.learn import collect, dataset, train, tuning

__all__ = ["collect", "dataset", "train", "tuning"]
