import torch

from cocmt.matcher import HungarianMatcher


def data(seed: int, b: int = 3, q: int = 10, sizes=(3, 0, 5)):
    g = torch.Generator().manual_seed(seed)
    codes = torch.randn(b, q, 8, generator=g)
    logits = torch.randn(b, q, 2, generator=g)
    targets = [torch.randn(m, 8, generator=g) for m in sizes]
    labels = [torch.zeros(m, dtype=torch.long) for m in sizes]
    return codes, logits, targets, labels


def test_batched_equals_single():
    m = HungarianMatcher()
    codes, logits, targets, labels = data(0)
    batched = m(codes, logits, targets, labels)
    for i in range(3):
        (rows, cols), = m(codes[i:i + 1], logits[i:i + 1], targets[i:i + 1], labels[i:i + 1])
        assert torch.equal(rows, batched[i][0]) and torch.equal(cols, batched[i][1])
    assert [len(r) for r, _ in batched] == [3, 0, 5]


def test_empty_targets_everywhere():
    m = HungarianMatcher()
    codes, logits, targets, labels = data(1, sizes=(0, 0, 0))
    assert all(len(r) == 0 and len(c) == 0 for r, c in m(codes, logits, targets, labels))


def test_recovers_a_hidden_permutation():
    m = HungarianMatcher()
    codes, logits, _, _ = data(2, b=1, q=6, sizes=(0,))
    perm = torch.tensor([4, 0, 5, 2])
    targets = [codes[0, perm] + 0.01]
    rows, cols = m(codes, logits, targets, [torch.zeros(4, dtype=torch.long)])[0]
    assert torch.equal(rows[cols.argsort()], perm)


def test_padded_predictions_never_matched():
    m = HungarianMatcher()
    codes, logits, targets, labels = data(3, b=1, q=6, sizes=(5,))
    valid = torch.tensor([[True, False, True, False, True, False]])
    rows, cols = m(codes, logits, targets, labels, valid)[0]
    assert len(rows) == 3 and valid[0, rows].all()
    assert len(set(cols.tolist())) == 3
