"""Loss terms against hand computations (plain numpy / Python loops) on small tensors."""

import numpy as np
import pytest
import torch
import torch.nn as nn

from endoufm import geometry as G
from endoufm import losses as L

C1, C2 = 0.01 ** 2, 0.03 ** 2


# ---------------------------------------------------------------- plain-numpy references

def np_ssim_loss(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """clamp((1 − SSIM)/2, 0, 1) with 3×3 windows on reflection-padded B×C×H×W arrays, by loops."""
    b, c, h, w = x.shape
    xp = np.pad(x, ((0, 0), (0, 0), (1, 1), (1, 1)), mode="reflect")
    yp = np.pad(y, ((0, 0), (0, 0), (1, 1), (1, 1)), mode="reflect")
    out = np.zeros_like(x, dtype=np.float64)
    for n in range(b):
        for k in range(c):
            for i in range(h):
                for j in range(w):
                    wx = xp[n, k, i:i + 3, j:j + 3].astype(np.float64)
                    wy = yp[n, k, i:i + 3, j:j + 3].astype(np.float64)
                    mx, my = wx.mean(), wy.mean()
                    vx, vy = ((wx - mx) ** 2).mean(), ((wy - my) ** 2).mean()
                    cxy = ((wx - mx) * (wy - my)).mean()
                    s = (2 * mx * my + C1) * (2 * cxy + C2) / ((mx ** 2 + my ** 2 + C1) * (vx + vy + C2))
                    out[n, k, i, j] = min(max((1 - s) / 2, 0.0), 1.0)
    return out


def np_pe(pred: np.ndarray, target: np.ndarray, alpha: float = 0.85) -> np.ndarray:
    return (alpha * np_ssim_loss(pred, target).mean(1, keepdims=True)
            + (1 - alpha) * np.abs(pred - target).mean(1, keepdims=True))


def loop_mes(disp: np.ndarray, image: np.ndarray, labels: np.ndarray, variant: str, min_pixels: int) -> float:
    """L_mes by a direct per-label, per-pixel loop (the paper's eq. (6) description); d̄ = disp / (mean of that
    image's disparity + 1e-7), as the authors' code."""
    disp = disp.astype(np.float64)
    image = image.astype(np.float64)
    d = np.empty_like(disp)
    for n in range(disp.shape[0]):
        d[n] = disp[n] / (disp[n].mean() + 1e-7)
    b, _, h, w = disp.shape
    num = int(labels.max()) + 1
    total = 0.0
    for i in range(num):
        count = int((labels == i).sum())
        if count < min_pixels:
            continue
        s = 0.0
        for n in range(b):
            for y in range(h):
                for x in range(w):
                    if labels[n, y, x] != i:
                        continue
                    if x < w - 1 and (variant == "reference" or labels[n, y, x + 1] == i):
                        gi = np.abs(image[n, :, y, x] - image[n, :, y, x + 1]).mean()
                        s += abs(d[n, 0, y, x] - d[n, 0, y, x + 1]) * np.exp(-gi)
                    if y < h - 1 and (variant == "reference" or labels[n, y + 1, x] == i):
                        gi = np.abs(image[n, :, y, x] - image[n, :, y + 1, x]).mean()
                        s += abs(d[n, 0, y, x] - d[n, 0, y + 1, x]) * np.exp(-gi)
        total += s / count
    return total / num


# ---------------------------------------------------------------- SSIM and pe

def test_ssim_constant_images_closed_form():
    a, b = 0.3, 0.7
    x = torch.full((1, 1, 4, 4), a, dtype=torch.float64)
    y = torch.full((1, 1, 4, 4), b, dtype=torch.float64)
    ssim = (2 * a * b + C1) / (a * a + b * b + C1)             # the σ terms cancel: (C2)/(C2)
    expected = (1 - ssim) / 2
    torch.testing.assert_close(L.ssim_loss(x, y), torch.full((1, 1, 4, 4), expected, dtype=torch.float64),
                               atol=1e-12, rtol=0)
    torch.testing.assert_close(L.ssim_loss(x, x), torch.zeros(1, 1, 4, 4, dtype=torch.float64), atol=1e-12, rtol=0)
    # float32: E[x²] − μ² cancels to ~1e-8, i.e. ~1e-5 of C2 (monodepth2's formula, kept)
    torch.testing.assert_close(L.ssim_loss(x.float(), y.float()), torch.full((1, 1, 4, 4), expected),
                               atol=2e-5, rtol=0)


def test_ssim_matches_loop_reference():
    x = torch.rand(1, 1, 4, 4, dtype=torch.float64)
    y = torch.rand(1, 1, 4, 4, dtype=torch.float64)
    np.testing.assert_allclose(L.ssim_loss(x, y).numpy(), np_ssim_loss(x.numpy(), y.numpy()), atol=1e-12)
    x3 = torch.rand(2, 3, 5, 6, dtype=torch.float64)
    y3 = torch.rand(2, 3, 5, 6, dtype=torch.float64)
    np.testing.assert_allclose(L.ssim_loss(x3, y3).numpy(), np_ssim_loss(x3.numpy(), y3.numpy()), atol=1e-12)


def test_photometric_error_matches_hand_formula():
    pred = torch.rand(2, 3, 4, 5, dtype=torch.float64)
    target = torch.rand(2, 3, 4, 5, dtype=torch.float64)
    pe = L.photometric_error(pred, target, 0.85)
    assert pe.shape == (2, 1, 4, 5)
    np.testing.assert_allclose(pe.numpy(), np_pe(pred.numpy(), target.numpy()), atol=1e-12)
    l1 = L.photometric_error(pred, target, 0.0)
    np.testing.assert_allclose(l1.numpy(), np.abs(pred.numpy() - target.numpy()).mean(1, keepdims=True))


# ---------------------------------------------------------------- L_ds, L_a, L_ms

def test_decomposition_loss_is_mean_pe_of_reconstruction():
    frames = [(torch.rand(2, 3, 4, 4, dtype=torch.float64), torch.rand(2, 3, 4, 4, dtype=torch.float64),
               torch.rand(2, 1, 4, 4, dtype=torch.float64)) for _ in range(3)]
    per_frame = []
    for image, refl, shade in frames:
        expected = np_pe(refl.numpy() * shade.numpy(), image.numpy()).mean()
        value = L.decomposition_loss(image, refl, shade, 0.85)
        assert value.dim() == 0 and float(value) == pytest.approx(expected, abs=1e-12)
        per_frame.append(expected)
    l_ds = L.decomposition_loss_frames(*zip(*frames), ssim_weight=0.85)
    assert float(l_ds) == pytest.approx(np.mean(per_frame), abs=1e-12)
    # a perfect decomposition gives 0
    r, s = torch.rand(1, 3, 4, 4), torch.rand(1, 1, 4, 4)
    assert float(L.decomposition_loss(r * s, r, s)) == pytest.approx(0.0, abs=1e-6)


def test_reflectance_alignment_loss_hand_value():
    R_t = torch.rand(2, 3, 4, 4, dtype=torch.float64)
    R_w = torch.rand(2, 3, 4, 4, dtype=torch.float64)
    M = (torch.rand(2, 1, 4, 4) > 0.4).double()
    num, den = 0.0, 0.0
    for n in range(2):
        for y in range(4):
            for x in range(4):
                diff = sum(abs(R_t[n, c, y, x].item() - R_w[n, c, y, x].item()) for c in range(3)) / 3
                num += diff * M[n, 0, y, x].item()
                den += M[n, 0, y, x].item()
    assert float(L.reflectance_alignment_loss(R_t, R_w, M)) == pytest.approx(num / den, abs=1e-12)
    # no valid pixel: 0, not NaN
    assert float(L.reflectance_alignment_loss(R_t, R_w, torch.zeros_like(M))) == 0.0


def test_synthesis_loss_hand_value():
    I_t = torch.rand(1, 3, 4, 4, dtype=torch.float64)
    I_hat = torch.rand(1, 3, 4, 4, dtype=torch.float64)
    M = torch.ones(1, 1, 4, 4, dtype=torch.float64)
    M[0, 0, :, 3] = 0
    pe = np_pe(I_hat.numpy(), I_t.numpy())
    expected = (pe * M.numpy()).sum() / M.numpy().sum()
    assert float(L.synthesis_loss(I_t, I_hat, M, 0.85)) == pytest.approx(expected, abs=1e-12)
    # the SSIM window still sees the masked column (the mask applies to pe, as in ref)
    assert float(L.synthesis_loss(I_t, I_hat, M, 0.85)) != pytest.approx(
        float(L.synthesis_loss(I_t[..., :3], I_hat[..., :3], M[..., :3], 0.85)), abs=1e-9)


class _RecordingAdjust(nn.Module):
    """Φ_L stand-in: a fixed 1×1 conv + tanh; records its input."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 1, 1)
        with torch.no_grad():
            self.conv.weight.copy_(torch.tensor([0.5, -0.3, 0.2]).view(1, 3, 1, 1))
            self.conv.bias.fill_(0.05)
        self.seen = None

    def forward(self, x):
        self.seen = x
        return torch.tanh(self.conv(x))


def test_synthesize_target_formula_and_gradients():
    b, h, w = 2, 4, 5
    R_w = torch.rand(b, 3, h, w, requires_grad=True)
    S_w = torch.rand(b, 1, h, w, requires_grad=True)
    I_t = torch.rand(b, 3, h, w, requires_grad=True)
    I_w = torch.rand(b, 3, h, w, requires_grad=True)
    M = (torch.rand(b, 1, h, w) > 0.3).float()
    net = _RecordingAdjust()
    out = L.synthesize_target(R_w, S_w, I_t, I_w, M, net)
    torch.testing.assert_close(net.seen, (I_t - I_w).abs() * M)
    dS = torch.tanh(0.5 * net.seen[:, 0:1] - 0.3 * net.seen[:, 1:2] + 0.2 * net.seen[:, 2:3] + 0.05)
    torch.testing.assert_close(out["delta_shading"], dS)
    torch.testing.assert_close(out["shading"], torch.clamp(S_w + dS, 0, 1))
    torch.testing.assert_close(out["image"], R_w * torch.clamp(S_w + dS, 0, 1))
    assert out["image"].shape == (b, 3, h, w) and out["shading"].shape == (b, 1, h, w)
    out["image"].sum().backward()
    for name, t in (("R_w", R_w), ("S_w", S_w), ("I_t", I_t), ("I_w", I_w)):
        assert t.grad is not None and t.grad.abs().sum() > 0, f"no gradient to {name}"
    assert net.conv.weight.grad is not None and net.conv.weight.grad.abs().sum() > 0


def test_source_terms_identity_pose_perfect_decomposition():
    b, h, w = 2, 8, 10
    K = torch.eye(4).repeat(b, 1, 1)
    K[:, 0, 0], K[:, 0, 2], K[:, 1, 1], K[:, 1, 2] = 0.82 * w, 0.5 * w, 1.02 * h, 0.5 * h
    R = torch.rand(b, 3, h, w)
    S = torch.rand(b, 1, h, w)
    I = R * S

    def zero_adjust(x):
        return torch.zeros_like(x[:, :1])

    disp = torch.rand(b, 1, h // 2, w // 2, requires_grad=True)
    out = L.source_terms(disp, K, torch.linalg.inv(K), torch.eye(4).repeat(b, 1, 1), I, R, I, R, S,
                         zero_adjust, 0.1, 150.0, 0.85)
    assert float(out["a"].detach()) < 1e-5 and float(out["ms"].detach()) < 1e-4
    assert out["valid"].min() == 1 and out["grid"].shape == (b, h, w, 2)
    # with a real motion the terms are positive and carry gradient to the disparity
    T = G.transformation_from_parameters(torch.zeros(b, 3), torch.tensor([[0.3, 0.0, 0.0]] * b))
    out = L.source_terms(disp, K, torch.linalg.inv(K), T, I, R, torch.rand(b, 3, h, w), torch.rand(b, 3, h, w),
                         S, zero_adjust, 0.1, 10.0)
    (out["ms"] + out["a"]).backward()
    assert disp.grad is not None and disp.grad.abs().sum() > 0


# ---------------------------------------------------------------- L_mes

def _labels_with_absent_and_small():
    """2×6×7 label map with labels 0..5: 3 absent, 5 has 3 pixels (< 10) → denominator 6."""
    lab = np.zeros((2, 6, 7), dtype=np.int64)
    lab[0, :, 4:] = 1
    lab[0, 3:, :4] = 2
    lab[1, :3, :] = 4
    lab[1, 3:, 2:] = 1
    lab[1, 5, 4:7] = 5
    return torch.from_numpy(lab)


@pytest.mark.parametrize("variant", ["reference", "paper"])
def test_mask_guided_smoothness_matches_loop(variant):
    labels = _labels_with_absent_and_small()
    disp = torch.rand(2, 1, 6, 7, dtype=torch.float64)
    image = torch.rand(2, 3, 6, 7, dtype=torch.float64)
    value = L.mask_guided_smoothness(disp, image, labels, variant=variant, min_pixels=10)
    expected = loop_mes(disp.numpy(), image.numpy(), labels.numpy(), variant, 10)
    assert value.dim() == 0
    assert float(value) == pytest.approx(expected, rel=1e-12, abs=1e-14)


@pytest.mark.parametrize("variant", ["reference", "paper"])
def test_mask_guided_smoothness_normalises_each_image_by_its_own_mean(variant):
    # the disparity of one image times 3 leaves L_mes unchanged (d̄ = disp / (per-image mean + 1e-7))
    labels = _labels_with_absent_and_small()
    disp = torch.rand(2, 1, 6, 7, dtype=torch.float64) + 0.1
    image = torch.rand(2, 3, 6, 7, dtype=torch.float64)
    scaled = disp.clone()
    scaled[1] *= 3.0
    a = float(L.mask_guided_smoothness(disp, image, labels, variant=variant, min_pixels=10))
    b = float(L.mask_guided_smoothness(scaled, image, labels, variant=variant, min_pixels=10))
    assert a > 0 and b == pytest.approx(a, rel=1e-6)


def test_mask_guided_smoothness_batch_of_one_is_the_formula():
    # one image, one region of 3 x 2 pixels: L_mes = (sum of the 7 pair terms) / 6 pixels / 1 label,
    # with d̄ = disp / (mean + 1e-7), e_x = |Δx d̄| e^{-mean_c |Δx I|}, e_y likewise
    disp = torch.tensor([[[[1.0, 2.0], [4.0, 3.0], [0.5, 1.5]]]], dtype=torch.float64)   # 1×1×3×2
    image = torch.zeros(1, 3, 3, 2, dtype=torch.float64)
    image[0, :, :, 1] = 0.3                                                             # |Δx I| = 0.3
    labels = torch.zeros(1, 3, 2, dtype=torch.int64)
    d = disp[0, 0].numpy() / (disp.mean().item() + 1e-7)
    ex = sum(abs(d[y, 0] - d[y, 1]) * np.exp(-0.3) for y in range(3))
    ey = sum(abs(d[y, x] - d[y + 1, x]) for y in range(2) for x in range(2))
    value = float(L.mask_guided_smoothness(disp, image, labels, "reference", min_pixels=1))
    assert value == pytest.approx((ex + ey) / 6, rel=1e-12)


def test_mask_guided_smoothness_skipped_labels_still_counted():
    labels = _labels_with_absent_and_small()
    disp = torch.rand(2, 1, 6, 7, dtype=torch.float64)
    image = torch.rand(2, 3, 6, 7, dtype=torch.float64)
    value = float(L.mask_guided_smoothness(disp, image, labels, "reference", min_pixels=10))
    # by hand: labels 0, 1, 2, 4 kept, 3 absent and 5 (3 px) skipped, the sum divided by max label + 1 = 6
    d = disp.numpy() / (disp.numpy().mean(axis=(1, 2, 3), keepdims=True) + 1e-7)  # per image
    im = image.numpy()
    lab = labels.numpy()
    per_label = []
    for i in (0, 1, 2, 4):
        pix = np.argwhere(lab == i)
        s = 0.0
        for n, y, x in pix:
            if x < 6:
                s += abs(d[n, 0, y, x] - d[n, 0, y, x + 1]) * np.exp(-np.abs(im[n, :, y, x] - im[n, :, y, x + 1]).mean())
            if y < 5:
                s += abs(d[n, 0, y, x] - d[n, 0, y + 1, x]) * np.exp(-np.abs(im[n, :, y, x] - im[n, :, y + 1, x]).mean())
        per_label.append(s / len(pix))
    assert value == pytest.approx(sum(per_label) / 6, rel=1e-12)        # 6 = max label 5 + 1, not 4 kept
    assert value != pytest.approx(sum(per_label) / 4, rel=1e-6)
    # labels pool the batch: label 0 (12 px in image 0, 6 in image 1) and label 1 (18 + 12) span both images
    counts = np.bincount(lab.reshape(-1))
    assert counts.tolist() == [18, 30, 12, 0, 21, 3]
    # min_pixels 13 also drops label 2 (12 px); the denominator stays 6
    value_13 = float(L.mask_guided_smoothness(disp, image, labels, "reference", min_pixels=13))
    assert value_13 == pytest.approx((per_label[0] + per_label[1] + per_label[3]) / 6, rel=1e-12)


def test_mask_guided_smoothness_paper_variant_excludes_border_pairs():
    # two regions split between columns 1 and 2; disparity jumps only across that border
    labels = torch.zeros(1, 4, 4, dtype=torch.int64)
    labels[0, :, 2:] = 1
    disp = torch.ones(1, 1, 4, 4, dtype=torch.float64)
    disp[0, 0, :, 2:] = 3.0
    image = torch.zeros(1, 3, 4, 4, dtype=torch.float64)
    paper = float(L.mask_guided_smoothness(disp, image, labels, "paper", min_pixels=1))
    ref = float(L.mask_guided_smoothness(disp, image, labels, "reference", min_pixels=1))
    assert paper == pytest.approx(0.0, abs=1e-15)
    # ref: d̄ = disp / (2 + 1e-7); the 4 border pairs (|1 − 3| / (2 + 1e-7), e^0 = 1) belong to label 0 (left
    # pixel, 8 px)
    assert ref == pytest.approx((4 * 2.0 / (2 + 1e-7) / 8 + 0.0) / 2, rel=1e-12)
    # with one region both variants agree
    one = torch.zeros_like(labels)
    assert float(L.mask_guided_smoothness(disp, image, one, "paper", 1)) == pytest.approx(
        float(L.mask_guided_smoothness(disp, image, one, "reference", 1)), rel=1e-12)


def test_mask_guided_smoothness_many_labels_vectorised_and_differentiable():
    b, h, w = 2, 64, 80
    labels = torch.randint(0, 3000, (b, h, w))
    disp = torch.rand(b, 1, h, w, requires_grad=True)
    image = torch.rand(b, 3, h, w)
    value = L.mask_guided_smoothness(disp, image, labels, "paper", min_pixels=1)
    value.backward()
    assert torch.isfinite(value) and disp.grad.abs().sum() > 0


def test_mask_guided_smoothness_errors():
    disp, image = torch.rand(1, 1, 4, 4), torch.rand(1, 3, 4, 4)
    with pytest.raises(ValueError, match="variant"):
        L.mask_guided_smoothness(disp, image, torch.zeros(1, 4, 4, dtype=torch.int64), "other")
    with pytest.raises(ValueError, match="int64"):
        L.mask_guided_smoothness(disp, image, torch.zeros(1, 4, 4, dtype=torch.int32))
    with pytest.raises(ValueError, match="labels"):
        L.mask_guided_smoothness(disp, image, torch.zeros(1, 5, 4, dtype=torch.int64))


def test_edge_aware_smoothness_hand_value():
    disp = torch.tensor([[[[0.0, 1.0], [2.0, 4.0]]]], dtype=torch.float64)
    image = torch.zeros(1, 3, 2, 2, dtype=torch.float64)
    image[0, :, 0, 1] = 1.0                                 # |∂x I| = 1 on the top row
    gx = (1.0 * np.exp(-1.0) + 2.0) / 2
    gy = (2.0 + 3.0 * np.exp(-1.0)) / 2
    assert float(L.edge_aware_smoothness(disp, image)) == pytest.approx(gx + gy, rel=1e-12)


# ---------------------------------------------------------------- total

def _per_scale():
    return [{"ms": torch.tensor(0.1 * (k + 1)), "a": torch.tensor(0.01 * (k + 2))} for k in range(4)]


def test_total_loss_formula_reference_weights():
    per_scale, ds, mes = _per_scale(), torch.tensor(0.3), torch.tensor(2.0)
    w = L.LossWeights(lambda_ms=1.0, lambda_a=0.2, lambda_ds=0.2, lambda_mes=0.003, mes_scale_by_num_scales=True)
    total, terms = L.total_loss(per_scale, ds, mes, w)
    expected = sum(1.0 * 0.1 * (k + 1) + 0.2 * 0.01 * (k + 2) + 0.2 * 0.3 for k in range(4)) / 4 + 0.003 * 2.0 / 4
    assert float(total) == pytest.approx(expected, rel=1e-6)
    assert float(terms["total"]) == pytest.approx(expected, rel=1e-6)
    assert float(terms["L_ms"]) == pytest.approx(0.25, rel=1e-6)
    assert float(terms["L_a/scale3"]) == pytest.approx(0.05, rel=1e-6)
    assert float(terms["L_ds"]) == pytest.approx(0.3) and float(terms["L_mes"]) == 2.0
    w.mes_scale_by_num_scales = False
    total_unscaled, _ = L.total_loss(per_scale, ds, mes, w)
    assert float(total_unscaled) == pytest.approx(expected + 0.003 * 2.0 * (1 - 1 / 4), rel=1e-6)


def test_total_loss_without_mes_and_from_options():
    class Opts:
        lambda_ms, lambda_a, lambda_ds, lambda_mes, mes_scale_by_num_scales = 0.5, 1.0, 2.0, 0.0, True

    per_scale, ds = _per_scale()[:2], torch.tensor(0.3)
    total, terms = L.total_loss(per_scale, ds, None, Opts())
    expected = (0.5 * 0.1 + 1.0 * 0.02 + 2.0 * 0.3 + 0.5 * 0.2 + 1.0 * 0.03 + 2.0 * 0.3) / 2
    assert float(total) == pytest.approx(expected, rel=1e-6)
    assert "L_mes" not in terms
    assert L.LossWeights.from_options(Opts()) == L.LossWeights(0.5, 1.0, 2.0, 0.0, True)
    with pytest.raises(ValueError, match="no L_mes"):
        L.total_loss(per_scale, ds, None, L.LossWeights())
    with pytest.raises(ValueError, match="'ms', 'a'"):
        L.total_loss([{"ms": torch.tensor(1.0)}], ds, None, Opts())


def test_total_loss_keeps_graph():
    ms = torch.tensor(0.5, requires_grad=True)
    a = torch.tensor(0.1, requires_grad=True)
    ds = torch.tensor(0.2, requires_grad=True)
    mes = torch.tensor(1.0, requires_grad=True)
    total, terms = L.total_loss([{"ms": ms, "a": a}] * 4, ds, mes, L.LossWeights())
    total.backward()
    assert float(ms.grad) == pytest.approx(1.0) and float(a.grad) == pytest.approx(0.2)
    assert float(ds.grad) == pytest.approx(0.2) and float(mes.grad) == pytest.approx(0.003 / 4)
    assert not terms["total"].requires_grad


# ---------------------------------------------------------------- the monodepth2 control (--loss_variant monodepth2)

def np_monodepth2_smoothness(disp: np.ndarray, image: np.ndarray) -> float:
    """monodepth2's get_smooth_loss(disp / (mean_image(disp) + 1e-7), image), by loops over pixels."""
    b, _, h, w = disp.shape
    sx, sy, nx, ny = 0.0, 0.0, 0, 0
    for n in range(b):
        d = disp[n, 0].astype(np.float64) / (disp[n, 0].astype(np.float64).mean() + 1e-7)
        im = image[n].astype(np.float64)
        for i in range(h):
            for j in range(w):
                if j + 1 < w:
                    sx += abs(d[i, j] - d[i, j + 1]) * np.exp(-np.abs(im[:, i, j] - im[:, i, j + 1]).mean())
                    nx += 1
                if i + 1 < h:
                    sy += abs(d[i, j] - d[i + 1, j]) * np.exp(-np.abs(im[:, i, j] - im[:, i + 1, j]).mean())
                    ny += 1
    return sx / nx + sy / ny


def test_min_reprojection_is_the_per_pixel_minimum_over_sources():
    e1, e2 = torch.rand(2, 1, 5, 6), torch.rand(2, 1, 5, 6)
    per_pixel, selected = L.min_reprojection([e1, e2])
    expected = np.minimum(e1.numpy(), e2.numpy())
    np.testing.assert_allclose(per_pixel.numpy(), expected)
    assert selected is None
    # the mean of the per-pixel minimum is below the mean over sources of the per-source means
    assert float(per_pixel.mean()) < 0.5 * float(e1.mean() + e2.mean())


def test_automask_picks_the_identity_error_where_it_is_lower():
    e1, e2 = torch.rand(1, 1, 6, 7) + 0.5, torch.rand(1, 1, 6, 7) + 0.5
    i1, i2 = torch.rand(1, 1, 6, 7) + 0.5, torch.rand(1, 1, 6, 7) + 0.5
    static = torch.zeros(1, 1, 6, 7, dtype=torch.bool)
    static[..., 2:4, 1:5] = True
    i1 = torch.where(static, torch.full_like(i1, 0.01), i1)  # an unwarped source matches here: static pixels
    per_pixel, selected = L.min_reprojection([e1, e2], [i1, i2], noise_std=0.0)
    reproj, identity = np.minimum(e1.numpy(), e2.numpy()), np.minimum(i1.numpy(), i2.numpy())
    np.testing.assert_allclose(per_pixel.numpy(), np.minimum(reproj, identity))
    np.testing.assert_array_equal(selected.numpy(), identity < reproj)
    assert selected[static].all()
    # monodepth2's tie-breaking noise (1e-5) does not change a clear choice; no gradient reaches the warp there
    e1.requires_grad_(True)
    per_pixel, selected = L.min_reprojection([e1, e2], [i1, i2])
    assert selected[static].all()
    per_pixel.sum().backward()
    assert float(e1.grad[static].abs().sum()) == 0.0


def test_mean_normalized_smoothness_matches_loop():
    disp, image = torch.rand(2, 1, 5, 6) + 0.1, torch.rand(2, 3, 5, 6)
    expected = np_monodepth2_smoothness(disp.numpy(), image.numpy())
    assert float(L.mean_normalized_smoothness(disp, image)) == pytest.approx(expected, rel=1e-5)
    # invariant to a per-image rescaling of the disparity (the point of the mean normalisation)
    scaled = disp * torch.tensor([3.0, 0.2]).view(2, 1, 1, 1)
    assert float(L.mean_normalized_smoothness(scaled, image)) == pytest.approx(expected, rel=1e-4)


def test_monodepth2_loss_total_formula_with_a_static_camera():
    """Zero motion: warp(I_s) = I_s, so each scale's reprojection is the per-pixel min over sources of
    pe(I_t, I_s); total = mean over scales of [min-reprojection + 1e-3·smooth(d_s/mean d_s, I_t^s)/2^s]."""
    b, h, w = 1, 8, 10
    K = torch.eye(4).repeat(b, 1, 1)
    K[:, 0, 0], K[:, 0, 2], K[:, 1, 1], K[:, 1, 2] = 0.82 * w, 0.5 * w, 1.02 * h, 0.5 * h
    I_t, I_a, I_b = torch.rand(b, 3, h, w), torch.rand(b, 3, h, w), torch.rand(b, 3, h, w)
    disps = {0: torch.rand(b, 1, h, w) + 0.1, 1: torch.rand(b, 1, h // 2, w // 2) + 0.1}
    targets = {0: I_t, 1: torch.nn.functional.interpolate(I_t, (h // 2, w // 2), mode="area")}
    eye = torch.eye(4).repeat(b, 1, 1)
    total, terms = L.monodepth2_loss(disps, K, torch.linalg.inv(K), [eye, eye], targets, [I_a, I_b], 0.1, 150.0,
                                     0.85, 1e-3, automask=False)
    reproj = np.minimum(np_pe(I_a.numpy(), I_t.numpy()), np_pe(I_b.numpy(), I_t.numpy())).mean()
    expected = np.mean([reproj + 1e-3 * np_monodepth2_smoothness(disps[s].numpy(), targets[s].numpy()) / 2 ** s
                        for s in (0, 1)])
    assert float(total) == pytest.approx(expected, rel=1e-4)
    assert float(terms["L_reproj"]) == pytest.approx(reproj, rel=1e-4)
    # with auto-masking the identity errors (the same values) win everywhere up to the tie-breaking noise
    total_masked, terms_masked = L.monodepth2_loss(disps, K, torch.linalg.inv(K), [eye, eye], targets, [I_a, I_b],
                                                   0.1, 150.0, 0.85, 1e-3, automask=True)
    assert float(total_masked) == pytest.approx(expected, abs=1e-4)
    assert "automask" in terms_masked


def test_validation_photometric_error_formula():
    """Selection criterion: mean_p min_f pe(I_0, warp(I_f)) on the raw frames under the predicted geometry."""
    import argparse

    from endoufm.training.step import validation_photometric_error

    b, h, w = 1, 8, 10
    K = torch.eye(4).repeat(b, 1, 1)
    K[:, 0, 0], K[:, 0, 2], K[:, 1, 1], K[:, 1, 2] = 0.82 * w, 0.5 * w, 1.02 * h, 0.5 * h
    frames = {f: torch.rand(b, 3, h, w) for f in (0, -1, 1)}
    inputs = {("color", f, 0): x for f, x in frames.items()}
    inputs.update({("K", 0): K, ("inv_K", 0): torch.linalg.inv(K)})
    eye = torch.eye(4).repeat(b, 1, 1)
    outputs = {("disp", 0): torch.rand(b, 1, h, w), "poses": {-1: eye, 1: eye}}
    opts = argparse.Namespace(frame_ids=[0, -1, 1], min_depth=0.1, max_depth=150.0, ssim_weight=0.85)
    expected = np.minimum(np_pe(frames[-1].numpy(), frames[0].numpy()),
                          np_pe(frames[1].numpy(), frames[0].numpy())).mean()
    assert float(validation_photometric_error(inputs, outputs, opts)) == pytest.approx(expected, rel=1e-4)


def test_detach_adjust_input_cuts_the_gradient_through_phi_input():
    """Î = R̂·clamp(Ŝ + Φ_L(|I_t − Î_s|·M)): with the input detached, Î_s (the warped source) gets no gradient."""
    R_w, S_w = torch.rand(1, 3, 4, 5), torch.rand(1, 1, 4, 5) * 0.5
    I_t, valid = torch.rand(1, 3, 4, 5), torch.ones(1, 1, 4, 5)

    def adjust(x):
        return 0.3 * x.mean(1, keepdim=True)

    I_w = torch.rand(1, 3, 4, 5, requires_grad=True)
    L.synthesize_target(R_w, S_w, I_t, I_w, valid, adjust)["image"].sum().backward()
    assert I_w.grad is not None and float(I_w.grad.abs().sum()) > 0
    I_w = torch.rand(1, 3, 4, 5, requires_grad=True)
    out = L.synthesize_target(R_w, S_w, I_t, I_w, valid, adjust, detach_adjust_input=True)
    expected = R_w * torch.clamp(S_w + 0.3 * ((I_t - I_w) * valid).abs().mean(1, keepdim=True), 0, 1)
    torch.testing.assert_close(out["image"], expected.detach())
    assert not out["image"].requires_grad


# ---------------------------------------------------------------- depth consistency (--lambda_gc, SC-SfMLearner)

def _plane_case(depth_t, depth_s, tz, scale=1.0):
    """A fronto-parallel plane at ``depth_t``; the camera moves ``tz`` towards it; the source's depth map is
    ``depth_s``; everything ×``scale``."""
    h, w = 12, 16
    K = torch.tensor([[[10.0, 0, 8, 0], [0, 10.0, 6, 0], [0, 0, 1, 0], [0, 0, 0, 1]]])
    T = torch.eye(4)[None].clone()
    T[0, 2, 3] = -tz * scale
    return (torch.full((1, 1, h, w), depth_t * scale), torch.full((1, 1, h, w), depth_s * scale), K,
            torch.linalg.inv(K), T)


def test_geometric_consistency_is_sc_sfmlearners_normalised_difference():
    assert float(L.geometric_consistency(*_plane_case(5.0, 4.0, 1.0))) < 1e-6      # consistent: the plane at 4
    assert abs(float(L.geometric_consistency(*_plane_case(5.0, 8.0, 1.0))) - 4 / 12) < 1e-5  # |4−8|/(4+8)
    assert abs(float(L.geometric_consistency(*_plane_case(5.0, 5.0, 1.0))) - 1 / 9) < 1e-5   # ignores the motion
    # scale-free: depths and translation ×7 give the same value
    assert abs(float(L.geometric_consistency(*_plane_case(5.0, 8.0, 1.0, scale=7.0))) - 4 / 12) < 1e-5


def test_geometric_consistency_matches_a_per_pixel_reference_and_reaches_every_input():
    torch.manual_seed(3)
    h, w = 9, 11
    K = torch.tensor([[[8.0, 0, 5, 0], [0, 8.0, 4, 0], [0, 0, 1, 0], [0, 0, 0, 1]]])
    dt = (2 + torch.rand(1, 1, h, w)).requires_grad_()
    ds = (2 + torch.rand(1, 1, h, w)).requires_grad_()
    from endoufm.geometry import transformation_from_parameters
    aa = (0.02 * torch.randn(1, 1, 3)).requires_grad_()
    tr = (0.1 * torch.randn(1, 1, 3)).requires_grad_()
    T = transformation_from_parameters(aa, tr)
    value = L.geometric_consistency(dt, ds, K, torch.linalg.inv(K), T)
    # reference, pixel by pixel: X = d·K⁻¹(u, v, 1); Y = R X + t; (u', v') = K Y / Y_z; bilinear sample of ds
    Kn, Tn = K[0, :3, :3].double(), T[0].detach().double()
    d_t, d_s = dt[0, 0].detach().double(), ds[0, 0].detach().double()
    total, count = 0.0, 0
    for v in range(h):
        for u in range(w):
            X = d_t[v, u] * torch.linalg.solve(Kn, torch.tensor([u, v, 1.0], dtype=torch.float64))
            Y = Tn[:3, :3] @ X + Tn[:3, 3]
            p = Kn @ Y
            x, y = float(p[0] / p[2]), float(p[1] / p[2])
            if not (-1 < x < w and -1 < y < h):
                continue
            x0, y0 = int(np.floor(x)), int(np.floor(y))

            def at(yy, xx):  # border padding
                return d_s[min(max(yy, 0), h - 1), min(max(xx, 0), w - 1)]

            ax, ay = x - x0, y - y0
            s = ((1 - ax) * (1 - ay) * at(y0, x0) + ax * (1 - ay) * at(y0, x0 + 1) + (1 - ax) * ay * at(y0 + 1, x0)
                 + ax * ay * at(y0 + 1, x0 + 1))
            total += float(abs(Y[2] - s) / (Y[2] + s))
            count += 1
    assert count > 0.8 * h * w
    assert abs(float(value) - total / count) < 1e-4
    value.backward()
    for t in (dt, ds, aa, tr):
        assert t.grad is not None and t.grad.abs().sum() > 0
