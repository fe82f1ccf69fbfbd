"""The Optuna-tuned dlqr row: never worse than the untuned gains on its tuning seed, reproducible."""

import dataclasses

import numpy as np
import pytest

from unigbp_bench.control import LoopSettings, n_steps, references, run_controller
from unigbp_bench.spec import load_spec


def test_optuna_tuned_lqr_is_never_worse_on_its_tuning_seed():
    pytest.importorskip("optuna")  # in the test extra; optional for users (".[tune]")
    from unigbp_bench.studies import tuning

    spec = dataclasses.replace(load_spec("exp1"), duration=3.0)
    s = LoopSettings(window=10)
    t = tuning.tune_dlqr(spec, s, trials=8)
    assert t["rmse_tuned"] <= t["rmse_untuned"]
    again = tuning.tune_dlqr(spec, s, trials=8)
    assert again == t, "seeded sampler: the same tuning every run"
    ref = references(spec, n_steps(spec))
    run = run_controller(tuning.scaled(spec, t["q_scale"], t["r_scale"]), "dlqr", s, tuning.TUNING_SEED)
    e = np.linalg.norm(run.x_true[:, :, :2] - ref[:, :, :2], axis=-1)
    assert np.mean(np.sqrt(np.mean(e ** 2, axis=1))) == pytest.approx(t["rmse_tuned"], rel=1e-12)
