"""TraIL descriptor: PDD(k) conventions, invariances, the amd oracle, float32 accuracy, rings, resize, backends."""
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pcdet_trail.trail.descriptor import resize_trail, ring_index, trail_descriptor

requires_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


def random_orthogonal(gen: torch.Generator, reflect: bool) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))  # a proper random rotation or reflection
    if (torch.det(q) < 0) != reflect:
        q[:, 0] = -q[:, 0]
    return q


def ball_like(gen: torch.Generator, num: int, nsample: int, dtype=torch.float64):
    """Proposals as a ball query leaves them: u_n distinct points, then repeats of the first, plus a mask."""
    points = torch.rand(num, nsample, 3, generator=gen, dtype=dtype) * 2 - 1  # (N, K, 3)
    counts = torch.randint(2, nsample + 1, (num,), generator=gen)
    for n, u in enumerate(counts.tolist()):
        points[n, u:] = points[n, 0]  # ball-query padding: copies of the first hit
    mask = torch.ones(num, nsample, dtype=torch.bool)
    mask[0, -3:] = False  # explicit invalid slots too
    points[0, -3:] = 1e3  # garbage coordinates in invalid slots must not matter
    return points, mask, counts


def oracle_trail(x: np.ndarray, k: int) -> np.ndarray:
    """Reference PDD(k) with numpy in float64: sorted distances to the other points, lexsorted rows."""
    d = np.sqrt(((x[:, None, :] - x[None, :, :]) ** 2).sum(-1))
    np.fill_diagonal(d, np.inf)
    rows = np.sort(d, axis=1)[:, :k]
    rows = np.where(np.isfinite(rows), rows, np.nan)
    last = np.array([r[np.isfinite(r)][-1] if np.isfinite(r).any() else 0.0 for r in rows])
    rows = np.where(np.isnan(rows), last[:, None], rows)
    return rows[np.lexsort(rows.T[::-1])]


# ----------------------------------------------------------------------------------------------- invariances
@pytest.mark.parametrize("reflect", [False, True])
def test_invariant_to_rigid_motion_and_point_order(reflect):
    gen = torch.Generator().manual_seed(1 + reflect)
    points, mask, _ = ball_like(gen, 12, 16)
    base = trail_descriptor(points, mask, k=7)
    rot = random_orthogonal(gen, reflect)
    moved = points @ rot.T + torch.tensor([48.0, -21.0, 1.5], dtype=torch.float64)
    perm = torch.stack([torch.randperm(16, generator=gen) for _ in range(12)])  # (N, K) per proposal
    moved = moved.gather(1, perm[..., None].expand(-1, -1, 3))
    moved_mask = mask.gather(1, perm)
    # the padding repeats now sit before their original: dedup keeps one copy of each coordinate either way
    out = trail_descriptor(moved, moved_mask, k=7)
    assert out.shape == (12, 16, 7)
    assert torch.allclose(out, base, atol=1e-5, rtol=0)
    out32 = trail_descriptor(moved.float(), moved_mask, k=7)
    assert torch.allclose(out32.double(), base, atol=1e-5, rtol=0)


def test_padding_duplicates_and_invalid_rows():
    gen = torch.Generator().manual_seed(3)
    points, mask, _ = ball_like(gen, 8, 16)
    trail, row_valid = trail_descriptor(points, mask, k=5, return_mask=True)
    for n in range(8):
        distinct = points[n][mask[n]].unique(dim=0).numpy()
        ref = oracle_trail(distinct, 5)
        assert int(row_valid[n].sum()) == len(distinct)
        assert np.allclose(trail[n, :len(distinct)].numpy(), ref, atol=1e-12)
        assert torch.all(trail[n, len(distinct):] == 0)  # invalid rows last and zero
        assert bool(row_valid[n, :len(distinct)].all())
    assert not torch.any(trail[row_valid][:, 0] == 0)  # distinct points: no zero nearest distance


def test_scale_and_normalisation():
    gen = torch.Generator().manual_seed(4)
    points, mask, _ = ball_like(gen, 6, 16)
    raw = trail_descriptor(points, mask)
    assert torch.allclose(trail_descriptor(points * 1.37, mask), raw * 1.37, atol=1e-12)
    unit = trail_descriptor(points, mask, normalize="proposal_max")
    assert torch.allclose(trail_descriptor(points * 0.6, mask, normalize="proposal_max"), unit, atol=1e-12)
    assert torch.allclose(unit.flatten(1).amax(1), torch.ones(6, dtype=unit.dtype))
    assert torch.allclose(trail_descriptor(points, mask, normalize="radius", radius=2.0), raw / 2.0, atol=1e-12)


def test_fill_modes_and_lexsort_off():
    # point 0 has 2 neighbours, point 3 has none (its only "neighbour" slot is invalid)
    points = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [0.0, 2, 0], [9.0, 9, 9]]], dtype=torch.float64)
    mask = torch.tensor([[True, True, True, False]])
    last = trail_descriptor(points, mask, k=4, lexsort=False)
    zero = trail_descriptor(points, mask, k=4, lexsort=False, fill="zero")
    s5 = math.sqrt(5.0)
    assert torch.allclose(last[0], torch.tensor([[1, 2, 2, 2], [1, s5, s5, s5], [2, s5, s5, s5], [0, 0, 0, 0]],
                                                dtype=torch.float64))
    assert torch.allclose(zero[0], torch.tensor([[1, 2, 0, 0], [1, s5, 0, 0], [2, s5, 0, 0], [0, 0, 0, 0]],
                                                dtype=torch.float64))
    lone = trail_descriptor(points[:, :1], mask[:, :1], k=3)
    assert torch.all(lone == 0)  # a single point has no neighbour: zeros with either fill
    ordered = trail_descriptor(points, mask, k=4)
    assert torch.allclose(ordered[0, :3], last[0, [0, 1, 2]])  # rows 0 < 1 < 2 lexicographically already


# ----------------------------------------------------------------------------------------------- oracles
@pytest.mark.parametrize("k", [5, 7, 10])
def test_matches_amd_pdd_finite(k):
    amd = pytest.importorskip("amd", reason="average-minimum-distance (amd) is not installed")
    rng = np.random.default_rng(k)
    for _ in range(4):
        u = int(rng.integers(8, 33))
        x = rng.normal(size=(u, 3)) * rng.uniform(0.2, 2.0)
        ref = amd.PDD_finite(x, lexsort=False, collapse=False)[:, 1:k + 1]
        ref = ref[np.lexsort(ref.T[::-1])]
        padded = torch.zeros(1, 32, 3, dtype=torch.float64)
        padded[0, :u] = torch.from_numpy(x)
        mask = torch.zeros(1, 32, dtype=torch.bool)
        mask[0, :u] = True
        ours = trail_descriptor(padded, mask, k=k)[0]
        have = ref.shape[1]  # u - 1 < k: amd has fewer columns; ours repeat the last distance
        assert np.allclose(ours[:u, :have].numpy(), ref, atol=1e-9, rtol=0)
        assert torch.equal(ours[:u, have:], ours[:u, have - 1:have].expand(-1, k - have))
        assert torch.all(ours[u:] == 0)


def test_weighted_collapse_square_and_apex():
    x = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [1.0, 1, 0], [0.0, 1, 0], [0.5, 0.5, 1.0]]], dtype=torch.float64)
    out, valid = trail_descriptor(x, k=4, with_weights=True, return_mask=True)
    s2, r = math.sqrt(2.0), math.sqrt(1.5)
    expected = torch.tensor([[0.8, 1.0, 1.0, r, s2], [0.2, r, r, r, r]], dtype=torch.float64)
    assert valid[0].tolist() == [True, True, False, False, False]
    assert torch.allclose(out[0, :2], expected, atol=1e-12) and torch.all(out[0, 2:] == 0)


def test_weighted_collapse_matches_amd_on_a_lattice():
    amd = pytest.importorskip("amd", reason="average-minimum-distance (amd) is not installed")
    grid = np.stack(np.meshgrid(np.arange(3.0), np.arange(3.0), np.arange(2.0), indexing="ij"), -1).reshape(-1, 3)
    ref = amd.PDD_finite(grid)  # 18 points -> a few symmetry classes
    perm = torch.randperm(18, generator=torch.Generator().manual_seed(13))
    padded = torch.cat([torch.from_numpy(grid)[perm], torch.zeros(6, 3, dtype=torch.float64)])[None]
    mask = torch.arange(24)[None] < 18
    out = trail_descriptor(padded, mask, k=17, with_weights=True)[0]
    assert np.allclose(out[:len(ref)].numpy(), ref, atol=1e-12)
    assert torch.all(out[len(ref):] == 0)
    gen = torch.Generator().manual_seed(14)
    points, mask, _ = ball_like(gen, 10, 16)
    weighted = trail_descriptor(points, mask, k=7, with_weights=True)
    assert torch.allclose(weighted[..., 0].sum(1), torch.ones(10, dtype=torch.float64))
    fast = trail_descriptor(points.float(), mask, with_weights=True, out_size=(16, 8))
    slow = trail_descriptor(points.float(), mask, with_weights=True, out_size=(16, 8), backend="torch")
    assert fast.shape == (10, 16, 8) and torch.equal(fast, slow)


def test_float32_accuracy_at_kitti_range():
    gen = torch.Generator().manual_seed(5)
    offset = torch.tensor([52.3, -37.9, -1.2], dtype=torch.float64)
    points = (torch.rand(64, 16, 3, generator=gen, dtype=torch.float64) * 2 - 1 + offset).float()
    ours = trail_descriptor(points, k=7)
    reference = trail_descriptor(points.double(), k=7)  # the same float32 inputs, evaluated in float64
    assert (ours.double() - reference).abs().max() < 2e-6
    naive = torch.cdist(points, points, compute_mode="use_mm_for_euclid_dist")  # the Gram form avoided here
    exact = torch.cdist(points.double(), points.double(), compute_mode="donot_use_mm_for_euclid_dist")
    assert (naive.double() - exact).abs().max() > 1e-4


# ----------------------------------------------------------------------------------------------- rings
def test_ring_restriction_crafted():
    # A, B on ring 0; C (close to A) and D on ring 1
    points = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [0.0, 0.1, 0], [0.0, 3.0, 0]]], dtype=torch.float64)
    rings = torch.tensor([[0, 0, 1, 1]])
    plain = trail_descriptor(points, k=2, lexsort=False)
    ringed = trail_descriptor(points, k=2, lexsort=False, ring_ids=rings)
    assert torch.allclose(plain[0, 0], torch.tensor([0.1, 1.0], dtype=torch.float64))
    assert torch.allclose(ringed[0], torch.tensor([[1.0, 1.0], [1.0, 1.0], [2.9, 2.9], [2.9, 2.9]],
                                                  dtype=torch.float64))


def test_ring_index_bins_elevation():
    elev = torch.tensor([-20.0, -15.0, -12.0, -5.0, 3.0, 8.0, 14.0, 20.0]) * math.pi / 180
    ranges = torch.tensor([10.0, 30.0, 5.0, 12.0, 40.0, 8.0, 3.0, 20.0])
    xyz = torch.stack([ranges * torch.cos(elev), torch.zeros(8), ranges * torch.sin(elev)], dim=1)
    rings = ring_index(xyz, num_beams=4)  # bins of 10 degrees over [-20, 20]; the maximum is clamped
    assert rings.tolist() == [0, 0, 0, 1, 2, 2, 3, 3]
    rot = torch.tensor([[0.6, -0.8, 0.0], [0.8, 0.6, 0.0], [0.0, 0.0, 1.0]])
    assert torch.equal(ring_index(xyz @ rot.T * 1.3, num_beams=4), rings)  # yaw and scale invariant
    assert ring_index(torch.zeros(0, 3)).shape == (0,)


# ----------------------------------------------------------------------------------------------- resize
def test_resize_identity_shape_and_interpolate():
    trail = torch.rand(5, 16, 7, generator=torch.Generator().manual_seed(6))
    assert torch.equal(resize_trail(trail, (16, 7)), trail)
    for size in [(32, 14), (8, 5), (16, 10), (3, 7)]:
        out = resize_trail(trail, size)
        assert out.shape == (5,) + size
        ref = F.interpolate(trail[:, None], size=size, mode="bilinear", align_corners=False)[:, 0]
        assert torch.allclose(out, ref, atol=1e-6)
    counts = torch.tensor([16, 9, 1, 0, 4])
    out = resize_trail(trail, (16, 7), counts=counts)
    for n, u in enumerate(counts.tolist()):
        if u == 0:
            assert torch.all(out[n] == 0)
            continue
        ref = F.interpolate(trail[n:n + 1, None, :u], size=(16, 7), mode="bilinear", align_corners=False)[0, 0]
        assert torch.allclose(out[n], ref, atol=1e-6)


def test_out_size_stretches_valid_rows():
    gen = torch.Generator().manual_seed(7)
    points, mask, _ = ball_like(gen, 4, 16, dtype=torch.float32)
    trail, row_valid = trail_descriptor(points, mask, k=7, return_mask=True)
    out = trail_descriptor(points, mask, k=7, out_size=(16, 7))
    assert torch.allclose(out, resize_trail(trail, (16, 7), counts=row_valid.sum(1)))
    full = trail_descriptor(points, mask, k=7, out_size=(8, 4), resize_valid_rows=False)
    assert torch.allclose(full, resize_trail(trail, (8, 4)))


# ----------------------------------------------------------------------------------------------- backends
@pytest.mark.parametrize("options", [dict(), dict(lexsort=False), dict(normalize="proposal_max"),
                                     dict(normalize="radius", radius=1.5), dict(fill="zero", k=10),
                                     dict(k=20), dict(dedup=False), dict(ring=True)])
def test_numba_and_torch_backends_agree(options):
    gen = torch.Generator().manual_seed(8)
    points, mask, _ = ball_like(gen, 40, 16, dtype=torch.float32)
    points = points + torch.tensor([30.0, 12.0, -1.0])
    options = dict(options)
    if options.pop("ring", False):
        options["ring_ids"] = torch.randint(0, 3, (40, 16), generator=gen)
    fast, fast_valid = trail_descriptor(points, mask, backend="numba", return_mask=True, **options)
    slow, slow_valid = trail_descriptor(points, mask, backend="torch", return_mask=True, **options)
    assert torch.equal(fast, slow)
    assert torch.equal(fast_valid, slow_valid)


def test_threaded_cpu_path_matches_single_thread():
    gen = torch.Generator().manual_seed(9)
    points, mask, _ = ball_like(gen, 600, 16, dtype=torch.float32)
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = trail_descriptor(points, mask)
        torch.set_num_threads(2)
        two = trail_descriptor(points, mask)
    finally:
        torch.set_num_threads(previous)
    assert torch.equal(one, two)


_FORK_CHILD_SCRIPT = r"""
import os, select, signal, sys
import torch
from pcdet_trail.trail.descriptor import trail_descriptor
points = torch.rand(600, 16, 3, generator=torch.Generator().manual_seed(12))
torch.set_num_threads(2)
parent = trail_descriptor(points)  # creates the parent's pool
read, write = os.pipe()
pid = os.fork()
if pid == 0:  # a DataLoader-style child: the inherited pool has no threads
    ok = torch.equal(trail_descriptor(points), parent)
    os.write(write, b"1" if ok else b"0")
    os._exit(0)
os.close(write)
ready, _, _ = select.select([read], [], [], 60.0)
answer = os.read(read, 1) if ready else b"timeout"  # a stale pool would hang the child
if not ready:
    os.kill(pid, signal.SIGKILL)
os.waitpid(pid, 0)
print(answer.decode())
"""


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_forked_child_gets_its_own_thread_pool():
    # A fresh interpreter: forking the pytest process itself inherits the thread state of every earlier test.
    done = subprocess.run([sys.executable, "-c", _FORK_CHILD_SCRIPT], capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1] == "1"


def test_empty_inputs_and_half_precision():
    assert trail_descriptor(torch.zeros(0, 16, 3), k=7).shape == (0, 16, 7)
    assert trail_descriptor(torch.zeros(3, 0, 3), k=5, out_size=(4, 5)).shape == (3, 4, 5)
    points = torch.rand(4, 8, 3, generator=torch.Generator().manual_seed(11))
    half = trail_descriptor(points.half())
    assert half.dtype == torch.float32
    assert torch.allclose(half, trail_descriptor(points.half().float()))


def test_bad_inputs_name_the_argument():
    points = torch.rand(2, 4, 3)
    with pytest.raises(ValueError, match="points"):
        trail_descriptor(torch.rand(2, 4))
    with pytest.raises(ValueError, match="mask"):
        trail_descriptor(points, torch.ones(2, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match="normalize"):
        trail_descriptor(points, normalize="max")
    with pytest.raises(ValueError, match="radius"):
        trail_descriptor(points, normalize="radius")
    with pytest.raises(ValueError, match="fill"):
        trail_descriptor(points, fill="mean")
    with pytest.raises(ValueError, match="k"):
        trail_descriptor(points, k=0)
    with pytest.raises(ValueError, match="size"):
        resize_trail(torch.rand(2, 4, 3), (0, 3))


@requires_cuda
@pytest.mark.cuda
def test_cuda_matches_cpu():
    gen = torch.Generator().manual_seed(10)
    points, mask, _ = ball_like(gen, 256, 16, dtype=torch.float32)
    points = points + torch.tensor([40.0, -8.0, 0.5])
    rings = torch.randint(0, 4, (256, 16), generator=gen)
    for options in [dict(), dict(lexsort=False), dict(ring_ids=rings), dict(normalize="proposal_max")]:
        cpu = trail_descriptor(points, mask, out_size=(16, 7), **options)
        cuda_opts = {key: (v.cuda() if isinstance(v, torch.Tensor) else v) for key, v in options.items()}
        gpu = trail_descriptor(points.cuda(), mask.cuda(), out_size=(16, 7), **cuda_opts)
        assert gpu.is_cuda
        assert torch.allclose(gpu.cpu(), cpu, atol=1e-6, rtol=0)
