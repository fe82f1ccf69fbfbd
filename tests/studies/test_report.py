"""The main job's parallel tail: the studies' and verify's figures and the shipped specs' comparisons as pool tasks."""

import pytest

from unigbp_bench.executor import run_tasks
from unigbp_bench.studies.experiments import run_study
from unigbp_bench.studies.report import report_task


@pytest.mark.slow
def test_study_figures_drawn_as_report_tasks_are_the_studys_own(tmp_path):
    """A study whose figures are handed back (``figures=[...]``) and drawn by worker processes writes the
    same figures, byte for byte, and metrics.md shows the same ones, as one that draws them itself."""
    own = tmp_path / "own"
    run_study("exp3", own, seeds=1, duration=1.0, progress=False)
    deferred, jobs = tmp_path / "deferred", []
    run_study("exp3", deferred, seeds=1, duration=1.0, progress=False, figures=jobs)
    assert len(jobs) == 1 and not list((deferred / "exp3").glob("*.png"))  # nothing drawn yet
    outcomes = run_tasks(report_task, [("figures", *jobs[0])], jobs=2, progress=False)
    assert all(o.ok for o in outcomes)
    pngs = sorted(p.name for p in (own / "exp3").glob("*.png"))
    assert pngs and pngs == sorted(p.name for p in (deferred / "exp3").glob("*.png"))
    for name in pngs:
        assert (own / "exp3" / name).read_bytes() == (deferred / "exp3" / name).read_bytes(), name

    def shown(folder):
        return [line for line in (folder / "exp3" / "metrics.md").read_text().splitlines() if "![" in line]

    assert shown(own) and shown(own) == shown(deferred)


@pytest.mark.slow
def test_verify_figures_drawn_as_a_report_task_are_verifys_own(tmp_path):
    """verify's two figures drawn by a worker (the report's tail) are those ``write_outputs`` draws
    itself, byte for byte; once drawn they are current (a rerun draws nothing)."""
    from unigbp_bench.studies.verify import Cases, write_outputs
    from unigbp_bench.studies.verify.outputs import figures_current
    from unigbp_bench.studies.verify.run import STAGES

    cases = Cases(seeds=1)
    claims = [c for label, stage in STAGES if label.startswith(("T2", "T4 joint")) for c in stage(cases)]
    own, deferred = tmp_path / "own", tmp_path / "deferred"
    write_outputs(claims, own)
    write_outputs(claims, deferred, figures=False)
    assert not list(deferred.glob("*.png")) and not figures_current(claims, deferred)
    outcomes = run_tasks(report_task, [("verify-figures", claims, deferred)], jobs=2, progress=False)
    assert all(o.ok for o in outcomes) and figures_current(claims, deferred)
    pngs = sorted(p.name for p in own.glob("*.png"))
    assert pngs == ["verify_gbp_error.png", "verify_series.png"]
    for name in pngs:
        assert (own / name).read_bytes() == (deferred / name).read_bytes(), name
