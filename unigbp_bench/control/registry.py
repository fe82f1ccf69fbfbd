"""Controllers by name, and the by-name entry point of a closed-loop run.

A controller is one module implementing :class:`~unigbp_bench.control.loop.Controller` and one line
of :data:`REGISTRY`: a callable of the :class:`~unigbp_bench.control.loop.LoopSettings` that returns a
fresh controller.
"""

from __future__ import annotations

from collections.abc import Callable

from unigbp_bench.control.exact_receding import EXACT, ExactRecedingMAP
from unigbp_bench.control.gbp_distributed import DistributedRecedingGBP
from unigbp_bench.control.gbp_full import FullHorizonGBP
from unigbp_bench.control.gbp_receding import RecedingGBP
from unigbp_bench.control.kf_lqr import KalmanDLQR, KalmanLQR
from unigbp_bench.control.loop import Controller, LoopSettings, Run, simulate
from unigbp_bench.control.modular import MODULAR, ModularStack
from unigbp_bench.spec import Spec

CONTROLLERS = ("gbp", "lqr", "dlqr")  # the controllers every spec runs; MODULAR needs a planning spec


def gbp_controller(settings: LoopSettings) -> Controller:
    """The GBP controller the settings ask for: distributed with ``comms`` (receding policy only),
    else centralised on a receding window or on the full horizon (``policy``)."""
    if settings.comms is not None:
        if settings.policy != "receding":
            raise ValueError("the distributed GBP controller runs the receding policy")
        return DistributedRecedingGBP()
    return FullHorizonGBP() if settings.policy == "full" else RecedingGBP()


REGISTRY: dict[str, Callable[[LoopSettings], Controller]] = {
    "gbp": gbp_controller,
    "lqr": lambda settings: KalmanLQR(),
    "dlqr": lambda settings: KalmanDLQR(),
    MODULAR: lambda settings: ModularStack(),
    EXACT: lambda settings: ExactRecedingMAP(),
}


def make_controller(name: str, settings: LoopSettings) -> Controller:
    """A fresh controller of :data:`REGISTRY` ``name`` for these settings.

    Raises
    ------
    ValueError
        For a name that is not registered.
    """
    if name not in REGISTRY:
        raise ValueError(f"unknown controller {name!r}; one of {tuple(REGISTRY)}")
    return REGISTRY[name](settings)


def run_controller(spec: Spec, controller: str, s: LoopSettings, seed: int, progress=None) -> Run:
    """One controller by name, one seed, following the run's references (goal-only robots: the
    run-long line): :func:`~unigbp_bench.control.loop.simulate`."""
    return simulate(spec, make_controller(controller, s), s, seed, progress)
