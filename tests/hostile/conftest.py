"""Fixtures of the hostile-input suite, and the README table check's view of every case."""

from __future__ import annotations

import numpy as np
import pytest

from tests.hostile._kit import TINY_ARCH_KW, tiny_sd, write_tiny_model_dir

ALL_CASES: dict = {}


def pytest_configure(config):
    config.addinivalue_line("markers", "outcome(text): the expected outcome of a hostile case (README table)")


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(session, config, items):
    """Remember every hostile case before -k/-m deselect any (the README check needs all)."""
    for item in items:
        if "tests/hostile/" in item.nodeid:
            m = item.get_closest_marker("outcome")
            doc = (getattr(item, "function", None).__doc__ or "").strip().splitlines()
            ALL_CASES[item.nodeid.split("tests/hostile/", 1)[1]] = m.args[0] if m else (doc[0] if doc else "")


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory):
    """A tiny encoder in stp_hub's format, the ``--model`` of the CLI cases."""
    return write_tiny_model_dir(tmp_path_factory.mktemp("tinymodel") / "model")


@pytest.fixture(scope="session")
def tiny_enc(tiny_model_dir):
    from stp_hub import load_stp

    return load_stp(tiny_model_dir)


@pytest.fixture(scope="session")
def tiny_encoder_sd():
    return tiny_sd(seed=0)


@pytest.fixture()
def rng():
    return np.random.default_rng(0)


__all__ = ["TINY_ARCH_KW"]
