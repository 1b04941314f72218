"""Shared fixtures for the model tests: small models and images, two CPU threads."""
import pytest
import torch

torch.set_num_threads(2)


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    from model import VGGT
    return VGGT.from_config("tiny").eval()


@pytest.fixture
def frames():
    g = torch.Generator().manual_seed(1)
    return torch.rand(2, 3, 112, 112, generator=g)
