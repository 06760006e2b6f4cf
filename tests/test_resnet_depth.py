"""``--depth_net resnet18`` (monodepth2's ResnetEncoder(18) + DepthDecoder) in training and evaluation."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    from endoufm.datasets.synthetic import make_synthetic_dataset

    out = tmp_path_factory.mktemp("synthetic32")
    return make_synthetic_dataset(str(out), num_sequences=2, frames_per_sequence=8, height=128, width=160, seed=3)


@pytest.mark.parametrize("loss_variant", ["monodepth2", "endoufm"])
def test_resnet18_depth_net_trains_and_its_checkpoint_loads(tiny_opts, synthetic, tmp_path, loss_variant):
    from endoufm.checkpoints import load_networks
    from endoufm.training.trainer import Trainer

    opts = tiny_opts
    opts.data_path, opts.split, opts.eval_split = synthetic["data_path"], synthetic["split_dir"], synthetic["split_dir"]
    opts.height, opts.width, opts.sam_input_size = 128, 160, [128, 160]
    opts.batch_size, opts.num_epochs, opts.max_steps, opts.num_threads = 2, 1, 2, 1
    opts.log_dir, opts.model_name, opts.lambda_mes = str(tmp_path / "runs"), "r18", 0.0
    opts.depth_net, opts.loss_variant = "resnet18", loss_variant
    trainer = Trainer(opts)
    before = {k: v.clone() for k, v in trainer.nets["depth"].state_dict().items()}
    history = trainer.train()
    assert len(history) == 2 and all(torch.isfinite(torch.tensor(float(h["total"]))) for h in history)
    after = trainer.nets["depth"].state_dict()
    assert not torch.equal(before["decoder.decoder.13.conv.weight"], after["decoder.decoder.13.conv.weight"])
    assert torch.equal(before["encoder.encoder.fc.weight"], after["encoder.encoder.fc.weight"])  # unused, frozen
    stored, nets = load_networks(str(tmp_path / "runs" / "r18" / "models" / "weights_last"), ("depth",))
    assert stored.depth_net == "resnet18"
    assert torch.equal(nets["depth"].state_dict()["decoder.decoder.13.conv.weight"], after["decoder.decoder.13.conv.weight"])


def test_resnet18_depth_net_refuses_sizes_that_are_not_multiples_of_32(tiny_opts):
    from endoufm.networks.build import build_networks
    from endoufm.options import OptionsError

    tiny_opts.depth_net, tiny_opts.height, tiny_opts.width = "resnet18", 64, 80
    with pytest.raises(OptionsError, match="multiples of 32.*--width 80"):
        build_networks(tiny_opts, ("depth",))
