"""LoRA / VeRA / DV-LoRA / RVLoRA: identity at init, the formulas, merging, trainable tensors, phases."""

import math

import pytest
import torch
from torch import nn

from endoufm.networks.adapters import (
    ADAPTER_KINDS,
    DVLoRALinear,
    LoRALinear,
    RVLoRALinear,
    VeRALinear,
    attach_adapters,
    find_adapters,
    init_vector_,
    merge_adapters,
)

KINDS = [k for k in ADAPTER_KINDS if k != "none"]
IN, OUT, R = 24, 40, 4


def _make(kind, base=None, rank=R, alpha=4.0, init="kaiming_uniform", warmup=5):
    base = base if base is not None else nn.Linear(IN, OUT)
    if kind == "lora":
        return LoRALinear(base, rank, alpha)
    if kind == "rvlora":
        return RVLoRALinear(base, rank, alpha, init)
    if kind == "dvlora":
        return DVLoRALinear(base, rank, alpha, init, warmup)
    return VeRALinear(base, rank, alpha)


def _factors(ad):
    """(A, B, u, v) by each kind's own tensor names, u/v None for LoRA."""
    if isinstance(ad, LoRALinear):
        return ad.lora_A, ad.lora_B, None, None
    if isinstance(ad, VeRALinear):
        return ad.vera_A, ad.vera_B, ad.vec_d, ad.vec_b
    return ad.lora_A, ad.lora_B, ad.vec_u, ad.vec_v


def _randomise(ad):
    with torch.no_grad():
        for t in _factors(ad):
            if t is not None:
                t.normal_()


def _paper_formula(ad, x):
    """h = W0 x + b0 + s · Λ_v B Λ_u A x with explicit diagonal matrices (EndoUFM eq. 2)."""
    A, B, u, v = _factors(ad)
    lam_u = torch.diag(u) if u is not None else torch.eye(A.shape[0])
    lam_v = torch.diag(v) if v is not None else torch.eye(B.shape[0])
    delta = ad.scaling * lam_v @ B @ lam_u @ A
    return x @ (ad.base.weight + delta).T + ad.base.bias


@pytest.mark.parametrize("kind", KINDS)
def test_identity_at_init(kind):
    ad = _make(kind)
    x = torch.randn(3, 7, IN)
    assert torch.equal(ad(x), ad.base(x))


@pytest.mark.parametrize("kind", KINDS)
def test_formula_and_merge_with_nonzero_B(kind):
    ad = _make(kind)
    _randomise(ad)
    x = torch.randn(5, 11, IN)
    y = ad(x)
    assert (y - ad.base(x)).abs().max() > 1e-2  # the low-rank term is really there
    torch.testing.assert_close(y, _paper_formula(ad, x), atol=1e-5, rtol=1e-5)
    merged = ad.merged()
    assert type(merged) is nn.Linear
    torch.testing.assert_close(merged(x), y, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("kind,expected", [
    ("lora", R * (IN + OUT)),
    ("rvlora", R * (IN + OUT)),
    ("dvlora", R * (IN + OUT) + R + OUT),
    ("vera", R + OUT),
])
def test_trainable_parameter_count_by_formula(kind, expected):
    ad = _make(kind)
    ps = ad.trainable_parameters()
    assert sum(p.numel() for p in ps) == expected
    base_ids = {id(p) for p in ad.base.parameters()}
    assert not any(id(p) in base_ids for p in ps)


def test_scaling_is_alpha_over_rank():
    ad = LoRALinear(nn.Linear(IN, OUT), rank=4, alpha=1.0)  # ref's LoRA baseline: s = 0.25
    assert ad.scaling == pytest.approx(0.25)
    _randomise(ad)
    torch.testing.assert_close(ad.delta_weight(), 0.25 * ad.lora_B @ ad.lora_A)


def test_initialisations():
    ad = RVLoRALinear(nn.Linear(256, 4096), rank=4, alpha=4.0, init="kaiming_uniform")
    assert torch.count_nonzero(ad.lora_B) == 0
    assert ad.lora_A.abs().max() <= 1.0 / math.sqrt(256) + 1e-7  # kaiming_uniform(a=√5) bound 1/√in
    v = ad.vec_v
    assert v.abs().max() <= 1.0 and v.min() < -0.9 and v.max() > 0.9  # U(-1, 1)
    # u, v are drawn per layer, not shared
    other = RVLoRALinear(nn.Linear(256, 4096), rank=4, alpha=4.0)
    assert not torch.equal(other.vec_v, ad.vec_v)
    n = init_vector_(torch.empty(20000), "kaiming_normal")
    assert n.std().item() == pytest.approx(math.sqrt(1 / 3), rel=0.05) and n.min() < 0
    u = init_vector_(torch.empty(20000), "uniform")
    assert u.min() >= 0 and u.max() <= 1 and u.mean().item() == pytest.approx(0.5, abs=0.02)
    with pytest.raises(ValueError, match="adapter_init"):
        init_vector_(torch.empty(3), "xavier")
    vera = VeRALinear(nn.Linear(IN, OUT), rank=4, alpha=4.0)
    assert torch.allclose(vera.vec_d, torch.full((4,), 0.1)) and torch.count_nonzero(vera.vec_b) == 0
    assert not vera.vera_A.requires_grad and not vera.vera_B.requires_grad


def _freeze(module):
    module.requires_grad_(False)
    for ad in find_adapters(module).values():
        for p in ad.trainable_parameters():
            p.requires_grad_(True)
        ad.set_step(0)


@pytest.mark.parametrize("kind", ["lora", "rvlora", "vera"])
def test_gradients_reach_exactly_the_trainable_tensors(kind):
    ad = _make(kind)
    _freeze(ad)
    ad(torch.randn(4, IN)).square().sum().backward()
    with_grad = {id(p) for p in ad.parameters() if p.grad is not None}
    assert with_grad == {id(p) for p in ad.trainable_parameters()}


def test_dvlora_phase_switch_changes_which_tensors_train():
    ad = _make("dvlora", warmup=10)
    _freeze(ad)
    assert len(ad.trainable_parameters()) == 4

    def grads():
        for p in ad.parameters():
            p.grad = None
        ad(torch.randn(4, IN)).square().sum().backward()
        return {n for n, p in ad.named_parameters() if p.grad is not None}

    ad.set_step(9)
    assert ad.phase == "matrices" and grads() == {"lora_A", "lora_B"}
    ad.set_step(10)
    assert ad.lora_A.grad is None  # the stale warm-up gradient is dropped at the switch
    assert ad.phase == "vectors" and grads() == {"vec_u", "vec_v"}
    # the vectors really change the output when trained (u, v not dead): B must be non-zero for that
    with torch.no_grad():
        ad.lora_B.normal_()
    ad.vec_v.grad = None
    ad(torch.randn(4, IN)).square().sum().backward()
    assert ad.vec_v.grad.abs().sum() > 0 and ad.vec_u.grad.abs().sum() > 0


class _TwoBlocks(nn.Module):
    def __init__(self):
        super().__init__()
        self.blocks = nn.ModuleList(nn.ModuleDict({"fc1": nn.Linear(8, 16), "fc2": nn.Linear(16, 8)})
                                    for _ in range(2))
        self.other = nn.Conv2d(1, 1, 1)

    def forward(self, x):
        for b in self.blocks:
            x = b["fc2"](torch.relu(b["fc1"](x)))
        return x


def test_vera_shares_frozen_matrices_per_shape():
    m = _TwoBlocks()
    ads = attach_adapters(m, ["blocks.0.fc1", "blocks.1.fc1", "blocks.0.fc2", "blocks.1.fc2"], "vera", 4, 4.0)
    assert ads["blocks.0.fc1"].vera_A is ads["blocks.1.fc1"].vera_A
    assert ads["blocks.0.fc2"].vera_B is ads["blocks.1.fc2"].vera_B
    assert ads["blocks.0.fc1"].vera_A is not ads["blocks.0.fc2"].vera_A
    # counted once: base layers + (A 4×8 + B 16×4) + (A 4×16 + B 8×4) + per-layer d, b
    base = 2 * (8 * 16 + 16 + 16 * 8 + 8) + 2
    shared = 4 * 8 + 16 * 4 + 4 * 16 + 8 * 4
    vectors = 2 * ((4 + 16) + (4 + 8))
    assert sum(p.numel() for p in m.parameters()) == base + shared + vectors
    # a second call draws new matrices
    m2 = _TwoBlocks()
    ads2 = attach_adapters(m2, ["blocks.0.fc1"], "vera", 4, 4.0)
    assert not torch.equal(ads2["blocks.0.fc1"].vera_A, ads["blocks.0.fc1"].vera_A)


@pytest.mark.parametrize("kind", KINDS)
def test_attach_and_merge_whole_module(kind):
    m = _TwoBlocks()
    names = ["blocks.0.fc1", "blocks.0.fc2", "blocks.1.fc1", "blocks.1.fc2"]
    x = torch.randn(3, 8)
    ref = m(x)
    ads = attach_adapters(m, names, kind, 2, 3.0, init="kaiming_normal")
    assert set(ads) == set(names) and all(a.kind == kind for a in ads.values())
    assert isinstance(m.blocks[0]["fc1"], type(ads["blocks.0.fc1"]))
    torch.testing.assert_close(m(x), ref)  # identity at init
    for ad in ads.values():
        _randomise(ad)
    y = m(x)
    assert (y - ref).abs().max() > 1e-3
    merge_adapters(m)
    assert not find_adapters(m)
    assert all(type(m.blocks[i][n]) is nn.Linear for i in range(2) for n in ("fc1", "fc2"))
    torch.testing.assert_close(m(x), y, atol=1e-5, rtol=1e-5)


def test_attach_errors_name_the_layer():
    m = _TwoBlocks()
    assert attach_adapters(m, ["blocks.0.fc1"], "none", 4, 4.0) == {}
    with pytest.raises(ValueError, match="blocks.7.fc1"):
        attach_adapters(m, ["blocks.7.fc1"], "lora", 4, 4.0)
    with pytest.raises(ValueError, match="'other' is a Conv2d"):
        attach_adapters(m, ["other"], "lora", 4, 4.0)
    with pytest.raises(ValueError, match="kind"):
        attach_adapters(m, ["blocks.0.fc1"], "dora", 4, 4.0)
    with pytest.raises(ValueError, match="rank"):
        attach_adapters(m, ["blocks.0.fc1"], "lora", 0, 4.0)
    attach_adapters(m, ["blocks.0.fc1"], "lora", 4, 4.0)
    with pytest.raises(ValueError, match="already holds a lora adapter"):
        attach_adapters(m, ["blocks.0.fc1"], "rvlora", 4, 4.0)
