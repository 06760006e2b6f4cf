"""Res-DSC + CBAM: parameter count, identity at init, MSRA init, and the math against a functional reference."""

import math

import pytest
import torch
import torch.nn.functional as F

from endoufm.networks.res_dsc import ResDSC


def _ln_cf(x, w, b, eps=1e-6):
    """ConvNeXt's channels-first LayerNorm written out."""
    mu = x.mean(1, keepdim=True)
    var = (x - mu).pow(2).mean(1, keepdim=True)
    return w[:, None, None] * (x - mu) / torch.sqrt(var + eps) + b[:, None, None]


def _reference(m: ResDSC, t):
    """REFERENCE §2 / issue #12, written with functional ops from the module's tensors:
    y = DSC(t); CA(z) = sigmoid(mlp(avgpool z) + mlp(maxpool z)); SA(z) = sigmoid(conv7x7([max_c z, mean_c z]));
    Res-DSC(t) = t + y + y·CA(y)·SA(y·CA(y))   (CBAM's own residual y, then the block's t)."""
    g = F.gelu
    y = g(_ln_cf(F.conv2d(t, m.conv_reduce.weight), m.norm1.weight, m.norm1.bias))
    y = g(_ln_cf(F.conv2d(y, m.conv_dw.weight, padding=1, groups=m.bottleneck), m.norm2.weight, m.norm2.bias))
    y = g(_ln_cf(F.conv2d(y, m.conv_pw.weight), m.norm3.weight, m.norm3.bias))
    y = _ln_cf(F.conv2d(y, m.conv_expand.weight), m.norm4.weight, m.norm4.bias)
    mlp = m.cbam.channel.mlp
    sp = m.cbam.spatial.conv

    def shared(z):
        return F.conv2d(F.relu(F.conv2d(z, mlp[0].weight)), mlp[2].weight)

    def CA(z):
        return torch.sigmoid(shared(z.mean((2, 3), keepdim=True)) + shared(z.amax((2, 3), keepdim=True)))

    def SA(z):
        return torch.sigmoid(F.conv2d(torch.cat([z.amax(1, keepdim=True), z.mean(1, keepdim=True)], 1),
                                      sp.weight, sp.bias, padding=3))

    return t + y + y * CA(y) * SA(y * CA(y))


def test_parameter_count_vitb():
    m = ResDSC(768, 96)
    cbam = sum(p.numel() for p in m.cbam.parameters())
    total = sum(p.numel() for p in m.parameters())
    assert total - cbam == 159_648
    assert cbam == 73_827
    assert all(c.bias is None for c in (m.conv_reduce, m.conv_dw, m.conv_pw, m.conv_expand))


def test_identity_at_init():
    m = ResDSC(64, 8)
    x = torch.randn(2, 64, 5, 7)
    assert torch.equal(m(x), x)
    assert torch.count_nonzero(m.norm4.weight) == 0 and torch.count_nonzero(m.norm4.bias) == 0


def test_msra_init_on_the_dsc_convs_and_pytorch_default_on_cbam():
    m = ResDSC(768, 96)
    # kaiming-normal, fan_out: std = sqrt(2 / (out_channels · k · k))
    assert m.conv_reduce.weight.std().item() == pytest.approx(math.sqrt(2 / 96), rel=0.03)
    assert m.conv_expand.weight.std().item() == pytest.approx(math.sqrt(2 / 768), rel=0.03)
    assert m.conv_dw.weight.std().item() == pytest.approx(math.sqrt(2 / (96 * 9)), rel=0.15)
    assert m.norm1.eps == 1e-6 and m.norm4.eps == 1e-6
    # CBAM keeps PyTorch's Conv2d default: weight and bias U(-1/sqrt(fan_in), 1/sqrt(fan_in)), std bound/sqrt(3)
    mlp, spatial = m.cbam.channel.mlp, m.cbam.spatial.conv
    for conv, fan_in in ((mlp[0], 768), (mlp[2], 48), (spatial, 2 * 7 * 7)):
        bound = 1 / math.sqrt(fan_in)
        assert conv.weight.abs().max().item() <= bound
        assert conv.weight.std().item() == pytest.approx(bound / math.sqrt(3), rel=0.2)
    assert 0 < spatial.bias.abs().item() <= 1 / math.sqrt(98)  # not zeroed
    m.reset_parameters()  # resets the DSC branch, leaves CBAM at its default draw
    assert mlp[0].weight.abs().max().item() <= 1 / math.sqrt(768)


def test_matches_the_formula_with_trained_weights_both_paths_float64():
    m = ResDSC(32, 4, cbam_reduction=8).double()
    with torch.no_grad():
        for p in m.parameters():  # norm4 included: the branch is live
            p.normal_(0, 0.5)
    x = torch.randn(2, 32, 6, 9, dtype=torch.float64)
    expected = _reference(m, x)
    y = m(x)
    assert (y - x).abs().max() > 1e-2
    torch.testing.assert_close(y, expected, atol=1e-12, rtol=1e-12)
    y_last = m.forward_channels_last(x.permute(0, 2, 3, 1).contiguous()).permute(0, 3, 1, 2)
    torch.testing.assert_close(y_last, expected, atol=1e-12, rtol=1e-12)


def test_gradients_reach_every_tensor_and_shape_error():
    m = ResDSC(32, 4, cbam_reduction=8)
    with torch.no_grad():
        m.norm4.weight.fill_(1.0)
    m(torch.randn(1, 32, 4, 4)).square().sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in m.parameters())
    with pytest.raises(ValueError, match="ResDSC\\(32\\)"):
        m(torch.randn(1, 16, 4, 4))


def test_channels_last_path_equals_the_reference_in_values_and_gradients():
    m = ResDSC(32, 4, cbam_reduction=8).double()
    with torch.no_grad():
        for p in m.parameters():
            p.normal_(0, 0.5)
    x = torch.randn(2, 32, 6, 9, dtype=torch.float64, requires_grad=True)
    y_ref = _reference(m, x)
    grads_ref = torch.autograd.grad(y_ref.square().sum(), [x, *m.parameters()])
    x_last = x.detach().permute(0, 2, 3, 1).requires_grad_(True)  # B×h×w×C, as ViT tokens are
    y = m.forward_channels_last(x_last)
    assert y.shape == (2, 6, 9, 32)
    torch.testing.assert_close(y.permute(0, 3, 1, 2), y_ref, atol=1e-10, rtol=1e-10)
    grads = torch.autograd.grad(y.square().sum(), [x_last, *m.parameters()])
    torch.testing.assert_close(grads[0].permute(0, 3, 1, 2), grads_ref[0], atol=1e-9, rtol=1e-9)
    for (name, _), g, g_ref in zip(m.named_parameters(), grads[1:], grads_ref[1:]):
        torch.testing.assert_close(g, g_ref, atol=1e-9, rtol=1e-9, msg=name)
    with pytest.raises(ValueError, match=r"forward_channels_last expects B×h×w×32"):
        m.forward_channels_last(torch.randn(1, 32, 4, 4, dtype=torch.float64))
