import numpy as np
import pytest
import torch

from cocmt.detector import DetectorOutput
from cocmt.message import QueryMessage, select_top_k


def output(scores: torch.Tensor, d: int = 4) -> DetectorOutput:
    b, q = scores.shape
    queries = torch.arange(b * q * d, dtype=torch.float32).view(b, q, d)
    centres = torch.arange(b * q * 3, dtype=torch.float32).view(b, q, 3)
    codes = torch.cat([centres, torch.zeros(b, q, 5)], -1)[None]
    return DetectorOutput(layer_codes=codes, layer_logits=torch.zeros(1, b, q, 2), queries=queries,
                          centres=centres, scores=scores)


def test_top_k_sorted_and_consistent():
    out = output(torch.tensor([[0.1, 0.9, 0.5, 0.7], [0.3, 0.2, 0.1, 0.0]]))
    m = select_top_k(out, 0, 3, pose=np.eye(4), agent_id="cav1", frame=4)
    assert m.k == 3 and m.scores.tolist() == pytest.approx([0.9, 0.7, 0.5])
    assert torch.equal(m.queries, out.queries[0, [1, 3, 2]])
    assert torch.equal(m.centres, out.centres[0, [1, 3, 2]])
    assert m.agent_id == "cav1" and m.frame == 4


def test_k_beyond_queries_is_clipped_and_zero_is_empty():
    out = output(torch.rand(1, 4))
    assert select_top_k(out, 0, 10, pose=np.eye(4), agent_id=0, frame=0).k == 4
    empty = select_top_k(out, 0, 0, pose=np.eye(4), agent_id=0, frame=0)
    assert empty.k == 0 and empty.queries.shape == (0, 4)
    with pytest.raises(ValueError):
        select_top_k(out, 0, -1, pose=np.eye(4), agent_id=0, frame=0)


def test_inconsistent_message_rejected_and_pose_as_float64():
    with pytest.raises(ValueError):
        QueryMessage(torch.zeros(3, 4), torch.zeros(2, 3), torch.zeros(3), np.eye(4), 0, 0)
    with pytest.raises(ValueError):
        QueryMessage(torch.zeros(3, 4), torch.zeros(3, 3), torch.zeros(3), np.eye(3), 0, 0)
    m = QueryMessage(torch.zeros(1, 4), torch.zeros(1, 3), torch.zeros(1), torch.eye(4), 0, 0)
    assert m.pose_matrix().dtype == np.float64


def test_a_message_keeps_its_queries_box_codes():
    out = output(torch.tensor([[0.1, 0.9, 0.5, 0.7]]))
    m = select_top_k(out, 0, 2, pose=np.eye(4), agent_id=0, frame=0)
    assert torch.equal(m.codes, out.layer_codes[-1, 0, [1, 3]])
    with pytest.raises(ValueError, match="codes"):
        QueryMessage(torch.zeros(2, 4), torch.zeros(2, 3), torch.zeros(2), np.eye(4), 0, 0,
                     codes=torch.zeros(2, 7))
