"""Shared fixtures: the repository's models and a writer for model-file variants."""

import contextlib
import json
import os
from pathlib import Path

# One BLAS thread per process, set before numpy loads (a user's own setting is kept): the suite's matrices are
# small (tens to a few hundred rows), where OpenBLAS's threads only contend with each other, with the Dask
# workers and with the subprocesses the tests start. Measured on the 2-core box under load:
# tests/test_design.py -k many_modes took 13-53 s with the default two threads, 2.7-3.3 s with one.
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import matplotlib  # noqa: E402  (after the thread settings: it imports numpy)
import pytest

matplotlib.use("Agg")  # no display in tests

MODELS = Path(__file__).resolve().parents[1] / "models"

PAPER_TOML = (MODELS / "bazezew_pinpin.toml").read_text()


@pytest.fixture(scope="session", autouse=True)
def private_compile_cache(tmp_path_factory):
    """Compiled nonlinear residuals go to a folder of the test session, not the user's ~/.cache."""
    before = os.environ.get("FLEXCTRL_CACHE_DIR")
    os.environ["FLEXCTRL_CACHE_DIR"] = str(tmp_path_factory.mktemp("flexctrl-cache"))
    yield
    if before is None:
        del os.environ["FLEXCTRL_CACHE_DIR"]
    else:
        os.environ["FLEXCTRL_CACHE_DIR"] = before


@pytest.fixture
def write_model(tmp_path):
    """Write a model file (default: the paper's) with text replacements applied."""

    def write(text: str = PAPER_TOML, replace: dict[str, str] | None = None, name: str = "arm.toml") -> Path:
        for old, new in (replace or {}).items():
            assert old in text, f"fixture: {old!r} not in the model text"
            text = text.replace(old, new)
        path = tmp_path / name
        path.write_text(text)
        return path

    return write


def strict_loads(text: str):
    """json.loads refusing NaN and Infinity, as a strict JSON parser does."""
    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")
    return json.loads(text, parse_constant=refuse)


@contextlib.contextmanager
def cluster_from_user_env(workers: int = 2):
    """``flexctrl.sweep_cluster.local_cluster(workers)`` started from an environment without the suite's BLAS
    setting, as a user's shell is, so that the workers' one BLAS thread is local_cluster's doing."""
    from flexctrl.sweep_cluster import local_cluster

    with contextlib.ExitStack() as stack:
        saved = {v: os.environ.pop(v, None) for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
        try:
            cluster = stack.enter_context(local_cluster(workers))
        finally:
            os.environ.update({v: value for v, value in saved.items() if value is not None})
        yield cluster
