"""The closed-loop control library (docs/model.md#6-the-closed-loop).

A simulated plant with noisy sensors (:mod:`.plant`), the reference of a run (:mod:`.references`),
the estimators (:mod:`.estimators`), one simulation loop (:mod:`.loop`: :func:`simulate`,
:class:`LoopSettings`, :class:`Run`, the :class:`Controller` protocol) and one module per controller:

========================  ==========================================================================
``gbp`` (receding)        :mod:`.gbp_receding`: one window shifted in place, the message from the past
``gbp`` (full policy)     :mod:`.gbp_full`: one graph over the run, applied inputs clamped
``gbp`` (with ``comms``)  :mod:`.gbp_distributed`: each step's window rebuilt over the network
``lqr``, ``dlqr``         :mod:`.kf_lqr`: Kalman filter -> tracking LQR / stationary dlqr
``modular``               :mod:`.modular`: GTSAM planner -> Kalman filter -> tracking LQR
``exact``                 :mod:`.exact_receding`: GTSAM's MAP of the GBP controller's own windows
========================  ==========================================================================

:func:`run_controller` runs one by name (:data:`REGISTRY`). Every run of one seed meets the same
noise, drawn before it starts. Every run records ``plan`` (R, K+1, n): the state the controller meant
to reach at step k, planned one step earlier (its window's x_1; the reference for ``lqr`` /
``dlqr``, which plan nothing).
"""

from unigbp_bench.control.estimators import KalmanBank, PastMessage, kalman_replay
from unigbp_bench.control.exact_receding import EXACT
from unigbp_bench.control.gbp_full import CLAMP
from unigbp_bench.control.loop import CARRIES, POLICIES, Controller, LoopSettings, Observation, Run, simulate
from unigbp_bench.control.modular import MODULAR
from unigbp_bench.control.plant import Plant, draw_noise, measured, n_steps, noise_free
from unigbp_bench.control.references import references, run_references
from unigbp_bench.control.registry import CONTROLLERS, REGISTRY, make_controller, run_controller

__all__ = ["CARRIES", "CLAMP", "CONTROLLERS", "EXACT", "MODULAR", "POLICIES", "REGISTRY", "Controller", "KalmanBank",
           "LoopSettings", "Observation", "PastMessage", "Plant", "Run", "draw_noise", "kalman_replay",
           "make_controller", "measured", "n_steps", "noise_free", "references", "run_controller",
           "run_references", "simulate"]
