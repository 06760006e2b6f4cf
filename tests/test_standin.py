"""The shipped stand-in foundation models (pretrained/, docs/standin.md): their files load strictly through the
official loaders and match their checksums; configs/tiny_standin.yaml names them from any working directory
with the paper's trainable set; the pretraining script writes files the loaders accept; its loss and its
source domain are what they say."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from data_fixtures import sha256_file

from endoufm.networks.build import build_networks
from endoufm.networks.depth_anything import load_depth_anything_relative
from endoufm.networks.pretrained.common import CheckpointKeyError, load_checkpoint_file
from endoufm.networks.pretrained.sam import load_sam_encoder
from endoufm.networks.sam_encoder import SAMImageEncoder
from endoufm.options import parse_options
from endoufm.options.parser import resolve_config_path

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PRETRAINED = os.path.join(ROOT, "pretrained")
CONFIG = os.path.join(ROOT, "configs", "tiny_standin.yaml")
DA_FILE = os.path.join(PRETRAINED, "standin_depth_anything_vit_standin.pth")
SAM_FILE = os.path.join(PRETRAINED, "standin_medsam_vit_standin.pth")



def test_shipped_files_match_the_manifest_checksums():
    with open(os.path.join(PRETRAINED, "standin.json")) as f:
        manifest = json.load(f)
    for key, path in (("depth_anything", DA_FILE), ("medsam", SAM_FILE)):
        info = manifest["files"][key]
        assert info["file"] == os.path.basename(path)
        assert sha256_file(path) == info["sha256"], f"{path} differs from the one standin.json records"
        assert os.path.getsize(path) == info["bytes"]


def test_depth_anything_standin_loads_strictly_in_the_official_layout():
    state = load_checkpoint_file(DA_FILE)
    assert all(k.startswith(("pretrained.", "depth_head.")) for k in state)  # the official prefixes only
    assert any(k.startswith("depth_head.scratch.output_conv2.") for k in state)  # the relative head is there
    net = load_depth_anything_relative(DA_FILE, "standin", "v1")  # every key, output convolutions included
    out = net(torch.rand(1, 3, 112, 140))
    assert out.shape == (1, 1, 112, 140) and torch.isfinite(out).all() and (out >= 0).all()
    # a file one key short is refused, naming the key
    missing = dict(state)
    missing.pop("pretrained.blocks.0.attn.qkv.weight")
    bad = os.path.join(os.path.dirname(DA_FILE), "..", "tests", "_missing_tmp.pth")
    try:
        torch.save(missing, bad)
        with pytest.raises(CheckpointKeyError, match="pretrained.blocks.0.attn.qkv.weight"):
            load_depth_anything_relative(bad, "standin", "v1")
    finally:
        if os.path.exists(bad):
            os.remove(bad)


def test_medsam_standin_loads_strictly_with_sam_key_names():
    state = load_checkpoint_file(SAM_FILE)
    assert state and all(k.startswith("image_encoder.") for k in state)
    encoder = SAMImageEncoder("standin")
    load_sam_encoder(encoder, SAM_FILE)
    for key, value in encoder.state_dict().items():
        assert torch.equal(value, state["image_encoder." + key]), key


def _trainable(net):
    ids = {id(p) for p in net.parameters() if p.requires_grad}
    return {name for name, p in net.named_parameters() if id(p) in ids}


def test_tiny_standin_config_names_the_files_from_any_directory_with_the_papers_trainable_set(tmp_path,
                                                                                              monkeypatch):
    monkeypatch.chdir(tmp_path)  # not the repository root
    opts = parse_options(["--config", CONFIG])
    assert os.path.samefile(opts.depth_anything_ckpt, DA_FILE)
    assert os.path.samefile(opts.medsam_ckpt, SAM_FILE)
    nets = build_networks(opts, ("depth", "decomposition"))

    def adapter_own(name):
        return ".lora_" in name or ".vec_" in name

    depth = _trainable(nets["depth"])
    # RVLoRA (A, B; its random vectors u, v stay frozen) + Res-DSC + the four disparity heads; no ViT or DPT tensor
    assert all(n.startswith(("res_dsc.", "disp_heads.")) or (n.startswith("encoder.") and adapter_own(n))
               for n in depth), sorted(depth)
    assert {n.split(".")[0] for n in depth} == {"encoder", "res_dsc", "disp_heads"}
    assert {n.rsplit(".", 1)[1] for n in depth if n.startswith("encoder.")} == {"lora_A", "lora_B"}
    assert any(n.endswith(".vec_u") for n, _ in nets["depth"].named_parameters())
    decomposition = _trainable(nets["decomposition"])
    # its adapters (on the last 2 blocks) and the two heads; the reassemble/fusion stays random and frozen
    assert all((n.startswith("encoder.") and adapter_own(n)) or n.startswith(("reflectance_head.", "shading_head."))
               for n in decomposition), sorted(decomposition)
    assert {int(n.split(".")[2]) for n in decomposition if n.startswith("encoder.")} == {4, 5}
    # the frozen encoders hold the shipped weights
    state = load_checkpoint_file(DA_FILE)
    assert torch.equal(nets["depth"].encoder.patch_embed.proj.weight, state["pretrained.patch_embed.proj.weight"])


def test_relative_config_paths_resolve_upwards_and_absolute_ones_stay(tmp_path):
    (tmp_path / "weights").mkdir()
    (tmp_path / "weights" / "w.pth").write_bytes(b"x")
    (tmp_path / "configs" / "sub").mkdir(parents=True)
    config = str(tmp_path / "configs" / "sub" / "c.yaml")
    assert resolve_config_path(config, "weights/w.pth") == str(tmp_path / "weights" / "w.pth")
    assert resolve_config_path(config, "/abs/w.pth") == "/abs/w.pth"
    assert resolve_config_path(config, "nowhere/w.pth") == "nowhere/w.pth"  # the loader names it later


def test_affine_invariant_loss_is_zero_for_any_scale_and_shift_of_the_true_disparity():
    from endoufm.training.standin import affine_invariant_loss

    rng = np.random.default_rng(0)
    depth = torch.from_numpy(rng.uniform(20.0, 150.0, (2, 12, 16)).astype(np.float32))
    depth[0, 0, :4] = float("nan")  # invalid pixels are ignored
    pred = 3.7 / depth + 0.05
    assert float(affine_invariant_loss(torch.nan_to_num(pred), depth)) < 1e-5
    # otherwise: the mean |residual| of the least-squares fit to the median/MAD-normalised GT disparity
    noisy = torch.nan_to_num(pred) + torch.from_numpy(rng.normal(0, 0.01, (2, 12, 16)).astype(np.float32))
    expected = []
    for p, z in zip(noisy.numpy(), depth.numpy()):
        m = np.isfinite(z)
        g = 1.0 / z[m]
        g = (g - np.median(g)) / np.mean(np.abs(g - np.median(g)))
        A = np.stack([p[m], np.ones(m.sum())], 1)
        coef = np.linalg.lstsq(A.astype(np.float64), g.astype(np.float64), rcond=None)[0]
        expected.append(np.mean(np.abs(A @ coef - g)))
    assert float(affine_invariant_loss(noisy, depth)) == pytest.approx(float(np.mean(expected)), rel=2e-3)


def test_median_mad_loss_is_depth_anythings_normalised_difference_and_keeps_the_sign():
    from endoufm.training.standin import median_mad_loss

    rng = np.random.default_rng(2)
    depth = torch.from_numpy(rng.uniform(20.0, 150.0, (2, 12, 16)).astype(np.float32))
    depth[1, 2, :6] = float("nan")
    pred = torch.nan_to_num(3.7 / depth + 0.05)
    assert float(median_mad_loss(pred, depth)) < 1e-5  # any positive scale and shift of the disparity
    noisy = pred + torch.from_numpy(rng.normal(0, 0.01, (2, 12, 16)).astype(np.float32))
    expected = []
    for p, z in zip(noisy.numpy().astype(np.float64), depth.numpy().astype(np.float64)):
        m = np.isfinite(z)

        def normalised(d):  # Depth Anything (Yang et al. 2024) eq. 1: (d - median) / mean |d - median|
            # torch's median of an even count is the lower of the two middle values, numpy's their mean
            t = np.sort(d)[(d.size - 1) // 2]
            return (d - t) / np.mean(np.abs(d - t))

        expected.append(np.mean(np.abs(normalised(p[m]) - normalised(1.0 / z[m]))))
    assert float(median_mad_loss(noisy, depth)) == pytest.approx(float(np.mean(expected)), rel=2e-3)


def test_a_fixed_plane_fits_views_of_opposite_tilt_under_least_squares_but_not_under_median_mad():
    """The least-squares fit's scale may be negative, so one fixed plane fits a view tilted one way and the view
    tilted the other way alike (the stand-ins' degenerate solution, docs/standin.md); median/MAD keeps the sign."""
    from endoufm.training.standin import affine_invariant_loss, median_mad_loss

    x = torch.linspace(-1.0, 1.0, 16).expand(12, 16)
    views = torch.stack([50.0 / (1.0 + 0.3 * x), 50.0 / (1.0 - 0.3 * x)])  # disparity rising right / left
    plane = (2.0 + x).expand(2, 12, 16)  # the same map for both
    assert float(affine_invariant_loss(plane, views)) < 1e-4
    assert float(median_mad_loss(plane, views)) > 0.9  # one view fitted, the other at twice its mean deviation
    # --depth_loss picks which of the two the pretraining minimises
    from endoufm.training.standin import _depth_loss

    class FixedPlane(torch.nn.Module):
        def forward(self, images):
            return (2.0 + torch.linspace(-1.0, 1.0, images.shape[-1])).expand(len(images), 1, *images.shape[-2:])

    batch = (torch.rand(2, 3, 12, 16), views)
    assert float(_depth_loss(16, 0.0, "least_squares")(FixedPlane(), batch)) < 1e-3
    assert float(_depth_loss(16, 0.0, "median_mad")(FixedPlane(), batch)) > 0.9


def test_shift_free_loss_is_zero_only_for_a_scale_of_the_true_disparity():
    from endoufm.training.standin import shift_free_loss

    rng = np.random.default_rng(1)
    depth = torch.from_numpy(rng.uniform(20.0, 150.0, (2, 12, 16)).astype(np.float32))
    depth[1, 3, :5] = float("nan")
    assert float(shift_free_loss(torch.nan_to_num(2.5 / depth), depth)) < 1e-5
    shifted = torch.nan_to_num(2.5 / depth + 0.05)  # a shift is no longer free
    expected = []
    for p, z in zip(shifted.numpy().astype(np.float64), depth.numpy().astype(np.float64)):
        m = np.isfinite(z)
        g = 1.0 / z[m]
        g = g / np.mean(np.abs(g - np.median(g)))
        x = p[m]
        scale = np.sum(x * g) / np.sum(x * x)   # least squares, scale only
        expected.append(np.mean(np.abs(scale * x - g)))
    assert np.mean(expected) > 0.1
    assert float(shift_free_loss(shifted, depth)) == pytest.approx(float(np.mean(expected)), rel=2e-3)


def test_pretraining_schedule_is_linear_warmup_then_cosine_to_zero():
    from endoufm.training.standin import _schedule

    steps, base = 100, 5e-4
    param = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.Adam([param], lr=base)
    schedule = _schedule(optimizer, steps)
    seen = []
    for _ in range(steps):
        seen.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        schedule.step()
    warm = 5  # 5 % of the steps
    expected = [base * (k + 1) / warm if k < warm else
                base * 0.5 * (1 + np.cos(np.pi * (k - warm) / (steps - warm))) for k in range(steps)]
    assert np.allclose(seen, expected, rtol=1e-6, atol=1e-12)


def test_source_views_tilt_in_every_image_direction():
    """``roll_deg`` draws the camera's roll about the optical axis: the direction in which depth grows is then not
    always the image's top (the target scenes' tilt), as it is without roll."""
    from endoufm.datasets.source_domain import SourceDomain, render_source_views

    # strong tilts over nearly flat ground: the depth gradient is the tilt's
    def spread(roll):
        domain = SourceDomain(height=24, width=32, views_per_scene=4, tilt_deg=(45.0, 55.0), roll_deg=roll,
                              octaves=((220.0, 0.02),))
        return _gradient_direction_spread(render_source_views(domain, 16, seed=3).depth)

    assert spread((-180.0, 180.0)) < 0.5
    assert spread((0.0, 0.0)) > 0.95  # the shipped build: depth grows towards the image top


def _gradient_direction_spread(depths) -> float:
    """Mean resultant length of the directions of the depth maps' planar gradients (1: all one way)."""
    angles = []
    for z in depths:
        v, u = np.mgrid[0:24, 0:32]
        m = np.isfinite(z)
        A = np.stack([u[m], v[m], np.ones(m.sum())], 1).astype(np.float64)
        gx, gy, _ = np.linalg.lstsq(A, z[m].astype(np.float64), rcond=None)[0]
        angles.append(np.arctan2(gy, gx))
    return float(abs(np.mean(np.exp(1j * np.array(angles)))))


def test_a_point_light_beside_the_camera_darkens_with_distance_and_a_distant_light_does_not():
    """``point_light_fraction`` 1: every view lit by a lamp beside the camera with inverse-square falloff, so over
    nearly flat ground the shading falls with depth; a distant light (0, the shipped build) shades flat ground
    evenly whatever its depth."""
    from endoufm.datasets.source_domain import SourceDomain, render_source_views

    def views(fraction):
        domain = SourceDomain(height=24, width=32, views_per_scene=4, tilt_deg=(30.0, 50.0), roll_deg=(-180, 180),
                              octaves=((220.0, 0.01),), point_light_fraction=fraction)
        return render_source_views(domain, 8, seed=4)

    lamp, sun = views(1.0), views(0.0)
    for z, s in zip(lamp.depth, lamp.shading.astype(np.float64)):
        m = np.isfinite(z)
        assert np.corrcoef(z[m], s[m])[0, 1] < -0.6  # farther is darker
        assert (s[m] < 255).mean() > 0.9  # the falloff's reference distance keeps most pixels unclipped
    for z, s in zip(sun.depth, sun.shading.astype(np.float64)):
        assert s[np.isfinite(z)].std() < 3.0  # one shading level where a ray hit (±the 8-bit encoding)
    # image = reflectance × shading holds for the lamp's views too (the decomposition targets stay exact)
    product = lamp.reflectance / 255.0 * (lamp.shading[..., None] / 255.0)
    assert np.abs(product - lamp.images / 255.0).mean() < 0.01


def test_source_domain_is_deterministic_and_multiplicative():
    from endoufm.datasets.source_domain import SourceDomain, render_source_views

    domain = SourceDomain(height=24, width=32, views_per_scene=2)
    a = render_source_views(domain, 3, seed=5)
    b = render_source_views(domain, 3, seed=5)
    assert np.array_equal(a.images, b.images) and np.array_equal(a.depth, b.depth, equal_nan=True)
    assert not np.array_equal(a.images, render_source_views(domain, 3, seed=6).images)
    assert np.isfinite(a.depth).mean() > 0.9 and np.nanmin(a.depth) > 0
    product = a.reflectance.astype(np.float64) / 255.0 * (a.shading[..., None].astype(np.float64) / 255.0)
    assert np.abs(product - a.images / 255.0).mean() < 0.01  # image = reflectance × shading (+ noise)


def test_pretraining_script_writes_files_the_loaders_accept(tmp_path):
    out = str(tmp_path / "standin")
    cmd = [sys.executable, os.path.join(ROOT, "scripts", "pretrain_standin.py"), "--out", out, "--views", "8",
           "--val_views", "4", "--depth_steps", "2", "--sam_steps", "2", "--batch_size", "2",
           "--depth_encoder", "tiny", "--sam_encoder", "tiny", "--num_threads", "1"]
    subprocess.run(cmd, check=True, cwd=str(tmp_path), capture_output=True, text=True)
    with open(os.path.join(out, "standin.json")) as f:
        manifest = json.load(f)
    da = os.path.join(out, manifest["files"]["depth_anything"]["file"])
    sam = os.path.join(out, manifest["files"]["medsam"]["file"])
    assert sha256_file(da) == manifest["files"]["depth_anything"]["sha256"]
    load_depth_anything_relative(da, "tiny", "v1")
    load_sam_encoder(SAMImageEncoder("tiny"), sam)
    assert manifest["settings"]["domain"]["octaves"] and manifest["log"] and manifest["seconds"]["total"] > 0
    # a second run does not replace them unasked
    again = subprocess.run(cmd, cwd=str(tmp_path), capture_output=True, text=True)
    assert again.returncode != 0 and "--overwrite" in again.stderr and again.stderr.count("\n") == 1


@pytest.mark.parametrize("bad, expected", [
    (["--tilt_deg", "50", "10"], "option --tilt_deg: expected LOW <= HIGH"),
    (["--tilt_deg", "0", "85"], "option --tilt_deg: expected a range within [0, 80)"),
    (["--shift_free_weight", "-1"], "option --shift_free_weight: expected a weight >= 0"),
    (["--point_light_fraction", "1.5"], "option --point_light_fraction: expected a share in [0, 1]"),
])
def test_pretraining_script_refuses_bad_source_options_in_one_line(tmp_path, bad, expected):
    out = subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "pretrain_standin.py"),
                          "--out", str(tmp_path / "s"), *bad], capture_output=True, text=True)
    assert out.returncode != 0 and expected in out.stderr and out.stderr.count("\n") == 1, out.stderr
    assert not (tmp_path / "s").exists()


def test_pretraining_script_passes_the_source_ranges_to_the_manifest(tmp_path):
    out = str(tmp_path / "standin")
    subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "pretrain_standin.py"), "--out", out,
                    "--views", "4", "--val_views", "2", "--depth_steps", "1", "--sam_steps", "1", "--batch_size", "2",
                    "--depth_encoder", "tiny", "--sam_encoder", "tiny", "--num_threads", "1",
                    "--roll_deg", "-90", "90", "--tilt_deg", "10", "50", "--shift_free_weight", "0.5",
                    "--point_light_fraction", "0.25", "--depth_loss", "least_squares"],
                   check=True, capture_output=True, text=True)
    with open(os.path.join(out, "standin.json")) as f:
        settings = json.load(f)["settings"]
    assert settings["domain"]["roll_deg"] == [-90.0, 90.0] and settings["domain"]["tilt_deg"] == [10.0, 50.0]
    assert settings["shift_free_weight"] == 0.5 and settings["domain"]["point_light_fraction"] == 0.25
    assert settings["depth_loss"] == "least_squares"  # not the default (median_mad)


def test_the_scripts_defaults_rebuild_the_shipped_settings():
    """``python scripts/pretrain_standin.py --out pretrained --overwrite`` (docs/standin.md) is the shipped build:
    every setting standin.json records is the script's default, the source domain as the script builds it."""
    from endoufm.datasets.source_domain import SourceDomain
    from scripts import pretrain_standin

    with open(os.path.join(PRETRAINED, "standin.json")) as f:
        shipped = json.load(f)["settings"]
    args = vars(pretrain_standin.parse_args(["--out", "x"]))
    domain = SourceDomain(tilt_deg=tuple(args["tilt_deg"]), roll_deg=tuple(args["roll_deg"]),
                          point_light_fraction=args["point_light_fraction"])
    domain = json.loads(json.dumps(domain.as_dict()))  # tuples as lists, as in the JSON
    assert set(domain) == set(shipped["domain"])
    for key, value in shipped.items():
        if key == "domain":
            for k, v in value.items():
                assert domain[k] == v, k
        else:
            assert args[key] == value, key
    # built before --depth_head_bias existed, with PyTorch's draw: the default
    assert "depth_head_bias" not in shipped and args["depth_head_bias"] == "pytorch"
    # the shipped recipe (docs/standin.md): Depth Anything's loss, cameras rolled any way, a lamp in half the views
    assert shipped["depth_loss"] == "median_mad" and shipped["depth_steps"] == 2700
    assert shipped["domain"]["roll_deg"] == [-180.0, 180.0] and shipped["domain"]["point_light_fraction"] == 0.5


def test_a_depth_stand_in_whose_output_is_constant_is_refused():
    """A dead final ReLU (disparity 0 everywhere) is refused before any file is written; a map that varies passes."""
    from endoufm.datasets.source_domain import SourceDomain, render_source_views
    from endoufm.errors import EndoUFMError
    from endoufm.training.standin import check_depth_output_varies

    val = render_source_views(SourceDomain(height=24, width=32, views_per_scene=4), 4, seed=5)

    class Constant(torch.nn.Module):
        def forward(self, x):
            return torch.zeros(len(x), 1, *x.shape[-2:])

    class Varying(torch.nn.Module):
        def forward(self, x):
            return torch.relu(x[:, :1]) + 0.1

    with pytest.raises(EndoUFMError, match="disparity is constant on every held-out view"):
        check_depth_output_varies(Constant(), val, 24)
    check_depth_output_varies(Varying(), val, 24)


def test_the_same_stand_in_tensors_give_the_same_file_bytes(tmp_path):
    """The SHA-256 standin.json records can be reproduced: the archive inside the file does not carry the
    temporary file's name (which differs with the file name and the process)."""
    from endoufm.training.standin import save_state

    state = {"a": torch.arange(6.0).reshape(2, 3), "b": torch.ones(4)}
    (tmp_path / "two").mkdir()
    save_state(state, str(tmp_path / "one.pth"))
    save_state(state, str(tmp_path / "two" / "other.pth"))
    assert sha256_file(str(tmp_path / "one.pth")) == sha256_file(str(tmp_path / "two" / "other.pth"))
    loaded = torch.load(str(tmp_path / "one.pth"), map_location="cpu", weights_only=True)
    assert set(loaded) == {"a", "b"} and torch.equal(loaded["a"], state["a"])


def _tiny_settings(**overrides):
    from endoufm.datasets.source_domain import SourceDomain
    from endoufm.training.standin import StandinSettings

    values = dict(depth_encoder="tiny", sam_encoder="tiny", views=4, val_views=2, depth_steps=10, sam_steps=1,
                  batch_size=2, learning_rate=5e-4, baseline_size=32, shift_free_weight=0.0, depth_loss="median_mad",
                  seed=1, num_threads=1, domain=SourceDomain(height=24, width=32, views_per_scene=2),
                  depth_head_bias="pytorch")
    values.update(overrides)
    return StandinSettings(**values)


@pytest.mark.parametrize("bias", ["pytorch", "positive"])
def test_a_head_that_starts_dead_stops_at_the_second_record_unless_its_bias_starts_positive(monkeypatch, bias):
    """The final conv's bias drawn at -10 (a dead ReLU from step 0): with PyTorch's draw the run stops once two
    successive val records see a constant disparity, before its 10 steps; with --depth_head_bias positive the same
    draw starts alive, so all 10 steps run and the disparity varies."""
    from endoufm.datasets.source_domain import render_source_views
    from endoufm.errors import EndoUFMError
    from endoufm.networks.depth_anything import DepthAnythingRelative
    from endoufm.training import standin

    class DrawnDead(DepthAnythingRelative):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            with torch.no_grad():
                self.depth_head.scratch.output_conv2[2].bias.fill_(-10.0)

    monkeypatch.setattr(standin, "DepthAnythingRelative", DrawnDead)
    settings = _tiny_settings(depth_head_bias=bias)
    views = render_source_views(settings.domain, 4, seed=2)
    val = render_source_views(settings.domain, 2, seed=3)
    records = []
    if bias == "pytorch":
        with pytest.raises(EndoUFMError, match=r"constant on every held-out view since step 1 of 10 .* "
                                               r"--depth_head_bias positive"):
            standin.pretrain_depth_anything(views, val, settings, records.append)
        assert [r["step"] for r in records] == [1, 2]  # the second record stops it
    else:
        net = standin.pretrain_depth_anything(views, val, settings, records.append)
        assert [r["step"] for r in records] == list(range(1, 11))
        assert float(standin.final_depth_conv(net).bias) > 0
        assert not standin.depth_output_is_constant(net, val, settings.baseline_size)


def test_depth_head_bias_positive_is_the_same_draw_with_a_non_negative_bias():
    from endoufm.datasets.source_domain import render_source_views
    from endoufm.training import standin

    val = render_source_views(_tiny_settings().domain, 2, seed=3)
    nets = {b: standin.pretrain_depth_anything(val, val, _tiny_settings(depth_steps=0, depth_head_bias=b),
                                               lambda r: None)
            for b in ("pytorch", "positive")}
    a, b = nets["pytorch"].state_dict(), nets["positive"].state_dict()
    bias_key = "depth_head.scratch.output_conv2.2.bias"
    assert float(a[bias_key]) < 0  # seed 1 draws a negative bias: the option has something to change
    assert all(torch.equal(a[k], b[k]) for k in a if k != bias_key)
    assert torch.equal(b[bias_key], a[bias_key].abs())
