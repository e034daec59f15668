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


def decoder() -> TransformerDecoder:
    torch.manual_seed(0)
    return TransformerDecoder(width=32, heads=4, ffn_dim=64, dropout=0.1, layers=2).eval()


def test_reordering_queries_reorders_outputs_and_reordering_tokens_changes_nothing():
    dec = decoder()
    g = torch.Generator().manual_seed(1)
    x, qpos = torch.randn(1, 6, 32, generator=g), torch.randn(1, 6, 32, generator=g)
    mem, mpos = torch.randn(1, 10, 32, generator=g), torch.randn(1, 10, 32, generator=g)
    q_order, t_order = torch.randperm(6, generator=g), torch.randperm(10, generator=g)
    with torch.no_grad():
        base = dec(x, qpos, mem, mpos)[-1]
        queries = dec(x[:, q_order], qpos[:, q_order], mem, mpos)[-1]
        tokens = dec(x, qpos, mem[:, t_order], mpos[:, t_order])[-1]
    torch.testing.assert_close(queries, base[:, q_order], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(tokens, base, atol=1e-5, rtol=1e-5)


def test_a_blocked_key_counts_as_if_it_were_absent():
    torch.manual_seed(0)
    attn = MultiHeadAttention(16, 2).eval()
    x = torch.randn(1, 5, 16)
    mask = torch.zeros(1, 5, 5, dtype=torch.bool)
    mask[:, :, 4] = True
    with torch.no_grad():
        blocked = attn(x, x, x, mask)
        absent = attn(x, x[:, :4], x[:, :4])
    torch.testing.assert_close(blocked, absent, atol=1e-6, rtol=1e-6)
