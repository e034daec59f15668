import math

import torch

from cocmt.position import PositionEmbedding, bev_cell_centres, sine_embed


def test_sine_embedding_layout():
    xy = torch.tensor([[0.0, 0.25]])
    emb = sine_embed(xy, num_feats=8)
    assert emb.shape == (1, 16)
    y_part, x_part = emb[0, :8], emb[0, 8:]
    # x = 0: sin 0 = 0 on even channels, cos 0 = 1 on odd channels
    torch.testing.assert_close(x_part[0::2], torch.zeros(4))
    torch.testing.assert_close(x_part[1::2], torch.ones(4))
    # y = 0.25, channel 0: sin(2 pi 0.25 / 1) = 1; channel 3: cos(2 pi 0.25 / (1 + 2/8))
    assert math.isclose(float(y_part[0]), 1.0, abs_tol=1e-6)
    assert math.isclose(float(y_part[3]), math.cos(0.5 * math.pi / 1.25), abs_tol=1e-6)


def test_cell_centres_are_row_major_y_then_x():
    c = bev_cell_centres(2, 4)
    assert c.shape == (8, 2)
    torch.testing.assert_close(c[1], torch.tensor([0.375, 0.25]))  # row 0, column 1
    torch.testing.assert_close(c[4], torch.tensor([0.125, 0.75]))  # row 1, column 0


def test_embedding_shape_and_backward():
    torch.manual_seed(0)
    pe = PositionEmbedding(width=32)
    xy = torch.rand(5, 7, 2, requires_grad=True)
    out = pe(xy)
    assert out.shape == (5, 7, 32)
    out.sum().backward()
    assert xy.grad is not None


def test_a_position_has_one_code_whatever_else_is_embedded_with_it():
    torch.manual_seed(0)
    pe = PositionEmbedding(width=32)
    xy = torch.rand(6, 2)
    with torch.no_grad():
        together = pe(xy)
        alone = torch.cat([pe(xy[i:i + 1]) for i in range(6)])
    torch.testing.assert_close(together, alone)
    assert not torch.allclose(together[0], together[1])   # and distinct positions differ
