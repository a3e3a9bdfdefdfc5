"""The closed loop: any controller on any plant backend, batched and jitted.

* ``scenarios``: what one episode is (trajectory, wind, scales, start), validated, stacked;
* ``episode``: one batched ``lax.scan`` over an episode's control steps;
* ``closed_loop``: ``run`` (a batch, sharded over devices), ``fly``, ``track``,
  ``track_many``.
"""

from piwan_jax.loop import closed_loop, episode, scenarios

__all__ = ["closed_loop", "episode", "scenarios"]
