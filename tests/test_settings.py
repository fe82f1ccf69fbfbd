"""unigbp_bench.settings: each option's range is written once and read by both the constructor and the spec loader."""

import dataclasses

import pytest

from unigbp_bench.settings import CommsSettings, GBPSettings, GTSAMSettings, Range, help_of
from unigbp_bench.spec import SpecError, parse_spec


def _doc(table: str, key: str, value) -> dict:
    return {"mode": "tracking", "time": {"dt": 0.1, "horizon": 5},
            "weights": {"Q": [1.0, 1.0, 1.0, 1.0], "R": [1.0, 1.0]}, table: {key: value},
            "robots": [{"start": [0.0] * 4, "reference": {"type": "state", "value": [0.0] * 4}}]}


@pytest.mark.parametrize("bounds,value,rule", [
    (Range(low=0.0, high=1.0, high_open=True), -0.5, "must be >= 0"),
    (Range(low=0.0, high=1.0, high_open=True), 1.0, "must be in [0, 1)"),
    (Range(low=0.0, high=1.0, low_open=True), 0.0, "must be > 0"),
    (Range(low=0.0, high=1.0, low_open=True), 1.5, "must be in (0, 1]"),
    (Range(low=0.0, high=1.0), 1.0 + 1e-12, "must be in [0, 1]"),
    (Range(low=1), 0, "must be >= 1"),
    (Range(low=0.0, note=" (inf: unlimited)"), -1.0, "must be >= 0 (inf: unlimited)"),
])
def test_a_range_names_the_rule_a_value_breaks(bounds, value, rule):
    assert bounds.broken(value) == rule


@pytest.mark.parametrize("value", [0.0, 0.999, 1.0 - 1e-16])
def test_values_in_range_pass(value):
    assert Range(low=0.0, high=1.0, high_open=True).broken(value) is None


# every ranged option, a value just outside its range: the constructor and the loader refuse it with one rule
OUTSIDE = [(GBPSettings, "solver", "damping", 1.0), (GBPSettings, "solver", "damping", -0.25),
           (GBPSettings, "solver", "relin_step", 1.5), (GBPSettings, "solver", "relin_step", 0.0),
           (GBPSettings, "solver", "max_iters", 0), (GBPSettings, "solver", "relinearise_every", 0),
           (GBPSettings, "solver", "residual_tol", 0.0), (CommsSettings, "comms", "failure_rate", 1.5),
           (CommsSettings, "comms", "drop_probability", 1.0), (CommsSettings, "comms", "radius", -1.0),
           (CommsSettings, "comms", "delay", -1), (CommsSettings, "comms", "seed", -3),
           (CommsSettings, "comms", "internal_iters", 0), (CommsSettings, "comms", "external_iters", 0)]


@pytest.mark.parametrize("cls,table,name,value", OUTSIDE, ids=[f"{t}.{n}={v}" for _, t, n, v in OUTSIDE])
def test_the_constructor_and_the_loader_refuse_with_the_same_rule(cls, table, name, value):
    bounds = {f.name: f.metadata.get("range") for f in dataclasses.fields(cls)}[name]
    rule = bounds.broken(value)
    assert rule is not None and rule.startswith("must be ")
    with pytest.raises(ValueError) as direct:
        cls(**{name: value})
    assert str(direct.value) == f"{name} {rule}, got {value!r}"
    with pytest.raises(SpecError) as loaded:
        parse_spec(_doc(table, name, value), "r.toml")
    shown = value if isinstance(value, int) else format(value, "g")
    assert str(loaded.value) == f"error: r.toml: {table}.{name}: {rule}, got {shown}"


def test_a_spec_file_asks_for_a_positive_tolerance_that_a_script_may_set_to_zero():
    assert GBPSettings(tol=0.0).tol == 0.0  # run to max_iters
    with pytest.raises(SpecError, match=r"solver\.tol: must be > 0, got 0"):
        parse_spec(_doc("solver", "tol", 0.0), "t.toml")


def test_choices_and_integers_are_checked():
    with pytest.raises(ValueError, match="schedule must be one of"):
        GBPSettings(schedule="fast")
    with pytest.raises(ValueError, match="stale_policy must be one of"):
        CommsSettings(stale_policy="guess")
    with pytest.raises(ValueError, match="max_iters must be an integer, got 2.5"):
        GBPSettings(max_iters=2.5)
    with pytest.raises(ValueError, match="tol must be a number, got nan"):
        GBPSettings(tol=float("nan"))


def test_every_option_has_a_one_line_meaning():
    for cls in (GBPSettings, GTSAMSettings, CommsSettings):
        for f in dataclasses.fields(cls):
            text = help_of(cls, f.name)
            assert text and "\n" not in text and len(text) < 160, (cls.__name__, f.name)
