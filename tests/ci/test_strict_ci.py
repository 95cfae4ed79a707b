"""Under CI=true a skipped test fails (with its reason); skips allowed by marker stay skips; the summary counts
skips by reason. Runs pytest on a generated test file with the project's own conftest."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

TESTS = '''
import pytest

def test_needs_something_missing():
    pytest.skip("SeaweedFS `weed` binary not found")

@pytest.mark.skip_ok_in_ci("needs a GPU")
def test_needs_a_gpu():
    pytest.skip("no GPU here")
'''


def _run(tmp_path: Path, ci: str | None) -> subprocess.CompletedProcess:
    shutil.copy(ROOT / "tests" / "conftest.py", tmp_path / "conftest.py")
    shutil.copy(ROOT / "tests" / "shared_data.py", tmp_path / "shared_data.py")  # the conftest imports it
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")  # the same markers and options
    (tmp_path / "test_generated.py").write_text(TESTS)
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    if ci is not None:
        env["CI"] = ci
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-q", "--rootdir",
                           str(tmp_path), "-c", str(tmp_path / "pyproject.toml"), str(tmp_path / "test_generated.py")],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)


def test_a_skip_fails_under_ci_unless_allowed(tmp_path):
    out = _run(tmp_path, "true")
    assert out.returncode == 1, out.stdout
    assert "1 failed, 1 skipped" in out.stdout and "passed" not in out.stdout, out.stdout
    assert "CI=true: this test was skipped" in out.stdout and "weed" in out.stdout


def test_without_ci_skips_are_skips_and_counted_by_reason(tmp_path):
    out = _run(tmp_path, None)
    assert out.returncode == 0, out.stdout
    assert "2 skipped" in out.stdout and "failed" not in out.stdout, out.stdout
    assert "skipped tests, by reason" in out.stdout and "weed" in out.stdout and "no GPU here" in out.stdout
