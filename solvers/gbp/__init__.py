"""The in-house, vectorised Gaussian Belief Propagation engine.

The engine in parts, each a module of this package:

* :mod:`.reduced`: the graph as the engine sees it, unary factors folded into priors and leaves
  absorbed into their factors (square-root form); the one mutation, ``set_prior``.
* :mod:`.batches`: the message-passing factor batches, in the layout of the compiled kernels.
* :mod:`.chains`: every robot's variables as a chain in time (or all robots' of one step as one
  node), with the placement of each chain factor's rows.
* :mod:`.beliefs`: the state iterated: messages, beliefs, means, the linearisation point.
* :mod:`.schedules`: one object per schedule (``sweep``/``robots``, ``flood``; ``cluster`` in
  :mod:`.cluster`, with its steps in the hinges' coordinates) behind one protocol: iterate, the beliefs' covariances and
  whether they are exact.
* :mod:`.energy`: the energy, its gradient, the residual of the verdict, the line search's change.
* :mod:`.window`: receding windows: where one window's state goes in the next.
* :mod:`.driver`: :class:`GBP`, relinearisation, line search, warm starts and the verdict.
"""

from unigbp_bench.solvers.gbp.cluster import ClusterSchedule
from unigbp_bench.solvers.gbp.divergence import GBPDivergence
from unigbp_bench.solvers.gbp.driver import GBP, HALVINGS, SCHEDULE_NAMES, STUCK, solve_gbp
from unigbp_bench.solvers.gbp.schedules import ChainSchedule, CrossExchange, FloodSchedule, LocalExchange, Schedule

__all__ = ["GBP", "GBPDivergence", "solve_gbp", "Schedule", "ChainSchedule", "ClusterSchedule", "FloodSchedule",
           "CrossExchange", "LocalExchange", "SCHEDULE_NAMES", "HALVINGS", "STUCK"]
