import os
import shutil
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

torch.set_flush_denormal(True)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


@pytest.fixture
def tiny_opts():
    """Options of configs/tiny.yaml (the test-size models of the paper's code paths)."""
    from data_fixtures import tiny_options

    return tiny_options()


@pytest.fixture(scope="module")
def synthetic_small(tmp_path_factory):
    """One 8-frame synthetic sequence at 64×80 (the fault and interruption tests' data), made once per module."""
    from endoufm.datasets.synthetic import make_synthetic_dataset

    out = tmp_path_factory.mktemp("faults_synthetic")
    return make_synthetic_dataset(str(out), num_sequences=1, frames_per_sequence=8, height=64, width=80, seed=3)


@pytest.fixture
def synthetic_copy(synthetic_small, tmp_path):
    """A private copy of the synthetic dataset, to corrupt."""
    root = str(tmp_path / "data")
    shutil.copytree(synthetic_small["data_path"], root)
    return {"data_path": root, "split_dir": os.path.join(root, "splits")}
