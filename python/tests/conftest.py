import contextlib
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent.parent
sys.path.insert(0, str(TESTS))


def pytest_configure(config):
    # metaworld's experts warn about large gains on every call; keep the output readable
    config.addinivalue_line("filterwarnings", "ignore:Constant\\(s\\) may be too high")


@pytest.fixture(scope="session")
def openpi_python() -> str:
    py = os.environ.get("MANIFLOW_OPENPI_PYTHON", str(REPO / ".venv-openpi" / "bin" / "python"))
    if not Path(py).exists():
        pytest.skip(f"openpi venv python not found at {py} (run scripts/setup_python.sh)")
    return py


@contextlib.contextmanager
def fake_server(*args: str):
    """Start `python -m maniflow_envs.fake_server --port 0 ARGS`; yield its port."""
    proc = subprocess.Popen(
        [sys.executable, "-W", "ignore", "-m", "maniflow_envs.fake_server", "--port", "0", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        line = proc.stdout.readline()
        m = re.search(r"listening on ws://[^:]+:(\d+)", line)
        if not m:
            proc.kill()
            raise RuntimeError(f"fake_server did not start: {line!r} {proc.stderr.read()}")
        yield int(m.group(1))
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture
def fake_server_factory():
    return fake_server
