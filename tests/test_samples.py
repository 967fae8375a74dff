"""The decimated trajectory: slots, the scratch row, saving and loading."""

import torch

from ftadp_torch.samples import SERIES, Recorder


def _rec(K=4, B=3, R=2):
    return Recorder(10, K, B, R, 7, 2, 2, 5, 5, torch.float64, torch.device("cpu"))


def test_slots_and_record():
    rec = _rec()
    assert list(rec.slots(0, 10)) == [1] and list(rec.slots(5, 9)) == []
    assert list(rec.slots(10, 35)) == [2, 3] and list(rec.slots(19, 20)) == [2]
    assert set(rec.data) == set(SERIES) and all(v.shape[0] == 5 for v in rec.data.values())
    x = torch.arange(21.0, dtype=torch.float64).reshape(3, 7)
    xd = torch.tensor([[1.0, 2.0]], dtype=torch.float64)
    u, w = torch.ones(3, 2, dtype=torch.float64), torch.zeros(3, 5, dtype=torch.float64)
    rec.record(0.5, x, xd, u, w, w, 2)
    assert rec.k == 1 and rec.data["t"][0] == 0.5
    # |x[:, :2] - xd| per robot: rows (0, 1), (7, 8), (14, 15) less (1, 2)
    want = torch.tensor([2**0.5, (36 + 36) ** 0.5, (169 + 169) ** 0.5], dtype=torch.float64)
    torch.testing.assert_close(rec.data["err"][0], want)
    assert torch.equal(rec.data["x"][0], x[:2]) and torch.isnan(rec.data["x"][1:]).all()
    assert rec.numpy()["x"].shape == (1, 2, 7)


def test_state_round_trip_and_a_state_without_the_scratch_row():
    a = _rec()
    x = torch.rand(3, 7, dtype=torch.float64)
    for _ in range(3):
        a.record(0.1, x, x[:, :2], x[:, :2], x[:, :5], x[:, :5], 2)
    b = _rec()
    b.load(a.state())
    assert b.k == 3
    for key in SERIES:
        torch.testing.assert_close(b.data[key], a.data[key], rtol=0, atol=0, equal_nan=True)
    old = {key: v[:4].clone() for key, v in a.state()["data"].items()}  # K rows, no scratch
    c = _rec()
    c.load({"k": 3, "data": old})
    assert c.k == 3 and torch.equal(c.data["x"][:3], a.data["x"][:3])
