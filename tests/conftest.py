"""Shared fixtures: the repository's models and a writer for model-file variants."""

import json
import os
from pathlib import Path

import matplotlib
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
