import torch

from cocmt.backbone import BEVBackbone


def test_tokens_at_stride_four_with_width_channels_and_backward():
    torch.manual_seed(0)
    net = BEVBackbone(in_channels=8, layers=(0, 1, 1), channels=(8, 16, 16), upsample_channels=8,
                      out_channels=32)
    x = torch.randn(2, 8, 32, 24, requires_grad=True)
    y = net(x)
    assert y.shape == (2, 32, 8, 6)
    y.mean().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    assert all(p.grad is not None for p in net.parameters())
