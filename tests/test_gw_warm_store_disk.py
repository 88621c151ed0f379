"""The disk-backed warm-start store (issue 7's memory goal): the same values as the in-memory
store, so switching the backing never changes a training result, with Γ in files instead of RAM."""

from __future__ import annotations

import gc

import pytest
import torch
from test_gw_layer_safety import cloud_problem, small_layer

from gwcnn_repro.errors import GWInputError
from gwcnn_repro.gw.warm_store import DiskWarmStartStore, WarmStartStore, make_store


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_disk_entries_equal_memory_entries(tmp_path, dtype):
    """Bit-identical Γ and G after the round trip through the file, in every store dtype."""
    g = torch.Generator().manual_seed(0)
    mem, disk = WarmStartStore(dtype), DiskWarmStartStore(dtype, directory=tmp_path)
    for sid in ("a", "b"):
        gamma, G = torch.rand(16, 7, generator=g, dtype=torch.float64), torch.randn(7)
        mem.put(sid, "fp-" + sid, gamma, G)
        disk.put(sid, "fp-" + sid, gamma, G)
    for sid in ("a", "b"):
        m, d = mem.lookup(sid, "fp-" + sid, 7), disk.lookup(sid, "fp-" + sid, 7)
        assert d.gamma.dtype == dtype and d.gamma.shape == (16, 7)
        assert torch.equal(m.gamma, d.gamma) and torch.equal(m.potentials, d.potentials)
    assert disk.lookup("a", "other", 7) is None and disk.is_stale("a", "other")
    with pytest.raises(GWInputError, match="points"):
        disk.lookup("a", "fp-a", 8)
    assert disk.disk_bytes() == 2 * 16 * 7 * torch.empty(0, dtype=dtype).element_size()
    assert disk.nbytes() == 2 * 7 * 4  # only the potentials are in memory


def test_overwrite_clear_and_cleanup(tmp_path):
    disk = DiskWarmStartStore(torch.float32, directory=tmp_path)
    disk.put("a", "1", torch.zeros(4, 3), torch.zeros(3))
    disk.put("a", "2", torch.ones(4, 3), torch.zeros(3))  # same slot, new problem
    assert len(list(disk.directory.iterdir())) == 1
    assert disk.lookup("a", "1", 3) is None
    assert torch.equal(disk.lookup("a", "2", 3).gamma, torch.ones(4, 3))
    disk.clear()
    assert len(disk) == 0 and not list(disk.directory.iterdir())
    folder = disk.directory
    del disk
    gc.collect()
    assert not folder.exists()  # the private folder goes with the store


def test_state_dict_round_trip_across_backings(tmp_path):
    mem = WarmStartStore(torch.float16)
    mem.put("x", "fx", torch.rand(5, 4), torch.randn(4))
    disk = DiskWarmStartStore(torch.float16, directory=tmp_path)
    disk.load_state_dict(mem.state_dict())
    back = WarmStartStore(torch.float16)
    back.load_state_dict(disk.state_dict())
    assert torch.equal(back.lookup("x", "fx", 4).gamma, mem.lookup("x", "fx", 4).gamma)


def test_layer_with_disk_store_gives_the_same_images(tmp_path):
    """Three warm epochs of two shapes: images and D0 gradients equal those of a memory store."""
    problems = [cloud_problem(20, s) for s in (0, 1)]
    outs = {}
    for backing in ("memory", "disk"):
        layer = small_layer(store_backing=backing, store_dir=str(tmp_path))
        imgs, grads = [], []
        for _ in range(3):
            for k, (D, mu, f) in enumerate(problems):
                layer.metric.W.grad = None
                img = layer(D, mu, f, shape_ids=[f"s{k}"])
                img.square().sum().backward()
                imgs.append(img.detach())
                grads.append(layer.metric.W.grad.clone())
        assert layer.stats["warm"] == 4 and layer.stats["cold"] == 2
        outs[backing] = (imgs, grads)
    for a, b in zip(*(outs[k][0] for k in outs), strict=True):
        assert torch.equal(a, b)
    for a, b in zip(*(outs[k][1] for k in outs), strict=True):
        assert torch.equal(a, b)


def test_unknown_backing_is_refused():
    with pytest.raises(GWInputError, match="backing"):
        make_store("ssd")
    with pytest.raises(GWInputError, match="backing"):
        small_layer(store_backing="ssd")
