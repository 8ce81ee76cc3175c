"""BLAS threads in the processes that solve (api/blas.py): the ``cellcal`` CLI's process and
the service's run with BLAS limited to one thread, CELLCAL_BLAS_THREADS overrides the count or
lifts the limit, and a bad value is refused in one line (exit 2)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from api.blas import BLAS_THREADS_ENV, blas_threads_setting

# Runs the real CLI entry (api.cli.main) on a small simulated campaign in a fresh process, then
# prints what threadpoolctl sees of that process's BLAS libraries.
_PROBE = """
import json, sys
from api.cli import main
code = main(["simulate", sys.argv[1], "--poses", "12", "--seed", "3"])
from threadpoolctl import threadpool_info
print(json.dumps({"code": code, "blas": [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]}))
"""

# The service: its startup (api/app.py lifespan) applies the limit before the first request.
_SERVICE_PROBE = """
import json, sys
from fastapi.testclient import TestClient
from api.app import create_app
from api.security import KeyRing
from api.settings import settings_from_dict
from threadpoolctl import threadpool_info
settings = settings_from_dict({"service": {"data_dir": sys.argv[1]}})
with TestClient(create_app(settings, keyring=KeyRing({}))) as c:
    assert c.get("/v1/health").status_code == 200
    print(json.dumps([i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]))
"""


def _env(value: str | None) -> dict:
    """This process's environment with CELLCAL_BLAS_THREADS set to value (None: unset)."""
    env = {k: v for k, v in os.environ.items() if k != BLAS_THREADS_ENV}
    if value is not None:
        env[BLAS_THREADS_ENV] = value
    return env


def _probe(tmp_path, value: str | None) -> dict:
    p = subprocess.run([sys.executable, "-c", _PROBE, str(tmp_path / "campaign")], capture_output=True,
                       text=True, env=_env(value), timeout=300)  # s: a bound for a loaded 2-core machine, not a measure
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_cli_process_runs_blas_on_one_thread(tmp_path):
    out = _probe(tmp_path, None)
    assert out["code"] == 0
    assert out["blas"], "numpy/scipy loaded no BLAS that threadpoolctl sees"
    assert out["blas"] == [1] * len(out["blas"])


def test_service_runs_blas_on_one_thread(tmp_path):
    p = subprocess.run([sys.executable, "-c", _SERVICE_PROBE, str(tmp_path / "data")], capture_output=True,
                       text=True, env=_env(None), timeout=300)  # s: a bound, not a measure
    assert p.returncode == 0, p.stderr
    blas = json.loads(p.stdout.strip().splitlines()[-1])
    assert blas and blas == [1] * len(blas)


def test_env_sets_the_count(tmp_path):
    # 3 differs from both the limit (1) and OpenBLAS's own default on a 2-core machine (2).
    out = _probe(tmp_path, "3")
    assert out["code"] == 0
    assert out["blas"] == [3] * len(out["blas"])


def test_env_default_lifts_the_limit(tmp_path):
    out = _probe(tmp_path, "default")
    assert out["code"] == 0
    # Without a limit OpenBLAS starts one thread per core it sees (or OPENBLAS_NUM_THREADS).
    expected = int(os.environ.get("OPENBLAS_NUM_THREADS") or os.cpu_count())
    assert out["blas"] == [expected] * len(out["blas"])


def test_bad_value_is_refused_in_one_line(tmp_path):
    p = subprocess.run([sys.executable, "-m", "api.cli", "simulate", str(tmp_path / "c"), "--poses", "12"],
                       capture_output=True, text=True, env=_env("many"), timeout=300)  # s: a bound, not a measure
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0
    assert BLAS_THREADS_ENV in p.stderr and "'many'" in p.stderr
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize("raw, expected", [("", 1), (" 4 ", 4), ("DEFAULT", None)])
def test_setting_parses(raw, expected):
    assert blas_threads_setting({BLAS_THREADS_ENV: raw}) == expected


@pytest.mark.parametrize("raw", ["0", "-1", "1.5", "two"])
def test_setting_refuses(raw):
    with pytest.raises(ValueError, match=BLAS_THREADS_ENV):
        blas_threads_setting({BLAS_THREADS_ENV: raw})
