"""The example's MapTR-style vector head (priorkit.model.map_head): geometry, point-order invariance of the
loss, Hungarian matching, decoding."""

from __future__ import annotations

import pytest
import torch

from priorkit.model.config import PRIORKIT_CANVAS, BevGrid
from priorkit.model.map_head import MapElementHead, MapElementOutput, equivalent_orders, map_element_loss


def _head(grid: BevGrid = PRIORKIT_CANVAS, **kw: object) -> MapElementHead:
    torch.manual_seed(0)
    return MapElementHead(16, grid, num_queries=6, num_points=5, layers=2, heads=4, **kw)  # type: ignore[arg-type]


def test_uv_follows_the_canvas_convention() -> None:
    """(u, v) = (0, 0) is the canvas' top-left corner: x = +30 m (forward), y = +15 m (left)."""
    head = _head()
    corners = torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.5, 0.5], [0.25, 0.75]])
    xy = head.uv_to_metric(corners)
    torch.testing.assert_close(xy, torch.tensor([[30.0, 15.0], [-30.0, -15.0], [0.0, 0.0], [-15.0, 7.5]]))
    torch.testing.assert_close(head.metric_to_uv(xy), corners)


def test_forward_shapes_and_decode() -> None:
    grid = BevGrid(height=20, width=10, resolution_m=3.0)
    head = _head(grid)
    with torch.no_grad():
        out = head(torch.randn(3, 200, 16))
    assert len(out.points_uv) == 2 and len(out.logits) == 2
    assert out.points_uv[-1].shape == (3, 6, 5, 2) and out.logits[-1].shape == (3, 6, 4)
    assert float(out.points_uv[-1].min()) >= 0 and float(out.points_uv[-1].max()) <= 1
    decoded = head.decode(out)
    assert len(decoded) == 3
    pts, cls, score = decoded[0]
    assert pts.shape == (6, 5, 2) and cls.shape == (6,) and score.shape == (6,)
    assert set(cls.tolist()) <= {0, 1, 2} and ((score > 0) & (score <= 1)).all()
    with pytest.raises(ValueError):
        head(torch.randn(1, 199, 16))


def test_equivalent_orders() -> None:
    open_o, closed_o = equivalent_orders(5)
    assert open_o.tolist() == [[0, 1, 2, 3, 4], [4, 3, 2, 1, 0]]
    assert closed_o.shape == (8, 5)
    assert [0, 1, 2, 3, 0] in closed_o.tolist() and [2, 3, 0, 1, 2] in closed_o.tolist()
    assert [1, 0, 3, 2, 1] in closed_o.tolist()  # reversed, starting at vertex 1
    assert len({tuple(r) for r in closed_o.tolist()}) == 8


def _gt(closed: bool) -> torch.Tensor:
    if closed:  # a 4 m square ring, first point == last
        pts = torch.tensor([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0], [0.0, 0.0]])
    else:
        pts = torch.stack([torch.linspace(-20, 20, 5), torch.full((5,), 3.0)], -1)
    return pts


@pytest.mark.parametrize("closed", [False, True])
def test_the_loss_does_not_depend_on_the_ground_truths_point_order(closed: bool) -> None:
    head = _head()
    out = head(torch.randn(1, PRIORKIT_CANVAS.num_tokens, 16))
    gt = _gt(closed)
    other = gt.flip(0) if not closed else torch.cat([gt[2:4], gt[0:3]])  # reversed / another start vertex
    if closed:
        assert torch.equal(other[0], other[-1]) and not torch.equal(other, gt)
    args = (torch.tensor([[1]]), torch.tensor([[True]]), torch.tensor([True]))
    a = map_element_loss(head, out, gt[None, None], *args)
    b = map_element_loss(head, out, other[None, None], *args)
    torch.testing.assert_close(a, b)


def test_a_query_holding_an_element_is_matched_to_it() -> None:
    """Query 2 predicts element 0 exactly (reversed) and query 4 element 1: with those matches the point
    loss is zero, so the loss equals the class loss alone; any other assignment would cost more."""
    head = _head()
    gt = torch.stack([_gt(False), _gt(False) + torch.tensor([0.0, -8.0])])  # [2, 5, 2]
    uv = torch.full((1, 6, 5, 2), 0.5)
    uv[0, 2] = head.metric_to_uv(gt[0].flip(0))
    uv[0, 4] = head.metric_to_uv(gt[1])
    logits = torch.zeros(1, 6, 4)
    out = MapElementOutput(points_uv=[uv], logits=[logits])
    cls = torch.tensor([[0, 2]])
    loss = map_element_loss(head, out, gt[None], cls, torch.ones(1, 2, dtype=torch.bool), torch.tensor([True]),
                            pts_weight=5.0, cls_weight=2.0, eos_weight=0.1)
    target = torch.full((6,), 3)
    target[2], target[4] = 0, 2
    weight = torch.tensor([1.0, 1.0, 1.0, 0.1])
    ce = torch.nn.functional.cross_entropy(logits[0], target, weight=weight, reduction="sum") / weight[target].sum()
    torch.testing.assert_close(loss, 2.0 * ce)


def test_frames_without_ground_truth_are_left_out_and_gradients_flow() -> None:
    head = _head()
    bev = torch.randn(2, PRIORKIT_CANVAS.num_tokens, 16, requires_grad=True)
    out = head(bev)
    gt = _gt(False)[None, None].expand(2, 1, -1, -1)
    cls, mask = torch.tensor([[0], [1]]), torch.ones(2, 1, dtype=torch.bool)
    none = map_element_loss(head, out, gt, cls, mask, torch.tensor([False, False]))
    assert float(none.detach()) == 0.0
    loss = map_element_loss(head, out, gt, cls, mask, torch.tensor([True, False]))
    loss.backward()
    assert bev.grad is not None and float(bev.grad[0].abs().sum()) > 0
    assert float(bev.grad[1].abs().sum()) == 0  # frame 1 has no ground truth: no signal from it


def test_dense_proposals_are_the_peaks_first() -> None:
    from priorkit.model.map_head import dense_proposals

    score = torch.zeros(1, 4, 6)
    score[0, 1, 4] = 0.9  # a peak
    score[0, 1, 3] = 0.8  # beside it: not a peak
    score[0, 3, 0] = 0.5  # another peak
    uv = dense_proposals(score, 3)
    assert uv.shape == (1, 3, 2)
    torch.testing.assert_close(uv[0, 0], torch.tensor([(4 + 0.5) / 6, (1 + 0.5) / 4]))
    torch.testing.assert_close(uv[0, 1], torch.tensor([(0 + 0.5) / 6, (3 + 0.5) / 4]))
    assert dense_proposals(score, 30).shape == (1, 30, 2)  # more than the map's cells: filled up


def test_instances_start_at_their_proposals() -> None:
    """With proposals, instance i's middle point starts exactly at proposal i (the learned offsets are a
    line through it, zero in the middle) and the point heads start at zero."""
    head = _head()
    proposals = torch.tensor([[[0.2, 0.3], [0.7, 0.6], [0.5, 0.5], [0.1, 0.9], [0.9, 0.1], [0.4, 0.8]]])
    with torch.no_grad():
        out = head(torch.randn(1, PRIORKIT_CANVAS.num_tokens, 16), proposals)
        learned = head(torch.randn(1, PRIORKIT_CANVAS.num_tokens, 16))
    torch.testing.assert_close(out.points_uv[0][0, :, 2], proposals[0])
    assert not torch.allclose(learned.points_uv[0][0, :, 2], proposals[0], atol=0.05)
    with pytest.raises(ValueError, match="proposals_uv"):
        head(torch.randn(1, PRIORKIT_CANVAS.num_tokens, 16), proposals[:, :3])
