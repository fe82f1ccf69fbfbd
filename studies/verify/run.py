"""Running the claims: :data:`STAGES` (each claim family a stage), :func:`run_claims` (the stages as
independent tasks of an executor), :func:`cached_claims` (an earlier run's claims when the specs, seeds
and code are the same) and :func:`run_verify`, the ``unigbp-bench verify`` command.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from unigbp_bench import tables
from unigbp_bench.solvers.kernels import compile_chain_kernels, compile_kernels
from unigbp_bench.spec import load_spec
from unigbp_bench.studies.verify.backends import t0_claims
from unigbp_bench.studies.verify.claims import Cases, Claim
from unigbp_bench.studies.verify.control import t2_claims, t3_claims
from unigbp_bench.studies.verify.distributed import t5_claims
from unigbp_bench.studies.verify.estimation import t1_claims, t1_closed_loop_claims
from unigbp_bench.studies.verify.joint import t4_claims, t4_closed_loop_claims
from unigbp_bench.studies.verify.outputs import claim_rows, write_outputs

STAGES = (("T0 backend agreement", t0_claims), ("T1 estimation = RTS", t1_claims),
          ("T1 in closed loop", t1_closed_loop_claims), ("T2 control = LQR", t2_claims),
          ("T3 the paper's graph", t3_claims), ("T4 joint gap", t4_claims),
          ("T4 in closed loop", t4_closed_loop_claims), ("T5 distributed", t5_claims))

#: The order the stages are handed to an executor: T5 (about half of verify's work, 11 s of 24 on the
#: development machine) first, so that two workers finish together instead of one running T5 alone at the end.
SUBMIT_ORDER = (7, 0, 2, 6, 1, 3, 4, 5)


def _stage_claims(index: int, cases: Cases) -> list[Claim]:
    """The claims of ``STAGES[index]`` (one task of the executor)."""
    return STAGES[index][1](cases)


def run_claims(seeds: int = 2, progress: bool = True, executor: str = "local", jobs: int = 1,
               scheduler: str | None = None) -> list[Claim]:
    """Every stage's claims; the stages are independent tasks of :func:`unigbp_bench.executor.run_tasks`
    (by default one after the other in this process)."""
    from unigbp_bench.executor import run_tasks

    cases = Cases(seeds)
    ran = run_tasks(_stage_claims, [(i, cases) for i in SUBMIT_ORDER], executor=executor, jobs=jobs,
                    scheduler=scheduler, retries=0, desc="verify", progress=progress, setup=compile_kernels,
                    warm=compile_chain_kernels)
    outcomes = [o for _, o in sorted(zip(SUBMIT_ORDER, ran, strict=True), key=lambda pair: pair[0])]
    claims = []
    for (label, _stage), o in zip(STAGES, outcomes, strict=True):
        if not o.ok:
            raise RuntimeError(f"verify: {label}: {o.error}")
        claims += o.value
    return claims


def cached_claims(out: Path, seeds: int = 2, progress: bool = True, **executor_options) -> list[Claim]:
    """:func:`run_claims`, or the stored claims of an earlier run with the same specs, seeds and code
    (:mod:`unigbp_bench.cache`: the key hashes the package source; numbers and keys keep their types)."""
    from unigbp_bench.cache import cached

    inputs = {"specs": [load_spec(n).fingerprint() for n in ("exp1", "exp2", "exp3")], "seeds": seeds}
    raw = cached(Path(out) / ".cache", "verify", inputs,
                 lambda: [dataclasses.asdict(c) for c in run_claims(seeds, progress, **executor_options)])
    return [Claim(**{k: v for k, v in c.items() if k != "ok"}) for c in raw]


def run_verify(out: Path, seeds: int = 2, progress: bool = True, **executor_options) -> int:
    """Run every claim, print the table, write the outputs; 0 when every claim is ok.

    ``executor_options``: ``executor``, ``jobs``, ``scheduler`` of :func:`run_claims`."""
    claims = cached_claims(out, seeds, progress, **executor_options)
    write_outputs(claims, out)
    print(tables.markdown(claim_rows(claims), digits=3))
    failed = [c.id for c in claims if not c.ok]
    print(f"wrote {Path(out) / 'verify.md'} and verify.json")
    if failed:
        print("claims not ok: " + ", ".join(failed))
        return 1
    return 0
