"""The whole ``unigbp-bench verify`` run (every stage, T0-T5, one random spec per mode), shared by the
slow tests of this folder: run once per session, only when a slow test asks for it."""

import json

import pytest

from unigbp_bench import cli


@pytest.fixture(scope="session")
def verify_run(tmp_path_factory):
    """``(exit code, output folder)`` of ``unigbp-bench verify --seeds 1``."""
    out = tmp_path_factory.mktemp("verify")
    rc = cli.main(["verify", "--out", str(out), "--seeds", "1"])
    return rc, out


@pytest.fixture(scope="session")
def verify_claims(verify_run):
    """The claims of :func:`verify_run`'s ``verify.json``, by id."""
    _, out = verify_run
    return {c["id"]: c for c in json.loads((out / "verify.json").read_text())["claims"]}
