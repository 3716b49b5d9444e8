"""Voxel query (OpenPCDet's voxel_query_gpu.cu semantics) and Voxel R-CNN's NeighborVoxelSAModuleMSG on crafted
inputs: a plain-Python transcription of the CUDA kernel as reference, the numba and torch paths equal to it,
hand-made neighbourhoods (visiting order, radius boundary, empty balls, padding, grid borders, bad batch
index), the stacked-frame grouping, and the pooling module against a channels-first reference written from
OpenPCDet's module (values and gradients, eval and train)."""
import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from pcdet_trail.ops.pointnet2 import voxel_query as vq
from pcdet_trail.ops.pointnet2.pointnet2_stack import voxel_pool_modules, voxel_query_utils
from pcdet_trail.utils import common_utils


def kernel_reference(query_range, radius, nsample, xyz, new_xyz, new_coords, table):
    """voxel_query_kernel_stack line by line (no early exit), float32 arithmetic."""
    z_range, y_range, x_range = query_range
    _, size_z, size_y, size_x = table.shape
    xyz, new_xyz = xyz.numpy().astype(np.float32), new_xyz.numpy().astype(np.float32)
    r2 = np.float32(radius) * np.float32(radius)
    idx = np.zeros((len(new_xyz), nsample), dtype=np.int32)
    for m in range(len(new_xyz)):
        b, cz, cy, cx = (int(v) for v in new_coords[m])
        cnt = 0
        for dz in range(-z_range, z_range + 1):
            z = cz + dz
            if z < 0 or z >= size_z:
                continue
            for dy in range(-y_range, y_range + 1):
                y = cy + dy
                if y < 0 or y >= size_y:
                    continue
                for dx in range(-x_range, x_range + 1):
                    x = cx + dx
                    if x < 0 or x >= size_x or not 0 <= b < table.shape[0]:
                        continue
                    p = int(table[b, z, y, x])
                    if p < 0:
                        continue
                    d = xyz[p] - new_xyz[m]
                    if d[0] * d[0] + d[1] * d[1] + d[2] * d[2] > r2:
                        continue
                    if cnt < nsample:
                        if cnt == 0:
                            idx[m, :] = p
                        idx[m, cnt] = p
                        cnt += 1
        if cnt == 0:
            idx[m, 0] = -1
    return torch.from_numpy(idx)


def random_scene(seed=0, batch=2, shape=(6, 24, 24), occupancy=0.15, voxel=0.2, num_centres=400):
    """Occupied voxels of `batch` frames stored in a shuffled stacked order, their centres, and query centres."""
    gen = torch.Generator().manual_seed(seed)
    occupied = (torch.rand((batch,) + shape, generator=gen) < occupancy).nonzero()
    occupied = occupied[torch.randperm(len(occupied), generator=gen)]
    table = torch.full((batch,) + shape, -1, dtype=torch.int32)
    table[tuple(occupied.t())] = torch.arange(len(occupied), dtype=torch.int32)
    xyz = (occupied[:, [3, 2, 1]].float() + 0.5) * voxel
    extent = torch.tensor([shape[2], shape[1], shape[0]], dtype=torch.float32) * voxel
    new_xyz = torch.rand(num_centres, 3, generator=gen) * extent
    frame = torch.randint(0, batch, (num_centres, 1), generator=gen)
    new_coords = torch.cat([frame, (new_xyz[:, [2, 1, 0]] / voxel).floor().long()], dim=1).int()
    return xyz, new_xyz, new_coords, table


# ----------------------------------------------------------------------------------------- the kernel
@pytest.mark.parametrize("query_range,radius,nsample", [((2, 2, 2), 0.5, 16), ((3, 3, 2), 0.35, 8),
                                                        ((1, 1, 1), 1.0, 40), ((0, 0, 0), 0.15, 2)])
def test_numba_and_torch_paths_equal_the_kernel_transcription(query_range, radius, nsample):
    xyz, new_xyz, new_coords, table = random_scene(seed=sum(query_range))
    expected = kernel_reference(query_range, radius, nsample, xyz, new_xyz, new_coords, table)
    assert torch.equal(vq.voxel_query_cpu(query_range, radius, nsample, xyz, new_xyz, new_coords, table), expected)
    assert torch.equal(vq.voxel_query_torch(query_range, radius, nsample, xyz, new_xyz, new_coords, table), expected)
    assert (expected[:, 0] >= 0).any()
    if query_range == (0, 0, 0):  # a single cell per centre: most balls are empty
        assert (expected[:, 0] == -1).sum() > len(expected) // 2


def _one_voxel_table(cells, shape=(3, 5, 5)):
    """table (1, Z, Y, X) with rows 0..n-1 at cells [(z, y, x), ...] and their centres (voxel 1 m, origin 0)."""
    table = torch.full((1,) + shape, -1, dtype=torch.int32)
    for row, (z, y, x) in enumerate(cells):
        table[0, z, y, x] = row
    xyz = torch.tensor([[x + 0.5, y + 0.5, z + 0.5] for z, y, x in cells], dtype=torch.float32)
    return xyz, table


def test_visiting_order_is_z_then_y_then_x_and_the_row_pads_with_the_first_neighbour():
    # rows stored in an order unrelated to the visiting order
    cells = [(1, 2, 3), (1, 2, 1), (0, 2, 2), (2, 2, 2), (1, 1, 2), (1, 3, 2)]
    xyz, table = _one_voxel_table(cells)
    centre, coords = torch.tensor([[2.5, 2.5, 1.5]]), torch.tensor([[0, 1, 2, 2]], dtype=torch.int32)
    idx = vq.voxel_query((1, 1, 1), 10.0, 8, xyz, centre, coords, table)
    # z=0: (0,2,2)=2; z=1: y=1 (1,1,2)=4, y=2: x=1 (1,2,1)=1, x=3 (1,2,3)=0, y=3 (1,3,2)=5; z=2: (2,2,2)=3
    assert idx.tolist() == [[2, 4, 1, 0, 5, 3, 2, 2]]
    assert vq.voxel_query((1, 1, 1), 10.0, 3, xyz, centre, coords, table).tolist() == [[2, 4, 1]]
    assert vq.voxel_query((0, 0, 1), 10.0, 4, xyz, centre, coords, table).tolist() == [[1, 0, 1, 1]]


def test_radius_is_inclusive_and_empty_balls_are_minus_one_then_zeros():
    cells = [(0, 0, 0), (0, 0, 2)]
    xyz, table = _one_voxel_table(cells, shape=(1, 1, 4))
    centre = torch.tensor([[1.5, 0.5, 0.5]])  # exactly 1 m from both voxel centres
    coords = torch.tensor([[0, 0, 0, 1]], dtype=torch.int32)
    assert vq.voxel_query((0, 0, 1), 1.0, 3, xyz, centre, coords, table).tolist() == [[0, 1, 0]]
    assert vq.voxel_query((0, 0, 1), 0.999, 3, xyz, centre, coords, table).tolist() == [[-1, 0, 0]]
    assert vq.voxel_query((0, 0, 0), 5.0, 3, xyz, centre, coords, table).tolist() == [[-1, 0, 0]]  # empty cell
    bad = torch.tensor([[1, 0, 0, 1], [-1, 0, 0, 1]], dtype=torch.int32)  # no such frame
    both = centre.expand(2, 3).contiguous()
    for path in (vq.voxel_query_cpu, vq.voxel_query_torch):
        assert path((0, 0, 1), 1.0, 2, xyz, both, bad, table).tolist() == [[-1, 0], [-1, 0]]


def test_cells_outside_the_grid_are_skipped_and_far_centres_find_nothing():
    xyz, table = _one_voxel_table([(0, 0, 0), (0, 0, 4)], shape=(1, 1, 5))
    centres = torch.tensor([[0.5, 0.5, 0.5], [-30.0, 0.5, 0.5], [4.5, 0.5, 0.5]])
    coords = torch.tensor([[0, 0, 0, 0], [0, 0, 0, -30], [0, 0, 0, 4]], dtype=torch.int32)
    for path in (vq.voxel_query_cpu, vq.voxel_query_torch):
        assert path((2, 2, 2), 0.5, 2, xyz, centres, coords, table).tolist() == [[0, 0], [-1, 0], [1, 1]]
    empty = vq.voxel_query_torch((1, 1, 1), 1.0, 2, torch.zeros(0, 3), centres, coords, torch.full((1, 1, 1, 5), -1))
    assert empty.tolist() == [[-1, 0]] * 3


def test_input_checks():
    xyz, table = _one_voxel_table([(0, 0, 0)])
    with pytest.raises(ValueError, match="query_range"):
        vq.voxel_query((1, 1), 1.0, 2, xyz, xyz, torch.zeros(1, 4, dtype=torch.int32), table)
    with pytest.raises(ValueError, match="new_coords"):
        vq.voxel_query((1, 1, 1), 1.0, 2, xyz, xyz, torch.zeros(1, 3, dtype=torch.int32), table)
    with pytest.raises(ValueError, match="point_indices"):
        vq.voxel_query((1, 1, 1), 1.0, 2, xyz, xyz, torch.zeros(1, 4, dtype=torch.int32), table[0])


# ----------------------------------------------------------------------------------- OpenPCDet API
def test_voxel_query_function_zeroes_empty_rows_and_grouping_is_frame_local():
    xyz, new_xyz, new_coords, table = random_scene(seed=3)
    frame = new_coords[:, 0].long()
    order = torch.argsort(frame, stable=True)  # stacked frames: centres of frame 0 first
    new_xyz, new_coords = new_xyz[order].contiguous(), new_coords[order].contiguous()
    # the table holds stacked rows; make the stacked xyz frame-sorted as a backbone's output is
    occupied = (table >= 0).nonzero()
    rows = table[tuple(occupied.t())].long()
    by_frame = torch.argsort(occupied[:, 0] * len(rows) + rows)
    remap = torch.empty_like(rows)
    remap[rows[by_frame]] = torch.arange(len(rows))
    table[tuple(occupied.t())] = remap[rows].int()
    xyz_sorted = torch.empty_like(xyz)
    xyz_sorted[remap[rows]] = xyz[rows]
    xyz_cnt = torch.bincount(occupied[:, 0], minlength=2).int()
    new_cnt = torch.bincount(new_coords[:, 0].long(), minlength=2).int()

    idx, empty = voxel_query_utils.voxel_query((1, 2, 2), 0.45, 8, xyz_sorted, new_xyz, new_coords, table)
    raw = vq.voxel_query((1, 2, 2), 0.45, 8, xyz_sorted, new_xyz, new_coords, table)
    assert torch.equal(empty, raw[:, 0] == -1) and (idx[empty] == 0).all() and torch.equal(idx[~empty], raw[~empty])
    features = torch.randn(len(xyz_sorted), 5)
    grouper = voxel_query_utils.VoxelQueryAndGrouping((1, 2, 2), 0.45, 8)
    grouped_features, grouped_xyz, mask = grouper(new_coords, xyz_sorted, xyz_cnt, new_xyz, new_cnt, features, table)
    assert grouped_features.shape == (len(new_xyz), 5, 8) and grouped_xyz.shape == (len(new_xyz), 3, 8)
    assert torch.equal(mask, empty)
    keep = ~empty
    assert torch.equal(grouped_features[keep], features[idx[keep].long()].permute(0, 2, 1))
    assert torch.equal(grouped_xyz[keep], xyz_sorted[idx[keep].long()].permute(0, 2, 1))
    starts = torch.tensor([0, int(xyz_cnt[0])])[new_coords[:, 0].long()]
    assert torch.equal(grouped_features[empty][:, :, 0], features[starts[empty]])  # row 0 of the frame
    rows, mask2 = grouper.voxel_group_rows(new_coords, xyz_sorted, xyz_cnt, new_xyz, new_cnt, table)
    assert torch.equal(mask2, empty) and torch.equal(features[rows].permute(0, 2, 1), grouped_features)


# ------------------------------------------------------------------------------- pooling module
def reference_pool(module, xyz, xyz_cnt, new_xyz, new_cnt, new_coords, features, table):
    """NeighborVoxelSAModuleMSG.forward as OpenPCDet writes it: channels-first (1, C, M[, nsample]) tensors
    through the module's own layers, F.max_pool2d."""
    new_coords = new_coords[:, [0, 3, 2, 1]].contiguous()
    outputs = []
    for k, grouper in enumerate(module.groupers):
        features_in = module.mlps_in[k](features.permute(1, 0).unsqueeze(0))
        features_in = features_in.permute(0, 2, 1).contiguous().view(-1, features_in.shape[1])
        grouped_features, grouped_xyz, empty = grouper(new_coords, xyz, xyz_cnt, new_xyz, new_cnt, features_in, table)
        grouped_features = torch.where(empty[:, None, None], 0.0, grouped_features)
        grouped_features = grouped_features.permute(1, 0, 2).unsqueeze(dim=0)
        grouped_xyz = torch.where(empty[:, None, None], 0.0, grouped_xyz - new_xyz.unsqueeze(-1))
        position = module.mlps_pos[k](grouped_xyz.permute(1, 0, 2).unsqueeze(0))
        pooled = F.max_pool2d(F.relu(grouped_features + position), kernel_size=[1, grouper.nsample]).squeeze(-1)
        outputs.append(module.mlps_out[k](pooled).squeeze(0).permute(1, 0))
    return torch.cat(outputs, dim=1)


def pool_inputs(seed=0):
    gen = torch.Generator().manual_seed(seed)
    batch, shape = 2, (4, 16, 16)
    occupied = (torch.rand((batch,) + shape, generator=gen) < 0.2).nonzero().int()  # frame-sorted rows
    xyz = common_utils.get_voxel_centers(occupied[:, 1:], 2, [0.1, 0.1, 0.1], [0.0, 0.0, 0.0, 4.0, 4.0, 1.0])
    table = torch.full((batch,) + shape, -1, dtype=torch.int32)
    table[tuple(occupied.long().t())] = torch.arange(len(occupied), dtype=torch.int32)
    features = torch.randn(len(occupied), 6, generator=gen)
    per_frame = 150
    new_xyz = torch.rand(batch * per_frame, 3, generator=gen) * torch.tensor([3.2, 3.2, 0.8])
    new_xyz[:20] += 10.0  # far from every voxel: empty balls
    frame = torch.arange(batch).repeat_interleave(per_frame)[:, None].float()
    new_coords = torch.cat([frame, (new_xyz / 0.2).floor()], dim=1).int()  # [b, x, y, z] at stride 2
    xyz_cnt = torch.bincount(occupied[:, 0].long(), minlength=batch).int()
    new_cnt = torch.full((batch,), per_frame, dtype=torch.int32)
    return xyz, xyz_cnt, new_xyz, new_cnt, new_coords, features, table


def pool_module(seed=0):
    torch.manual_seed(seed)
    module = voxel_pool_modules.NeighborVoxelSAModuleMSG(query_ranges=[[1, 2, 2], [2, 2, 2]], radii=[0.3, 0.5],
                                                         nsamples=[8, 16], mlps=[[6, 8, 8], [6, 16, 12]])
    with torch.no_grad():
        for name, tensor in module.state_dict().items():
            if name.endswith("running_var"):
                tensor.uniform_(0.5, 1.5)
            elif tensor.is_floating_point():
                tensor.normal_(0, 0.5)
    return module


def test_state_dict_layout_is_openpcdets():
    module = pool_module()
    assert [(k, tuple(v.shape)) for k, v in module.state_dict().items() if "num_batches" not in k][:8] == [
        ("mlps_in.0.0.weight", (8, 6, 1)), ("mlps_in.0.1.weight", (8,)), ("mlps_in.0.1.bias", (8,)),
        ("mlps_in.0.1.running_mean", (8,)), ("mlps_in.0.1.running_var", (8,)),
        ("mlps_in.1.0.weight", (16, 6, 1)), ("mlps_in.1.1.weight", (16,)), ("mlps_in.1.1.bias", (16,))]
    assert ("mlps_pos.1.0.weight", (16, 3, 1, 1)) in [(k, tuple(v.shape)) for k, v in module.state_dict().items()]
    assert ("mlps_out.1.0.weight", (12, 16, 1)) in [(k, tuple(v.shape)) for k, v in module.state_dict().items()]
    with pytest.raises(ValueError, match="one entry per scale"):
        voxel_pool_modules.NeighborVoxelSAModuleMSG(query_ranges=[[1, 1, 1]], radii=[0.3, 0.5], nsamples=[8],
                                                    mlps=[[6, 8, 8]])


@pytest.mark.parametrize("mode", ["eval", "train"])
def test_pooling_equals_openpcdets_channels_first_module_values_and_gradients(mode):
    inputs = pool_inputs()
    ours, theirs = pool_module(), pool_module()
    getattr(ours, mode)(), getattr(theirs, mode)()
    feats_o, feats_t = inputs[5].clone().requires_grad_(), inputs[5].clone().requires_grad_()
    out_o = ours(*inputs[:5], feats_o, inputs[6])
    out_t = reference_pool(theirs, *inputs[:5], feats_t, inputs[6])
    assert out_o.shape == (300, 20)
    torch.testing.assert_close(out_o, out_t, rtol=1e-5, atol=1e-5)
    weights = torch.randn(out_o.shape, generator=torch.Generator().manual_seed(1))
    (out_o * weights).sum().backward()
    (out_t * weights).sum().backward()
    torch.testing.assert_close(feats_o.grad, feats_t.grad, rtol=1e-4, atol=1e-5)
    grads_t = dict(theirs.named_parameters())
    for name, p in ours.named_parameters():
        torch.testing.assert_close(p.grad, grads_t[name].grad, rtol=1e-4, atol=1e-4, msg=name)
    if mode == "train":  # the running statistics moved alike
        for (name, a), (_, b) in zip(ours.state_dict().items(), theirs.state_dict().items()):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6, msg=name)


def test_empty_balls_give_the_batchnorm_shifts_carried_through_the_mlps():
    inputs = pool_inputs()
    module = pool_module().eval()
    with torch.no_grad():
        out = module(*inputs)
    empty_rows = out[:20]  # the centres moved 10 m away
    assert torch.allclose(empty_rows, empty_rows[0].expand_as(empty_rows))
    k = 0  # scale 0 by hand: relu(BN_pos(0)) -> mlps_out
    bn_pos = module.mlps_pos[k][1]
    shift = bn_pos.bias - bn_pos.running_mean * bn_pos.weight / torch.sqrt(bn_pos.running_var + bn_pos.eps)
    with torch.no_grad():
        expected = module.mlps_out[k](torch.relu(shift).view(1, -1, 1))[0, :, 0]
    torch.testing.assert_close(empty_rows[0, :8], expected)
    assert not torch.allclose(out[20:], empty_rows[0].expand(280, -1))


def test_batch_norm_channels_first_matches_the_module_and_its_bookkeeping():
    gen = torch.Generator().manual_seed(0)
    rows = torch.randn(3000, 4, generator=gen) * 0.1 + 50.0  # far from 0: the (rows, C) kernel loses digits
    for make in (nn.BatchNorm1d, nn.BatchNorm2d):
        ours, theirs = make(4).train(), make(4).train()
        x_o, x_t = rows.clone().requires_grad_(), rows.clone().requires_grad_()
        out_o = voxel_pool_modules.batch_norm_channels_first(ours, x_o)
        view = x_t.t().contiguous()[None] if make is nn.BatchNorm1d else x_t.t().contiguous()[None, :, :, None]
        out_t = theirs(view).reshape(4, -1).t() if make is nn.BatchNorm1d else theirs(view)[0, :, :, 0].t()
        torch.testing.assert_close(out_o, out_t)
        g = torch.randn(out_o.shape, generator=gen)
        (out_o * g).sum().backward()
        (out_t * g).sum().backward()
        torch.testing.assert_close(x_o.grad, x_t.grad, rtol=1e-4, atol=1e-5)
        assert int(ours.num_batches_tracked) == 1
        torch.testing.assert_close(ours.running_var, theirs.running_var)


def test_blocked_linear_has_the_gradients_of_linear_and_rounds_less():
    gen = torch.Generator().manual_seed(0)
    rows = torch.randn(10000, 3, generator=gen, dtype=torch.float64) * 0.5  # crosses BLOCK_ROWS
    weight = torch.randn(8, 3, generator=gen, dtype=torch.float64)
    bias = torch.randn(8, generator=gen, dtype=torch.float64)
    grad = torch.randn(10000, 8, generator=gen, dtype=torch.float64) * 1e-3 + 1e-4
    expected = [t.clone().requires_grad_() for t in (rows, weight, bias)]
    got = [t.clone().requires_grad_() for t in (rows, weight, bias)]
    (F.linear(*expected) * grad).sum().backward()
    out = voxel_pool_modules.BlockedLinear.apply(*got)
    torch.testing.assert_close(out, F.linear(rows, weight, bias))
    (out * grad).sum().backward()
    for a, b in zip(got, expected):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-12, atol=1e-14)
    many = torch.randn(400000, 3, generator=gen) * 0.5  # float32 over many rows: closer to the float64 product
    g32 = torch.randn(400000, 8, generator=gen) * 1e-3 + 1e-4
    exact = g32.double().t() @ many.double()
    w32 = weight.float().requires_grad_()
    (voxel_pool_modules.BlockedLinear.apply(many, w32, None) * g32).sum().backward()
    blocked, plain = (w32.grad.double() - exact).norm(), ((g32.t() @ many).double() - exact).norm()
    assert blocked < plain


# ------------------------------------------------------------------------------------------- CUDA
@pytest.mark.cuda
def test_cuda_matches_cpu():
    xyz, new_xyz, new_coords, table = random_scene(seed=5)
    cpu = vq.voxel_query((2, 2, 1), 0.45, 16, xyz, new_xyz, new_coords, table)
    gpu = vq.voxel_query((2, 2, 1), 0.45, 16, xyz.cuda(), new_xyz.cuda(), new_coords.cuda(), table.cuda())
    assert gpu.is_cuda and torch.equal(gpu.cpu(), cpu)
    inputs = pool_inputs()
    module = pool_module().eval()
    with torch.no_grad():
        out_cpu = module(*inputs)
        out_gpu = module.cuda()(*[t.cuda() for t in inputs])
    torch.testing.assert_close(out_gpu.cpu(), out_cpu, rtol=1e-5, atol=1e-5)
