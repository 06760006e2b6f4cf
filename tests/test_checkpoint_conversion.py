"""Released-checkpoint layouts (the EndoUFM authors', monodepth2's) ↔ our networks, and the converter.

The layouts come from the shared key maps (``../shared/data/checkpoint_keys/*.json``: key → shape), never from
the code under test: state dicts of those shapes are built here and must be consumed key for key; our networks
exported back must give exactly those keys and shapes; round trips through the files must give identical outputs.
"""

from __future__ import annotations

import copy
import json
import os

import pytest
import torch

from endoufm.checkpoints import layouts
from endoufm.checkpoints.convert import authors_decomposition_options, authors_depth_options, convert_folder
from endoufm.networks.pretrained.common import CheckpointKeyError
from endoufm.options import OptionsError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
KEY_DIRS = [os.path.join(ROOT, "tests", "data", "checkpoint_keys"),
            os.path.join(ROOT, "..", "shared", "data", "checkpoint_keys"),
            "/work/shared/data/checkpoint_keys"]


def _keys(name):
    for d in KEY_DIRS:
        path = os.path.join(d, name)
        if os.path.isfile(path):
            with open(path) as f:
                return json.load(f)
    pytest.skip(f"key map {name} not found in {KEY_DIRS}")


def _tensors(shapes, prefix=""):
    """A state dict of the json's shapes (values irrelevant: zeros; ints / bools as json strings say)."""
    out = {}
    for k, v in shapes.items():
        if isinstance(v, list):
            out[prefix + k] = torch.zeros(v)
        elif str(v).startswith("int"):
            out[prefix + k] = 256
        elif str(v).startswith("bool"):
            out[prefix + k] = False
    return out


def _shapes(state):
    return {k: list(v.shape) for k, v in state.items()}


def _opts(**values):
    from endoufm.options import options_from_dict

    return options_from_dict(values)


def _build(values, names):
    from endoufm.checkpoints import build_seeded

    return build_seeded(_opts(**values), names)


def _randomise(net, seed=0):
    """Every floating tensor random (zero-initialised B, LayerNorms and heads would hide mapping errors)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for t in list(net.parameters()) + [b for b in net.buffers() if b.is_floating_point()]:
            t.copy_(torch.rand(t.shape, generator=g) * 0.2 + (0.9 if t.dim() == 1 else -0.1))
    return net


# ------------------------------------------------------------------------------ the shared layouts, key for key

@pytest.mark.parametrize("variant", ["rvlora", "lora", "dvlora", "none"])
def test_authors_depth_model_layouts_are_consumed_key_for_key(variant):
    shapes = _keys("endoufm_authors_depth_model.json")[variant]
    state = _tensors(shapes)
    values = authors_depth_options(state, "depth_model.pth")
    expected = {"rvlora": ("rvlora", 4, 4.0), "dvlora": ("rvlora", 4, 4.0), "lora": ("lora", 4, 1.0),
                "none": ("none", 4, 4.0)}[variant]
    assert (values["depth_adapter"], values["adapter_rank"], values["adapter_alpha"]) == expected
    assert values["res_dsc_blocks"] == [2, 5, 8, 11] and values["depth_encoder"] == "vitb"
    net = _build(values, ("depth",))["depth"]
    mapped, dropped = layouts.to_ours(state, layouts.AUTHORS_DEPTH, net.state_dict(), "depth_model.pth")
    assert dropped == [] and set(mapped) == set(net.state_dict())
    exported = layouts.export_layout(net, layouts.AUTHORS_DEPTH)
    assert _shapes(exported) == shapes  # every key, every shape of the authors' file
    assert sum(p.numel() for p in net.parameters()) == sum(torch.Size(s).numel() for s in shapes.values())


def test_authors_weights_folder_layouts_are_consumed_key_for_key():
    files = _keys("endoufm_authors_weights_folder.json")
    assert files["depth_model.pth"] == _keys("endoufm_authors_depth_model.json")["rvlora"]
    enc = _tensors(files["decompose_encoder.pth"])
    values = authors_decomposition_options(enc, "decompose_encoder.pth")
    assert (values["decomp_adapter"], values["decomp_adapter_rank"], values["decomp_adapter_blocks"]) == ("rvlora", 4, 3)
    nets = _build({**values, "decomp_encoder": values["decomp_encoder"]}, ("decomposition", "pose", "adjust"))
    cases = [("decomposition", layouts.AUTHORS_DECOMPOSITION,
              {**files["decompose_encoder.pth"], **files["decompose_decoder.pth"]}),
             ("adjust", layouts.AUTHORS_ADJUST, files["adjust_net.pth"]),
             ("pose", layouts.MONODEPTH2_POSE, {**{f"pose_encoder.{k}": v for k, v in files["pose_encoder.pth"].items()},
                                                **{f"pose.{k}": v for k, v in files["pose.pth"].items()}})]
    for name, layout, shapes in cases:
        net = nets[name]
        mapped, dropped = layouts.to_ours(_tensors(shapes), layout, net.state_dict(), name)
        assert set(mapped) == set(net.state_dict()), name
        exported = _shapes(layouts.export_layout(net, layout))
        assert exported == {k: v for k, v in shapes.items() if k not in dropped}, name
        assert all(k.startswith(layout.dropped) for k in dropped), name
    # what is dropped: SAM's prompt encoder and mask decoder, torchvision's fc of the pose encoder
    assert {k.split(".")[1] for k in files["decompose_encoder.pth"] if not k.startswith("medsam.image_encoder.")} \
        == {"prompt_encoder", "mask_decoder"}


def test_monodepth2_depth_net_matches_the_layout_file():
    files = _keys("monodepth2_layout.json")
    shapes = {**files["encoder.pth"], **files["depth.pth"]}
    tensors = {k: v for k, v in shapes.items() if isinstance(v, list)}
    net = _build({"depth_net": "resnet18"}, ("depth",))["depth"]
    # our ResNetDepthNet holds monodepth2's ResnetEncoder and DepthDecoder as .encoder and .decoder
    assert {k: list(v.shape) for k, v in net.state_dict().items()} == {f"{k.split('.')[0]}.{k}": v
                                                                        for k, v in tensors.items()}
    count = sum(torch.Size(s).numel() for k, s in tensors.items() if not k.endswith(("running_mean", "running_var",
                                                                                     "num_batches_tracked")))
    assert sum(p.numel() for p in net.parameters()) == count
    mapped, _ = layouts.to_ours(_tensors(tensors), layouts.MONODEPTH2_DEPTH, net.state_dict(), "monodepth2")
    assert set(mapped) == set(net.state_dict())
    out = net.eval()(torch.rand(1, 3, 64, 96))
    assert [tuple(out[("disp", s)].shape) for s in range(4)] == [(1, 1, 64 // 2 ** s, 96 // 2 ** s) for s in range(4)]


def test_monodepth2_pose_files_load_strictly_and_a_missing_key_is_named():
    files = _keys("monodepth2_layout.json")
    state = {**_tensors(files["pose_encoder.pth"], "pose_encoder."), **_tensors(files["pose.pth"], "pose.")}
    net = _build({}, ("pose",))["pose"]
    layouts.load_layout(net, state, layouts.MONODEPTH2_POSE, "pose files")
    broken = dict(state)
    broken.pop("pose.net.3.bias")
    with pytest.raises(CheckpointKeyError, match=r"missing keys \(1\): decoder\.pose_2\.bias"):
        layouts.load_layout(net, broken, layouts.MONODEPTH2_POSE, "pose files")


# ------------------------------------------------------------------------------ round trips through the files

def _tiny_authors_folder(folder, adapter="rvlora"):
    """Our tiny networks (every tensor random) saved in the authors' layout; returns (nets, values)."""
    values = {"depth_encoder": "tiny", "depth_adapter": adapter, "adapter_rank": 2, "adapter_alpha": 2.0 if adapter != "lora" else 1.0,
              "res_dsc_blocks": [1, 3], "pose_encoder": "tiny", "height": 64, "width": 96}
    nets = {k: _randomise(v.eval(), i) for i, (k, v) in enumerate(_build(values, ("depth", "pose", "adjust")).items())}
    os.makedirs(folder, exist_ok=True)
    torch.save(layouts.export_layout(nets["depth"], layouts.AUTHORS_DEPTH), os.path.join(folder, "depth_model.pth"))
    torch.save(layouts.export_layout(nets["adjust"], layouts.AUTHORS_ADJUST), os.path.join(folder, "adjust_net.pth"))
    pose = layouts.export_layout(nets["pose"], layouts.MONODEPTH2_POSE)
    torch.save({k[len("pose_encoder."):]: v for k, v in pose.items() if k.startswith("pose_encoder.")},
               os.path.join(folder, "pose_encoder.pth"))
    torch.save({k[len("pose."):]: v for k, v in pose.items() if k.startswith("pose.")}, os.path.join(folder, "pose.pth"))
    return nets, values


@pytest.mark.parametrize("adapter", ["rvlora", "lora"])
def test_authors_round_trip_gives_identical_outputs(tmp_path, adapter):
    from endoufm.checkpoints import load_networks

    nets, values = _tiny_authors_folder(str(tmp_path / "authors"), adapter)
    record = convert_folder("endoufm_authors", str(tmp_path / "authors"), str(tmp_path / "ours"), 64, 96)
    assert record["networks"] == ["depth", "pose", "adjust"]
    assert record["architecture"]["depth_adapter"] == adapter and record["architecture"]["adapter_rank"] == 2
    assert record["architecture"]["res_dsc_blocks"] == [1, 3]
    assert any("evaluate_pose.py" in u for u in record["usable_for"])
    assert any("decomposition start from the options" in u for u in record["usable_for"])
    opts, loaded = load_networks(str(tmp_path / "ours"), ("depth", "pose", "adjust"))
    x, y = torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        for s in range(4):
            assert torch.equal(loaded["depth"](x)[("disp", s)], nets["depth"](x)[("disp", s)])
        assert all(torch.equal(a, b) for a, b in zip(loaded["pose"](x, y), nets["pose"](x, y)))
        assert torch.equal(loaded["adjust"](x), nets["adjust"](x))
    again = layouts.export_layout(loaded["depth"], layouts.AUTHORS_DEPTH)
    original = torch.load(str(tmp_path / "authors" / "depth_model.pth"))
    assert again.keys() == original.keys() and all(torch.equal(again[k], original[k]) for k in original)


def test_monodepth2_round_trip_gives_identical_outputs(tmp_path):
    from endoufm.checkpoints import load_networks

    net = _randomise(_build({"depth_net": "resnet18"}, ("depth",))["depth"].eval())
    state = layouts.export_layout(net, layouts.MONODEPTH2_DEPTH)
    folder = tmp_path / "af"
    folder.mkdir()
    encoder = {k: v for k, v in state.items() if k.startswith("encoder.")}
    torch.save({**encoder, "height": 64, "width": 96, "use_stereo": False}, str(folder / "encoder.pth"))
    torch.save({k: v for k, v in state.items() if k.startswith("decoder.")}, str(folder / "depth.pth"))
    record = convert_folder("monodepth2", str(folder), str(tmp_path / "ours"))
    assert (record["height"], record["width"], record["networks"]) == (64, 96, ["depth"])
    assert record["architecture"]["resnet_input_norm"] == "monodepth2"
    assert record["architecture"]["pose_output_scale"] == 0.001  # IID-/AF-SfMLearner's factor by default
    assert any("evaluate_pose.py" in u for u in record["not_usable_for"])
    opts, loaded = load_networks(str(tmp_path / "ours"), ("depth",))
    assert opts.depth_net == "resnet18" and (opts.height, opts.width) == (64, 96)
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        assert all(torch.equal(loaded["depth"](x)[k], v) for k, v in net(x).items())


def test_pose_output_scale_of_the_conversion_scales_the_loaded_pose(tmp_path):
    # monodepth2's own pose files were trained with ×0.01: --pose_output_scale 0.01 keeps their translations
    from endoufm.checkpoints import load_networks

    nets, _ = _tiny_authors_folder(str(tmp_path / "authors"))
    record = convert_folder("endoufm_authors", str(tmp_path / "authors"), str(tmp_path / "ours"), 64, 96,
                            pose_output_scale=0.01)
    assert record["architecture"]["pose_output_scale"] == 0.01
    opts, loaded = load_networks(str(tmp_path / "ours"), ("pose",))
    assert opts.pose_output_scale == 0.01
    x, y = torch.rand(1, 3, 64, 96), torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        ours, theirs = loaded["pose"](x, y), nets["pose"](x, y)  # nets: built with the default ×0.001
    for a, b in zip(ours, theirs):
        torch.testing.assert_close(a, 10 * b)
    with pytest.raises(OptionsError, match="--pose_output_scale"):
        convert_folder("endoufm_authors", str(tmp_path / "authors"), str(tmp_path / "bad"), 64, 96,
                       pose_output_scale=0)


def test_a_missing_or_extra_key_is_refused_naming_it(tmp_path):
    _tiny_authors_folder(str(tmp_path / "a"))
    path = str(tmp_path / "a" / "depth_model.pth")
    state = torch.load(path)
    for edit, pattern in ((lambda s: s.pop("depth_head.conv_depth_2.head.4.bias"), r"missing keys \(1\): disp_heads\.1\.conv3\.bias"),
                          (lambda s: s.__setitem__("encoder.blocks.0.mlp.fc1.lora_X", torch.zeros(1)),
                           r"unexpected keys \(1\): encoder\.blocks\.0\.mlp\.fc1\.lora_X")):
        broken = copy.copy(state)
        edit(broken)
        torch.save(broken, path)
        with pytest.raises(CheckpointKeyError, match=pattern) as info:
            convert_folder("endoufm_authors", str(tmp_path / "a"), str(tmp_path / "out"), 64, 96)
        assert "\n" not in str(info.value)  # one error line
    assert not os.path.exists(tmp_path / "out")


def _script():
    import importlib.util

    spec = importlib.util.spec_from_file_location("convert_checkpoint", os.path.join(ROOT, "scripts",
                                                                                     "convert_checkpoint.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_converter_script_and_evaluation_load_the_converted_folder(tmp_path, capsys):
    convert_checkpoint = _script()

    _tiny_authors_folder(str(tmp_path / "authors"))
    convert_checkpoint.main(["--from", "endoufm_authors", "--input", str(tmp_path / "authors"), "--out",
                             str(tmp_path / "ours"), "--height", "64", "--width", "96"])
    assert "usable for: evaluate_depth.py" in capsys.readouterr().out
    with pytest.raises(Exception, match="exists; pass --overwrite"):
        convert_checkpoint.main(["--from", "endoufm_authors", "--input", str(tmp_path / "authors"), "--out",
                                 str(tmp_path / "ours")])
    from endoufm.checkpoints import folder_networks

    assert folder_networks(str(tmp_path / "ours")) == (["depth", "pose", "adjust"], True)


def test_compare_encoder_reports_loaded_and_random_groups():
    from endoufm.checkpoints.compare import compare_with_official

    official = {"pretrained.blocks.0.mlp.fc1.weight": torch.randn(8, 4), "pretrained.cls_token": torch.randn(1, 1, 4),
                "depth_head.projects.0.weight": torch.randn(2, 4, 1, 1),
                "depth_head.scratch.output_conv1.weight": torch.randn(1)}
    loaded = {"encoder.blocks.0.mlp.fc1.weight": official["pretrained.blocks.0.mlp.fc1.weight"].clone(),
              "encoder.blocks.0.mlp.fc1.lora_A": torch.randn(2, 4), "encoder.cls_token": official["pretrained.cls_token"],
              "depth_head.projects.0.weight": torch.randn(2, 4, 1, 1), "depth_head.conv_depth_1.head.0.weight": torch.randn(1)}
    report = compare_with_official(loaded, official)
    assert report["vit_loaded"].startswith("yes") and report["dpt_loaded"].startswith("no")
    assert report["only_in_authors_file"] == [] and report["only_in_official_file"] == []


def test_training_fine_tunes_from_a_converted_folder_holding_some_networks(tmp_path, tiny_opts):
    from endoufm.training.trainer import Trainer

    nets, values = _tiny_authors_folder(str(tmp_path / "authors"))
    convert_folder("endoufm_authors", str(tmp_path / "authors"), str(tmp_path / "ours"), 64, 96)
    opts = copy.copy(tiny_opts)
    for k, v in values.items():
        setattr(opts, k, v)
    opts.adapter_targets, opts.log_dir, opts.model_name, opts.device = "mlp", str(tmp_path / "runs"), "ft", "cpu"
    opts.load_weights_folder = str(tmp_path / "ours")
    trainer = Trainer(opts, datasets={"train": list(range(8)), "val": list(range(2))})
    assert trainer.loaded_networks == ["depth", "pose", "adjust"]
    for name in ("depth", "pose", "adjust"):
        ours = trainer.nets[name].state_dict()
        assert all(torch.equal(ours[k], v) for k, v in nets[name].state_dict().items()), name
    # a training folder (not converted) must hold every network
    os.remove(tmp_path / "ours" / "conversion.json")
    with pytest.raises(Exception, match="has no decomposition.pth"):
        Trainer(opts, datasets={"train": list(range(8)), "val": list(range(2))})


def test_evaluate_depth_and_predict_run_on_a_converted_folder(tmp_path):
    import numpy as np
    from test_eval_depth import _tiny_scared

    import evaluate_depth

    _tiny_authors_folder(str(tmp_path / "authors"))
    convert_folder("endoufm_authors", str(tmp_path / "authors"), str(tmp_path / "ours"), 64, 80)
    data = _tiny_scared(str(tmp_path / "data"), range(1, 4))
    split = tmp_path / "split"
    split.mkdir()
    (split / "test_files.txt").write_text("".join(f"dataset1/keyframe1\t{f}\tl\n" for f in range(1, 4)))
    np.savez(split / "gt_depths.npz", data=np.random.default_rng(0).uniform(10, 100, (3, 64, 80)).astype(np.float32))
    summary = evaluate_depth.main(["--load_weights_folder", str(tmp_path / "ours"), "--data_path", data,
                                   "--eval_split", str(split / "test_files.txt"), "--num_threads", "1",
                                   "--num_workers", "0"])
    assert summary["num_images"] == 3 and summary["ci95"]["abs_rel"][0] <= summary["abs_rel"]
    import importlib.util

    spec = importlib.util.spec_from_file_location("predict", os.path.join(ROOT, "scripts", "predict.py"))
    predict = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(predict)
    frame = os.path.join(data, "dataset1", "keyframe1", "image_02", "data", "0000000001.png")
    predict.main(["--load_weights_folder", str(tmp_path / "ours"), "--input", frame, "--output_dir",
                  str(tmp_path / "pred")])
    assert os.listdir(tmp_path / "pred")


def test_compare_encoder_pairs_every_official_tensor_with_the_authors_layout():
    from endoufm.checkpoints.compare import compare_with_official

    authors = _tensors(_keys("endoufm_authors_depth_model.json")["rvlora"])
    official = _tensors(_keys("depth_anything_v1_vitb14.json"))
    report = compare_with_official(authors, official)
    assert report["only_in_authors_file"] == [] and report["only_in_official_file"] == []
    compared = sum(r["tensors"] for r in report["groups"])
    assert compared == len([k for k in official if ".output_conv" not in k])  # all but the replaced head


def test_pose_files_of_older_pytorch_without_batchnorm_counters_load():
    files = _keys("monodepth2_layout.json")
    state = {**_tensors(files["pose_encoder.pth"], "pose_encoder."), **_tensors(files["pose.pth"], "pose.")}
    state = {k: v for k, v in state.items() if not k.endswith("num_batches_tracked")}
    net = _build({}, ("pose",))["pose"]
    layouts.load_layout(net, state, layouts.MONODEPTH2_POSE, "pose files")
    state.pop("pose_encoder.encoder.layer1.0.bn1.running_var")
    with pytest.raises(CheckpointKeyError, match="encoder.layer1.0.bn1.running_var"):
        layouts.load_layout(net, state, layouts.MONODEPTH2_POSE, "pose files")
