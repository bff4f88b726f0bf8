"""Imagine memory: token-wise shared GRU, memory-to-LST attention (eq. 3), zero init and reset."""

from __future__ import annotations

import pytest
import torch

from lifd.config import preset
from lifd.errors import ShapeError
from lifd.imagine.memory import TokenMemory

CFG = preset("tiny")
D, N = CFG.d, CFG.num_tokens


def tokens(b=2, seed=0):
    return torch.randn(b, N, D, generator=torch.Generator().manual_seed(seed))


@pytest.fixture
def memory() -> TokenMemory:
    torch.manual_seed(0)
    return TokenMemory(D, N, CFG.imagine.memory_heads)


def test_shapes_and_gradient_flow(memory):
    lst = tokens().requires_grad_(True)
    prev = tokens(seed=1).requires_grad_(True)
    state, readout = memory(lst, prev)
    assert state.shape == readout.shape == (2, N, D)
    (state.square().sum() + readout.square().sum()).backward()
    for name, p in memory.named_parameters():
        assert p.grad is not None, name
        assert p.grad.abs().sum() > 0, name
    assert lst.grad is not None
    assert lst.grad.abs().sum() > 0
    assert prev.grad is not None
    assert prev.grad.abs().sum() > 0


def test_one_gru_cell_shared_by_the_tokens(memory):
    lst, prev = tokens(), tokens(seed=1)
    state = memory.update(lst, prev)
    for i in (0, 17, N - 1):
        expected = memory.cell(lst[:, i], prev[:, i])
        torch.testing.assert_close(state[:, i], expected, atol=1e-6, rtol=1e-6)
    # Token j of the state depends on token j only.
    lst2 = lst.clone()
    lst2[:, 5] += 1.0
    changed = (memory.update(lst2, prev) - state).abs().amax(dim=(0, 2))
    assert changed[5] > 0
    assert torch.count_nonzero(changed) == 1


def test_memory_is_the_query_side_of_the_attention(memory):
    state, lst = tokens(seed=2), tokens(seed=3)
    readout = memory.read(state, lst)
    # Changing one memory token changes only its own readout row ...
    state2 = state.clone()
    state2[:, 3] += 1.0
    changed = (memory.read(state2, lst) - readout).abs().amax(dim=(0, 2))
    assert changed[3] > 0
    assert torch.count_nonzero(changed) == 1
    # ... while every row reads the whole LST.
    lst2 = lst.clone()
    lst2[:, 9] += 1.0
    changed = (memory.read(state, lst2) - readout).abs().amax(dim=(0, 2))
    assert bool((changed > 0).all())
    # Eq. 3 as written: the readout is the attention output itself (permuting the memory
    # tokens permutes the rows; the LST is a set of keys/values).
    perm = torch.randperm(N, generator=torch.Generator().manual_seed(4))
    torch.testing.assert_close(memory.read(state[:, perm], lst), readout[:, perm])
    torch.testing.assert_close(memory.read(state, lst[:, perm]), readout, atol=1e-5, rtol=1e-5)


def test_zero_initial_state_and_reset(memory):
    zero = memory.initial_state(3)
    assert zero.shape == (3, N, D)
    assert not zero.any()
    lst = tokens(3)
    s_none, r_none = memory(lst)
    s_zero, r_zero = memory(lst, zero)
    torch.testing.assert_close(s_none, s_zero, rtol=0, atol=0)
    torch.testing.assert_close(r_none, r_zero, rtol=0, atol=0)
    state = tokens(3, seed=5)
    mask = torch.tensor([False, True, False])
    reset = memory.reset(state, mask)
    assert not reset[1].any()
    torch.testing.assert_close(reset[[0, 2]], state[[0, 2]], rtol=0, atol=0)
    assert not memory.reset(state).any()
    assert state.abs().sum() > 0  # the input is untouched
    with pytest.raises(ShapeError, match="mask"):
        memory.reset(state, torch.tensor([True, False]))


def test_bad_shapes_name_the_argument(memory):
    with pytest.raises(ShapeError, match="lst"):
        memory(torch.randn(2, N + 1, D))
    with pytest.raises(ShapeError, match="memory"):
        memory(tokens(2), tokens(3))
    with pytest.raises(ShapeError, match="lst"):
        memory.read(tokens(2), torch.randn(2, N, D + 1))
