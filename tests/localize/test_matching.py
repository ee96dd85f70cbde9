"""Coarse's descriptor matching: the compiled search against a brute-force reference and
the PyTorch path, over shapes that exercise every block and tile boundary."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from gsplatloc.localize.matching import match_descriptors, nearest_neighbours
from gsplatloc.compiled import cpp_status

needs_cpp = pytest.mark.skipif(not cpp_status()[0], reason="compiled CPU backend unavailable")


def _unit(n: int, d: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return F.normalize(torch.randn(n, d, generator=g), dim=1)


def _brute(desc: torch.Tensor, targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Best index (the lowest among ties), best and second similarity from the full matrix,
    in float64."""
    sim = desc.double() @ targets.double().T
    best = sim.max(dim=1).values
    n = sim.shape[1]
    idx = torch.arange(n).expand_as(sim)
    arg = torch.where(sim == best[:, None], idx, torch.full_like(idx, n)).min(dim=1).values
    if n >= 2:
        sec = sim.topk(2, dim=1).values[:, 1]
    else:
        sec = torch.full_like(best, -2.0)
    return arg, best, sec


SHAPES = [(1, 1, 64), (5, 1, 64), (7, 15, 64), (6, 16, 64), (13, 17, 64), (1000, 4999, 64),
          (37, 257, 64), (64, 512, 64), (11, 300, 3), (9, 700, 33)]


@needs_cpp
@pytest.mark.parametrize("K,N,D", SHAPES)
def test_compiled_search_matches_brute_force(cpu_target, K, N, D):
    desc, targets = _unit(K, D, 1), _unit(N, D, 2)
    ref_arg, ref_best, ref_sec = _brute(desc, targets)
    arg, best, sec = nearest_neighbours(desc, targets, second=True, backend="cpp")
    assert arg.dtype == torch.int64 and best.dtype == sec.dtype == torch.float32
    assert torch.allclose(best.double(), ref_best, atol=2e-6)
    assert torch.allclose(sec.double(), ref_sec, atol=2e-6)
    # the chosen target is a best one (an exact tie in float64 is not expected here)
    assert torch.equal(arg, ref_arg)
    arg1, best1, sec1 = nearest_neighbours(desc, targets, second=False, backend="cpp")
    assert sec1 is None and torch.equal(arg1, arg) and torch.equal(best1, best)


@needs_cpp
@pytest.mark.parametrize("chunk", [8192, 5])
def test_compiled_search_agrees_with_the_torch_path(chunk):
    desc, targets = _unit(301, 64, 3), _unit(2053, 64, 4)
    a = nearest_neighbours(desc, targets, chunk=chunk, second=True, backend="torch")
    b = nearest_neighbours(desc, targets, second=True, backend="cpp")
    assert torch.equal(a[0], b[0])
    assert torch.allclose(a[1], b[1], atol=1e-6) and torch.allclose(a[2], b[2], atol=1e-6)


@needs_cpp
def test_ties_keep_the_lowest_index_and_count_as_second(cpu_target):
    targets = _unit(40, 64, 5)
    targets = torch.cat([targets, targets[7:8], targets[30:31]])  # rows 40, 41 repeat 7 and 30
    desc = targets[[7, 30, 3]].clone()
    arg, best, sec = nearest_neighbours(desc, targets, second=True, backend="cpp")
    assert arg.tolist() == [7, 30, 3]
    assert torch.allclose(best, torch.ones(3), atol=1e-6)
    assert torch.allclose(sec[:2], torch.ones(2), atol=1e-6)  # the duplicate is the second
    assert float(sec[2]) < 0.9999


@needs_cpp
def test_threads_do_not_change_the_result(cpu_target):
    """Bit for bit the same for 1 to 4 threads: each dot is summed over D in one order and
    the per-thread top twos merge exactly (maxima, ties to the lower index); duplicated
    targets in other tiles make ties across threads."""
    desc, targets = _unit(97, 64, 6), _unit(3001, 64, 7)
    targets[2900:2997] = desc  # each query's exact match is also found far from its twin
    targets[5:102] = desc
    n = torch.get_num_threads()
    runs = []
    try:
        for threads in (1, 2, 3, 4):
            torch.set_num_threads(threads)
            runs.append(nearest_neighbours(desc, targets, second=True, backend="cpp"))
    finally:
        torch.set_num_threads(n)
    assert torch.equal(runs[0][0], torch.arange(5, 102))
    for other in runs[1:]:
        assert all(torch.equal(x, y) for x, y in zip(runs[0], other))


@needs_cpp
def test_match_descriptors_ratio_is_backend_independent():
    desc, targets = _unit(200, 64, 8), _unit(900, 64, 9)
    targets[:100] = F.normalize(desc[:100] + 0.3 * _unit(100, 64, 10), dim=1)  # 100 true pairs
    for kw in ({}, {"ratio": 0.95}, {"ratio": 0.9}):
        a = match_descriptors(desc, targets, backend="torch", **kw)
        b = match_descriptors(desc, targets, backend="cpp", **kw)
        assert torch.equal(a.query_idx, b.query_idx) and torch.equal(a.target_idx, b.target_idx), kw
    m = match_descriptors(desc, targets, ratio=0.9, backend="cpp")
    true = m.query_idx < 100  # the ratio test keeps every true pair, each with its own target
    assert torch.equal(m.query_idx[true], torch.arange(100)) and torch.equal(m.target_idx[true], torch.arange(100))


@needs_cpp
def test_non_contiguous_inputs_and_empty_sets():
    desc, targets = _unit(50, 128, 11)[:, ::2], _unit(400, 128, 12)[:, ::2]
    a = nearest_neighbours(desc, targets, second=True, backend="torch")
    b = nearest_neighbours(desc, targets, second=True, backend="cpp")
    assert torch.equal(a[0], b[0]) and torch.allclose(a[2], b[2], atol=1e-6)
    assert len(match_descriptors(desc[:0], targets, backend="cpp")) == 0
    assert len(match_descriptors(desc, targets[:0], backend="cpp")) == 0
    arg, best, _ = nearest_neighbours(desc[:0], targets, backend="cpp")
    assert arg.shape == best.shape == (0,)


def test_backend_errors_are_clear():
    desc, targets = _unit(4, 8, 13), _unit(9, 8, 14)
    with pytest.raises(ValueError, match="backend"):
        nearest_neighbours(desc, targets, backend="numba")
    with pytest.raises(ValueError, match="float32 CPU"):
        nearest_neighbours(desc.double(), targets.double(), backend="cpp")
    # auto on float64 takes the PyTorch path and still answers
    arg, _, _ = nearest_neighbours(desc.double(), targets.double(), backend="auto")
    assert torch.equal(arg, nearest_neighbours(desc, targets, backend="torch")[0])
