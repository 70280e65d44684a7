"""sb3_repmt.harness.bench_updates (benchmarks/bench_updates.py): the row that times a variant of
the ensemble layer computes what the shipped layer computes, and leaves the shipped layer in
place."""

from __future__ import annotations

import pytest
import torch as th

from sb3_repmt.common.networks import EnsembleLinear
from sb3_repmt.harness import bench_updates


@pytest.mark.parametrize("shape", [(5, 7), (3, 5, 7)])  # one input for all, one per member
def test_the_addmm_row_computes_the_shipped_layer(shape):
    th.manual_seed(0)
    layer = EnsembleLinear(3, 7, 4)
    x = th.randn(*shape)
    shipped = layer(x)
    with bench_updates.addmm_ensembles():
        fused = layer(x)
    assert fused.shape == shipped.shape == (3, 5, 4)
    th.testing.assert_close(fused, shipped)
    assert layer(x).equal(shipped)  # the shipped forward is back after the block


def test_the_shipped_forward_comes_back_after_an_error():
    shipped = EnsembleLinear.forward
    with pytest.raises(RuntimeError), bench_updates.addmm_ensembles():
        assert EnsembleLinear.forward is not shipped
        raise RuntimeError("a failing row")
    assert EnsembleLinear.forward is shipped
