"""Shared test set-up.

The suite runs on ``pytest-xdist`` workers (``addopts`` in ``pyproject.toml``: one per core, at
most 4, each test module on one worker, ``--dist loadscope --no-loadscope-reorder``). The
longest modules are collected first (:data:`LONGEST_FIRST`), so that the workers start on them
and the short ones fill in after.
"""

import pytest
import torch
from _tiny import tiny_vla_config

#: the modules that take longest, longest first (a serial run from cold compile caches on the
#: 2-core CI machine: about 270, 170 (test_suite, before the perturbed suite joined it), 150,
#: 100, 100, 90 (test_perturbation) and 75 s; test_experiments about 130 s in one process on
#: a loaded machine; the rest take under 45 s each)
LONGEST_FIRST = (
    "test_kill9_and_determinism",
    "test_suite",
    "test_experiments",
    "test_demos",
    "test_compiled",
    "test_distill",
    "test_perturbation",
    "test_envs",
)


def pytest_collection_modifyitems(config, items):
    """The :data:`LONGEST_FIRST` modules first, in that order; then the others as collected."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.module.__name__.rpartition(".")[2], len(rank)))


@pytest.fixture(autouse=True)
def _one_thread():
    """Small models run fastest, and steadiest, on one thread on the 2-core CI machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def tiny_config():
    """A new tiny teacher configuration (:func:`_tiny.tiny_vla_config`: 3 layers of width 32)."""
    return tiny_vla_config()


@pytest.fixture
def dynamo_only(monkeypatch):
    """Compile with dynamo's ``eager`` backend: the same dynamo graphs, signatures and guards,
    run without compiling kernels (``tests/test_compiled.py`` says which tests check inductor's
    kernels)."""
    from ac2vla_rl.models import compiled

    monkeypatch.setattr(compiled, "DEFAULT_BACKEND", "eager")
