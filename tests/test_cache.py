"""The one cache: keys that change with the code, entries that are verified, values that keep their types."""

import json
import math

import numpy as np
import pytest

from unigbp_bench import cache
from unigbp_bench.spec import load_spec


class Counter:
    """A compute function that counts its calls."""

    def __init__(self, value):
        self.value, self.calls = value, 0

    def __call__(self):
        self.calls += 1
        return self.value


def _entry(folder):
    (path,) = folder.glob("*.json")
    return path


def test_values_keep_their_types_through_the_round_trip(tmp_path):
    value = {5: np.arange(3.0), 10: 0.25, "N": [5, 10], (1, 2): (np.int64(7), np.float64(0.5), np.bool_(True)),
             "__odd": "a key that looks like a tag", "nan": math.nan, "inf": -math.inf, "none": None,
             "a": np.arange(6, dtype=np.int32).reshape(2, 3), "b": np.array([True, False]),
             "c": np.array([1 + 2j]), "s": np.array(["ab", "c"]), "big": 2 ** 70, "tiny": 5e-324}
    cache.write_entry(tmp_path / "e.json", "k", value, {"what": "test"})
    back = cache.read_entry(tmp_path / "e.json", "k")
    assert list(back) == list(value), "the keys, in their order"
    assert [type(k) for k in back] == [int, int, str, tuple, str, str, str, str, str, str, str, str, str, str]
    assert back[10] == 0.25 and back["N"] == [5, 10] and back["big"] == 2 ** 70 and back["tiny"] == 5e-324
    assert back[(1, 2)] == (7, 0.5, True) and [type(v) for v in back[(1, 2)]] == [int, float, bool]
    assert math.isnan(back["nan"]) and back["inf"] == -math.inf and back["none"] is None
    for k in (5, "a", "b", "c", "s"):
        assert back[k].dtype == value[k].dtype and back[k].shape == value[k].shape
        np.testing.assert_array_equal(back[k], value[k])
    assert back["__odd"] == value["__odd"]


def test_unsupported_values_are_refused_not_stringified(tmp_path):
    with pytest.raises(TypeError):
        cache.write_entry(tmp_path / "e.json", "k", {"x": object()}, {})
    with pytest.raises(TypeError):
        cache.write_entry(tmp_path / "e.json", "k", np.array([object()]), {})
    assert not (tmp_path / "e.json").exists()


def test_second_call_reads_the_entry(tmp_path):
    f = Counter({"x": np.linspace(0, 1, 5)})
    a = cache.cached(tmp_path, "demo", {"seed": 1}, f)
    b = cache.cached(tmp_path, "demo", {"seed": 1}, f)
    assert f.calls == 1
    np.testing.assert_array_equal(a["x"], b["x"])
    cache.cached(tmp_path, "demo", {"seed": 2}, f)
    assert f.calls == 2, "other inputs, another key"


def test_a_source_edit_invalidates(tmp_path, monkeypatch):
    f = Counter([1.0])
    cache.cached(tmp_path, "demo", {}, f)
    monkeypatch.setattr(cache, "source_hash", lambda: "0" * 64)  # as after an edit of any .py file
    cache.cached(tmp_path, "demo", {}, f)
    assert f.calls == 2


def test_another_dependency_version_invalidates(tmp_path, monkeypatch):
    f = Counter([1.0])
    cache.cached(tmp_path, "demo", {}, f)
    versions = dict(cache.dependency_versions(), gtsam="0.0.1")
    monkeypatch.setattr(cache, "dependency_versions", lambda: versions)
    cache.cached(tmp_path, "demo", {}, f)
    assert f.calls == 2


def test_source_hash_covers_every_module_of_the_package():
    import sys
    from pathlib import Path

    import unigbp_bench.baselines.kalman  # noqa: F401
    import unigbp_bench.solvers.gbp  # noqa: F401
    import unigbp_bench.studies.sweep  # noqa: F401

    files = set(cache.source_files())
    loaded = {Path(m.__file__).resolve() for name, m in list(sys.modules.items())
              if name.split(".")[0] == "unigbp_bench" and getattr(m, "__file__", None)}
    assert loaded and loaded <= files
    assert len(cache.source_hash()) == 64 and cache.source_hash() == cache.source_hash()


def test_the_hash_changes_with_one_byte_of_source(tmp_path):
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("x = 1\n")
    b.write_text("y = 2\n")
    before = cache.hash_files([a, b])
    a.write_text("x = 2\n")
    assert cache.hash_files([a, b]) != before
    a.write_text("x = 1\n")
    assert cache.hash_files([a, b]) == before


def test_a_truncated_entry_is_reported_and_recomputed(tmp_path, capsys):
    f = Counter({"rmse": 0.125})
    cache.cached(tmp_path, "demo", {}, f)
    path = _entry(tmp_path)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    assert cache.cached(tmp_path, "demo", {}, f) == {"rmse": 0.125}
    assert f.calls == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0] and "truncated" in err[0] and "recomputing" in err[0]
    assert path.read_bytes() == raw, "the entry is written again, whole"


def test_an_edited_entry_is_reported_and_recomputed(tmp_path, capsys):
    f = Counter({"min_distance": 1.3})
    cache.cached(tmp_path, "demo", {}, f)
    path = _entry(tmp_path)
    doc = json.loads(path.read_text())
    doc["value"]["min_distance"] = 0.0  # valid JSON, plausible number: only the checksum tells
    path.write_text(json.dumps(doc))
    assert cache.cached(tmp_path, "demo", {}, f) == {"min_distance": 1.3}
    assert f.calls == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "checksum mismatch" in err


def test_an_entry_under_another_key_or_format_is_not_reused(tmp_path):
    cache.write_entry(tmp_path / "e.json", "k1", [1], {})
    with pytest.raises(cache.CorruptEntry, match="another key"):
        cache.read_entry(tmp_path / "e.json", "k2")
    (tmp_path / "e.json").write_text('{"x": 1}')
    with pytest.raises(cache.CorruptEntry, match="not a"):
        cache.read_entry(tmp_path / "e.json", "k1")
    (tmp_path / "e.json").write_bytes(b"\xff\xfe")
    assert cache.load(tmp_path / "e.json", "k1") is cache.MISSING


def test_study_runs_come_back_bit_exact_and_corrupt_ones_rerun(tmp_path, monkeypatch, capsys):
    from unigbp_bench.control import LoopSettings, run_controller
    from unigbp_bench.studies import experiments

    spec = load_spec("exp1", ["time.duration=0.5", "time.horizon=10"])
    s = LoopSettings(window=10)
    direct = run_controller(spec, "dlqr", s, 3)
    calls = []
    monkeypatch.setattr(experiments, "run_controller", lambda *a, **k: calls.append(a) or run_controller(*a))
    first = experiments.cached_run(spec, "dlqr", s, 3, tmp_path)
    again = experiments.cached_run(spec, "dlqr", s, 3, tmp_path)
    assert len(calls) == 1
    for run in (first, again):
        for k in ("x_true", "u", "x_est"):
            np.testing.assert_array_equal(getattr(run, k), getattr(direct, k))
    assert type(again.seconds_per_step) is float and type(again.gbp_iterations) is int
    path = _entry(tmp_path)
    path.write_bytes(path.read_bytes()[:100])
    experiments.cached_run(spec, "dlqr", s, 3, tmp_path)
    assert len(calls) == 2 and "recomputing" in capsys.readouterr().err


def test_verify_claims_keep_integer_horizons_on_reread(tmp_path, monkeypatch):
    from unigbp_bench.studies import verify

    made = []

    def fake_claims(seeds, progress, **options):
        made.append(seeds)
        return [verify.Claim("T2-dlqr-limit", "K_0(N) -> K_dlqr", "report", 0.01, None, 3,
                             {"max_abs_gain_difference_by_N": {5: 0.1, 20: 0.01, 80: 1e-4}})]

    monkeypatch.setattr(verify.run, "run_claims", fake_claims)
    first = verify.cached_claims(tmp_path, seeds=1, progress=False)
    second = verify.cached_claims(tmp_path, seeds=1, progress=False)
    assert made == [1], "the second call reads the cache"
    series = second[0].detail["max_abs_gain_difference_by_N"]
    assert list(series) == [5, 20, 80] and all(type(n) is int for n in series)
    assert second[0] == first[0] and second[0].ok
