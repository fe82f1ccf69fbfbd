"""The Optuna-tuned LQR the paper compares against (optional: ``pip install ".[tune]"``).

The paper tuned its LQR with Optuna but publishes neither the objective nor the search space. Here:
the KF -> dlqr stack with Q and R scaled by factors a, b (log-uniform in [1e-2, 1e2]), minimising the
mean tracking RMSE over the robots on a *tuning* noise seed that no reported run uses. The untuned
weights (a = b = 1) are the first trial, so the tuned controller is never worse on that seed.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from unigbp_bench.spec import Spec

TUNING_SEED = 10_000


def available() -> bool:
    try:
        import optuna  # noqa: F401
    except ImportError:
        return False
    return True


def scaled(spec: Spec, a: float, b: float) -> Spec:
    w = spec.weights
    return dataclasses.replace(spec, weights=dataclasses.replace(w, Q=a * w.Q, S=a * w.S, R=b * w.R))


def tune_dlqr(spec: Spec, settings, trials: int = 30) -> dict:
    """Best (a, b) and the objective before/after; deterministic (TPE sampler seeded)."""
    import optuna

    from unigbp_bench.control import n_steps, references, run_controller

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    ref = references(spec, n_steps(spec))

    def rmse(s: Spec) -> float:
        run = run_controller(s, "dlqr", settings, TUNING_SEED)
        e = np.linalg.norm(run.x_true[:, :, :2] - ref[:, :, :2], axis=-1)
        return float(np.mean(np.sqrt(np.mean(e ** 2, axis=1))))

    study = optuna.create_study(direction="minimize", sampler=optuna.samplers.TPESampler(seed=0))
    study.enqueue_trial({"q_scale": 1.0, "r_scale": 1.0})
    study.optimize(lambda t: rmse(scaled(spec, t.suggest_float("q_scale", 1e-2, 1e2, log=True),
                                         t.suggest_float("r_scale", 1e-2, 1e2, log=True))), n_trials=trials)
    return {"q_scale": study.best_params["q_scale"], "r_scale": study.best_params["r_scale"],
            "rmse_untuned": study.trials[0].value, "rmse_tuned": study.best_value, "trials": trials,
            "objective": "mean tracking RMSE over robots, tuning seed", "seed": TUNING_SEED}
