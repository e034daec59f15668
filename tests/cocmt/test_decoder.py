import torch

from cocmt.decoder import MultiHeadAttention, TransformerDecoder


def test_decoder_shapes_and_backward():
    torch.manual_seed(0)
    dec = TransformerDecoder(width=32, heads=4, ffn_dim=64, dropout=0.1, layers=3)
    x = torch.zeros(2, 5, 32)
    qpos = torch.randn(2, 5, 32, requires_grad=True)
    mem = torch.randn(2, 12, 32, requires_grad=True)
    outs = dec(x, qpos, mem, torch.randn(2, 12, 32))
    assert len(outs) == 3 and all(o.shape == (2, 5, 32) for o in outs)
    outs[-1].sum().backward()
    assert mem.grad.abs().sum() > 0 and qpos.grad.abs().sum() > 0


def test_blocked_true_means_blocked():
    torch.manual_seed(0)
    attn = MultiHeadAttention(16, 2).eval()
    x = torch.randn(1, 4, 16)
    only_self = ~torch.eye(4, dtype=torch.bool)[None]  # every key blocked but the query's own
    expected = attn.out_proj(attn.v_proj(x))  # attending only to itself returns its own value
    torch.testing.assert_close(attn(x, x, x, only_self), expected)
    # blocking a key removes its influence entirely
    mask = torch.zeros(1, 4, 4, dtype=torch.bool)
    mask[:, :, 3] = True
    y = x.clone()
    y[:, 3] += 10.0
    torch.testing.assert_close(attn(x, x, x, mask)[:, :3], attn(y, y, y, mask)[:, :3])
