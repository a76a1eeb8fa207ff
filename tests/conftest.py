"""Shared test set-up."""

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    """Small models run fastest, and steadiest, on one thread on the 2-core CI machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def dynamo_only(monkeypatch):
    """Compile with dynamo's ``eager`` backend: the same dynamo graphs, signatures and guards,
    run without compiling kernels (``tests/test_compiled.py`` says which tests check inductor's
    kernels)."""
    from ac2vla_rl.models import compiled

    monkeypatch.setattr(compiled, "DEFAULT_BACKEND", "eager")
