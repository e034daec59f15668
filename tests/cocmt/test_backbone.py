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


def test_in_eval_mode_each_cloud_of_a_batch_is_its_own():
    torch.manual_seed(0)
    net = BEVBackbone(in_channels=8, layers=(0, 1, 1), channels=(8, 16, 16), upsample_channels=8,
                      out_channels=32)
    net(torch.randn(4, 8, 32, 24))          # batch norm statistics that are not the identity
    net.eval()
    x = torch.randn(3, 8, 32, 24)
    with torch.no_grad():
        batched = net(x)
        alone = torch.cat([net(x[i:i + 1]) for i in range(3)])
        changed = x.clone()
        changed[1] += 1.0
        other = net(changed)
    torch.testing.assert_close(batched, alone, atol=1e-5, rtol=1e-5)
    assert torch.equal(other[[0, 2]], batched[[0, 2]]) and not torch.allclose(other[1], batched[1])
