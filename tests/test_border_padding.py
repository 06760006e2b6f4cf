"""The disparity heads' padding (--disp_head_padding): zero padding draws a line along the image border,
reflection padding does not; both keep the same parameters (checkpoints load either way)."""

import torch

from endoufm.networks.depth_net import DepthNet
from endoufm.networks.dpt import DepthHead
from endoufm.options import options_from_dict


def _border_excess(disp: torch.Tensor) -> float:
    """max |value − centre value| over a map that a border-free network would output as a constant."""
    d = disp[0, 0]
    return float((d - d[d.shape[0] // 2, d.shape[1] // 2]).abs().max())


def test_reflect_padding_keeps_a_constant_map_constant_up_to_the_border():
    torch.manual_seed(0)
    x = torch.full((1, 16, 12, 14), 0.7)  # a spatially constant feature map (no border in the input)
    zeros, reflect = DepthHead(16), DepthHead(16, padding_mode="reflect")
    reflect.load_state_dict(zeros.state_dict())  # same tensors, only the padding differs
    with torch.no_grad():
        out_zeros, out_reflect = zeros(x), reflect(x)
    assert out_zeros.shape == out_reflect.shape == (1, 1, 24, 28)
    assert _border_excess(out_reflect) < 1e-6          # a constant input gives a constant map
    assert _border_excess(out_zeros) > 1e-3            # zero padding: the border pixels differ


def test_option_builds_the_heads_and_keeps_the_state_dict():
    opts = options_from_dict({"depth_encoder": "tiny", "res_dsc_blocks": [1], "disp_head_padding": "reflect"})
    assert opts.disp_head_padding == "reflect" and options_from_dict({}).disp_head_padding == "zeros"
    from endoufm.networks.build import build_depth_net

    net = build_depth_net(opts)
    convs = [m for h in net.disp_heads for m in h.modules() if isinstance(m, torch.nn.Conv2d) and m.kernel_size == (3, 3)]
    assert len(convs) == 8 and all(c.padding_mode == "reflect" for c in convs)
    ref = build_depth_net(options_from_dict({"depth_encoder": "tiny", "res_dsc_blocks": [1]}))
    assert {k: v.shape for k, v in ref.state_dict().items()} == {k: v.shape for k, v in net.state_dict().items()}
    assert all(c.padding_mode == "zeros" for h in DepthNet("tiny", res_dsc_blocks=[1]).disp_heads
               for c in h.modules() if isinstance(c, torch.nn.Conv2d))
