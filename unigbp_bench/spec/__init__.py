"""Problem specs: a TOML file -> a typed, immutable, fully validated :class:`Spec`.

The package, by concern (each module imports only those above it):

=================  ==========================================================================
``errors``         :class:`SpecError`, the one-line message naming the file and the key
``reference``      :class:`Reference`, a robot's reference trajectory and its states at given times
``model``          the typed spec (:class:`Spec`, :class:`Robot`, :class:`Weights`, :class:`Noise`) and
                   its limits (:data:`MIN_SIGMA`, :data:`MAX_PRECISION`, ...)
``library``        what a spec gets without writing it: :func:`double_integrator`, :data:`DEFAULTS`
``checker``        typed reads of TOML values that fail with the dotted key
``schema``         :func:`parse_spec`, one parser per section
``overrides``      ``--set KEY=VALUE`` on the raw document
``files``          :func:`load_spec`: hardened reading, the shipped specs by name (:func:`find_spec`)
=================  ==========================================================================

The keys, their defaults and their meaning are listed in docs/model.md, section 8.
"""

from unigbp_bench.spec.errors import SpecError
from unigbp_bench.spec.files import (
                                     MAX_SPEC_BYTES,
                                     SPEC_DIR,
                                     find_spec,
                                     load_spec,
                                     looks_like_path,
                                     read_spec_file,
                                     shipped_specs,
)
from unigbp_bench.spec.library import DEFAULTS, MEANINGS, default_robot_radius, double_integrator
from unigbp_bench.spec.model import (
                                     MAX_HORIZON,
                                     MAX_PRECISION,
                                     MIN_SIGMA,
                                     MODEL_TYPES,
                                     MODES,
                                     SENSORS,
                                     Comms,
                                     Noise,
                                     Robot,
                                     SolverSettings,
                                     Spec,
                                     Weights,
)
from unigbp_bench.spec.overrides import OVERRIDE_SOURCE, apply_overrides, parse_override
from unigbp_bench.spec.reference import REFERENCE_TYPES, Reference
from unigbp_bench.spec.schema import MAX_NESTING, nesting_depth, parse_spec

__all__ = ["DEFAULTS", "MAX_HORIZON", "MAX_NESTING", "MAX_PRECISION", "MAX_SPEC_BYTES", "MEANINGS", "MIN_SIGMA",
           "MODEL_TYPES", "MODES", "OVERRIDE_SOURCE", "REFERENCE_TYPES", "SENSORS", "SPEC_DIR", "Comms", "Noise",
           "Reference", "Robot", "SolverSettings", "Spec", "SpecError", "Weights", "apply_overrides",
           "default_robot_radius", "double_integrator", "find_spec", "load_spec", "looks_like_path",
           "nesting_depth", "parse_override", "parse_spec", "read_spec_file", "shipped_specs"]
