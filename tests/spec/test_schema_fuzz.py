"""Spec fuzzing: any document is either a valid Spec or a one-line SpecError; nothing else, no hang."""

import copy
import tomllib

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from unigbp_bench.spec import Spec, SpecError, find_spec, load_spec, parse_spec

BASES = [tomllib.loads(find_spec(n).read_text()) for n in ("exp1", "exp3")]

scalars = st.one_of(st.booleans(), st.integers(min_value=-10 ** 20, max_value=10 ** 20),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
                    st.sampled_from([0, 1, -1, 1e-300, 1e300, 0.0, -0.0, 1e-12, 3, 4]))
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=5),
                                                        st.dictionaries(st.text(max_size=6), inner, max_size=4)),
                      max_leaves=12)


def paths(doc, prefix=()):
    """Every (container, key) path in a document."""
    out = []
    items = doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(doc, list) else []
    for k, v in items:
        out.append(prefix + (k,))
        out += paths(v, prefix + (k,))
    return out


def check(doc, source="fuzz.toml"):
    try:
        spec = parse_spec(doc, source)
    except SpecError as e:
        msg = str(e)
        assert msg.startswith(f"error: {source}: ") and "\n" not in msg
        return None
    assert isinstance(spec, Spec)
    return spec


# derandomize: CI runs the same examples every time (run with --hypothesis-seed=random to explore)
@pytest.mark.slow
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(base=st.sampled_from(BASES), data=st.data(), op=st.sampled_from(["replace", "delete", "add"]))
def test_mutations_of_valid_specs(base, data, op):
    doc = copy.deepcopy(base)
    path = data.draw(st.sampled_from(paths(doc)))
    node = doc
    for k in path[:-1]:
        node = node[k]
    last = path[-1]
    if op == "replace":
        node[last] = data.draw(values)
    elif op == "delete":
        del node[last]
    elif isinstance(node, dict):
        node[data.draw(st.text(min_size=1, max_size=6))] = data.draw(values)
    check(doc)


@pytest.mark.slow
@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.dictionaries(st.sampled_from(["name", "mode", "time", "weights", "robots", "model", "noise",
                                        "solver", "collisions", "x"]), values, max_size=8))
def test_random_documents(doc):
    check(doc)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(st.binary(max_size=200))
def test_random_bytes_as_a_file(tmp_path_factory, blob):
    f = tmp_path_factory.mktemp("fuzz") / "blob.toml"
    f.write_bytes(blob)
    try:
        load_spec(f)
    except SpecError as e:
        assert str(e).startswith("error: blob.toml") and "\n" not in str(e)
