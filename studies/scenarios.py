"""Team scenarios by name, as generated specs (``unigbp-bench init --scenario``, ``study team``).

**Scenarios** (:data:`SCENARIOS`, generated specs, :func:`scenario_spec`; ``unigbp-bench init --scenario``):

* ``circle``: gbpplanner's circle (Patwardhan et al., RA-L 2023): R robots on a circle of radius
  ``circle_radius`` (m, default 50: their 100 m circle), antipodal goals, moving towards the centre at
  ``start_speed`` (m/s, default 0: at rest), the reference line at ``speed`` (m/s, default 10, their
  Table 2 speed), robot radius ``robot_radius`` (m, default 1) and the hinge's r* = 2.2 x robot radius;
* ``circle-swap``: the comms study's circle swap (:func:`~unigbp_bench.studies.comms.circle_swap_doc`:
  fixed 2 m spacing along the circle, 2 m/s, the default radii).

Each is written in a **formulation** (:data:`FORMULATIONS`): ``paper``, this toolkit's (line references at
constant speed through a window of ``WINDOW`` steps, the spec's Q, R, the hinge at r*), or ``gbpplanner``
(``model.formulation = "gbpplanner"``, :func:`gbpplanner_doc`): gbpplanner's 15 state variables over
``GBPPLANNER_HORIZON`` = 40 steps with gaps growing from 1 to 5 steps, at the scenario's dt (0.2 s: an 8 s
horizon, where theirs is 10 s at 0.25 s), constant-velocity dynamics, the horizon prior moving to the
goal at ``planner.max_speed`` = the scenario's speed, no reference tracking (the line reference gives the
goal only), the hinge at d_s = 2.2 robot radii. Its horizon target is aimed from each window's start
(:func:`~unigbp_bench.graph.seeds.horizon_targets`), so within max_speed x horizon of the goal a robot
closes in on it gradually; its runs last twice the window's horizon longer. Another formulation is refused
with the names that exist.
"""

from __future__ import annotations

from unigbp_bench.spec import Spec
from unigbp_bench.spec.files import spec_from_doc
from unigbp_bench.spec.model import FORMULATIONS
from unigbp_bench.studies.comms import DT, SETTLE, SPEED, WINDOW, circle_doc, circle_swap_doc

SCENARIOS = ("circle", "circle-swap")
GBPPLANNER_HORIZON = 40  # steps: gbpplanner's lookahead of 15 state variables (gaps 1, 1, 1, 2, ..., 5, 5)
CIRCLE = {"circle_radius": 50.0, "speed": 10.0, "start_speed": 0.0, "robot_radius": 1.0}  # gbpplanner's circle


def scenario_doc(name: str, robots: int, formulation: str = "paper", **params) -> dict:
    """Scenario ``name`` with ``robots`` robots in ``formulation``, as a spec document (see the module docstring).

    ``params``: ``circle``: ``circle_radius``, ``speed``, ``start_speed``, ``robot_radius`` (m, m/s), ``dt``
    (s), ``window`` (steps); ``circle-swap``: the keywords of :func:`circle_swap_doc`.

    Raises
    ------
    ValueError
        For an unknown scenario or formulation, fewer than 2 robots, or an unknown parameter.
    """
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; one of {SCENARIOS}")
    if formulation not in FORMULATIONS:
        raise ValueError(f"unknown formulation {formulation!r}; one of {FORMULATIONS}")
    if robots < 2:
        raise ValueError(f"a {name} needs at least 2 robots, got {robots}")
    if name == "circle-swap":
        doc, speed = circle_swap_doc(robots, **params), params.get("speed", SPEED)
    else:
        unknown = set(params) - {*CIRCLE, "dt", "window"}
        if unknown:
            raise ValueError(f"unknown circle parameter(s) {sorted(unknown)}; one of "
                             f"{sorted({*CIRCLE, 'dt', 'window'})}")
        p = {**CIRCLE, **params}
        doc = circle_doc(robots, p["circle_radius"], p["speed"], dt=p.get("dt", DT), window=p.get("window", WINDOW),
                         start_speed=p["start_speed"], robot_radius=p["robot_radius"], name=f"circle-{robots}")
        speed = p["speed"]
    return gbpplanner_doc(doc, speed) if formulation == "gbpplanner" else doc


def gbpplanner_doc(doc: dict, max_speed: float, horizon: int = GBPPLANNER_HORIZON) -> dict:
    """A scenario document in gbpplanner's formulation (see the module docstring): ``model.formulation =
    "gbpplanner"`` (growing gaps, constant-velocity dynamics, the horizon prior, d_s = 2.2 robot radii),
    ``horizon`` steps, the horizon moving at ``max_speed`` (m/s), the run 2 ``horizon`` steps longer (the
    time a robot takes to close in on its goal once the horizon target sits on it)."""
    time = doc["time"]
    return {**doc, "time": {**time, "horizon": horizon,
                            "duration": round(time["duration"] + 2 * horizon * time["dt"], 9)},
            "model": {"formulation": "gbpplanner"}, "planner": {"max_speed": float(max_speed)}}


def scenario_spec(name: str, robots: int, formulation: str = "paper", overrides=(), **params) -> Spec:
    """:func:`scenario_doc` validated into a :class:`Spec`, with the ``KEY=VALUE`` texts of ``overrides``
    (``--set``) applied first (a bad one refused as :func:`~unigbp_bench.spec.load_spec` refuses it)."""
    return spec_from_doc(scenario_doc(name, robots, formulation, **params), f"{name}-{robots}", overrides)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"no TOML form for {type(v).__name__}")


def doc_toml(doc: dict, header: str = "") -> str:
    """A spec document (top-level keys, tables, ``robots`` as an array of tables) as TOML text."""
    lines = [f"# {h}" for h in header.splitlines()]
    lines += [f"{k} = {_toml_value(v)}" for k, v in doc.items() if not isinstance(v, (dict, list))]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]", *(f"{a} = {_toml_value(b)}" for a, b in v.items())]
    for r in doc.get("robots", []):
        lines += ["", "[[robots]]", *(f"{a} = {_toml_value(b)}" for a, b in r.items())]
    return "\n".join(lines) + "\n"


def scenario_toml(name: str, robots: int, formulation: str = "paper", **params) -> str:
    """Scenario ``name`` as a commented TOML spec file that :func:`unigbp_bench.spec.load_spec` reads back."""
    what = {"circle": "gbpplanner's circle (Patwardhan et al. 2023): antipodal goals, reference lines through "
                      "the centre",
            "circle-swap": "the comms study's circle swap: 2 m spacing along the circle, antipodal goals"}[name]
    header = (f"Written by `unigbp-bench init --scenario {name} --robots {robots} --formulation {formulation}`.\n"
              f"{what}; every key: docs/model.md, section 8. The run lasts the travel time plus {SETTLE:g} s"
              + (" plus twice the horizon." if formulation == "gbpplanner" else "."))
    return doc_toml(scenario_doc(name, robots, formulation, **params), header)
