"""Build hook: record the git commit the package is built from (``unigbp_bench/BUILD_COMMIT``), so that
a non-editable install names its commit in every table's provenance (``unigbp_bench.tables.provenance``).
Everything else about the build is in pyproject.toml."""

import subprocess
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py


def _git(*args: str) -> str | None:
    try:
        p = subprocess.run(["git", "-C", str(Path(__file__).resolve().parent), *args], capture_output=True,
                           text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return p.stdout.strip() if p.returncode == 0 else None


class BuildWithCommit(build_py):
    def run(self):
        super().run()
        if self.editable_mode:  # an editable install reads the checkout itself (provenance asks git)
            return
        commit = _git("rev-parse", "--short=12", "HEAD")
        if commit:  # not a git checkout (an sdist): no file, and provenance says nothing of a commit
            dirty = _git("status", "--porcelain", "--untracked-files=no")
            target = Path(self.build_lib) / "unigbp_bench" / "BUILD_COMMIT"
            target.write_text(commit + (" (with local changes)" if dirty else "") + "\n")


setup(cmdclass={"build_py": BuildWithCommit})
