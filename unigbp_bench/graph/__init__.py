"""The graph IR, what solvers return on it, and the compiler from a spec.

The package, by concern (each module imports only those above it, and the spec):

===============  ==============================================================================
``ir``           :class:`Graph`, :class:`FactorBatch`, :class:`Layout`, :class:`Window`: variables and
                 factors, the energy and the dense reference system
``rows``         a batch linearised at given values (:func:`linearised_rows`, :func:`whitened_rows`)
``solution``     :class:`Solution`, :class:`Covariances`
``neighbours``   :func:`near_pairs`: robots near each other, by a k-d tree per step
``seeds``        each window's targets and seeds (:func:`window_targets`, :func:`seed_trajectory`,
                 :func:`shift_values`)
``compiler``     :func:`compile_spec` and :func:`retarget`: a spec window -> the IR (and
                 :func:`collision_rewired`: a window's collision factors for other neighbours)
===============  ==============================================================================
"""

from unigbp_bench.graph.compiler import collision_rewired, compile_spec, retarget, sensor_precision, start_precision
from unigbp_bench.graph.ir import KINDS, FactorBatch, Graph, Layout, Window
from unigbp_bench.graph.neighbours import near_pairs
from unigbp_bench.graph.rows import linearised_rows, whitened_rows
from unigbp_bench.graph.seeds import seed_trajectory, shift_values, window_targets
from unigbp_bench.graph.solution import Covariances, Solution

__all__ = ["KINDS", "Covariances", "FactorBatch", "Graph", "Layout", "Solution", "Window", "collision_rewired",
           "compile_spec",
           "linearised_rows", "near_pairs", "retarget", "seed_trajectory", "sensor_precision", "shift_values",
           "start_precision", "whitened_rows", "window_targets"]
