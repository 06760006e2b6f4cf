import os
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
    from endoufm.options import GROUPS, build_parser, load_config_file, options_from_dict

    parser = build_parser(GROUPS.keys())
    values = load_config_file(os.path.join(ROOT, "configs", "tiny.yaml"), parser)
    values.pop("__other__")
    return options_from_dict(values)
