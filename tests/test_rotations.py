"""model/rotations.py against roma, the library it replaced at run time (roma stays a test
dependency): the same rotations within float rounding, finite gradients at the identity, and
the serving path's conversions batch-invariant."""

import itertools

import pytest
import roma
import torch

from model import rotations as R

TOLERANCE = {torch.float32: 2e-5, torch.float64: 1e-10}


def random_quats(count: int, dtype=torch.float64, seed: int = 0) -> torch.Tensor:
    q = torch.randn(count, 4, generator=torch.Generator().manual_seed(seed), dtype=dtype)
    q = q / q.norm(dim=-1, keepdim=True)
    # rotations of every size, with the identity, half turns and tiny angles among them
    special = torch.tensor([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0], [1.0, 1e-6, 0, 0],
                            [1e-7, 0.6, 0.8, 0]], dtype=dtype)
    return torch.cat([special / special.norm(dim=-1, keepdim=True), q])


FLOAT32_EPS = torch.finfo(torch.float32).eps


def conditioning(x: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (...): 1 / sine of the angle between the two halves of a 6D rotation, at
    least 1: how much Gram-Schmidt amplifies a rounding step."""
    first, second = x[..., :3].double(), x[..., 3:].double()
    sine = torch.linalg.cross(first, second).norm(dim=-1) / (first.norm(dim=-1)
                                                           * second.norm(dim=-1))
    return (1 / sine).clamp(min=1).float()


def same_rotation(q1: torch.Tensor, q2: torch.Tensor, tolerance: float) -> None:
    """q and -q are one rotation."""
    assert torch.minimum((q1 - q2).abs().amax(-1), (q1 + q2).abs().amax(-1)).max() < tolerance


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_quaternion_and_matrix_conversions_agree_with_roma(dtype):
    q = random_quats(2000, dtype)
    tolerance = TOLERANCE[dtype]
    matrices = R.quat_to_matrix(q)
    assert torch.allclose(matrices, roma.unitquat_to_rotmat(R.wxyz_to_xyzw(q)), atol=tolerance)
    back = R.matrix_to_quat(matrices)
    assert (back[:, 0] >= 0).all()
    same_rotation(back, q, 10 * tolerance)
    same_rotation(back, R.xyzw_to_wxyz(roma.rotmat_to_unitquat(matrices)), 10 * tolerance)
    p = random_quats(2000, dtype, seed=1)
    assert torch.allclose(R.quat_mul(p, q), R.xyzw_to_wxyz(roma.quat_product(
        R.wxyz_to_xyzw(p), R.wxyz_to_xyzw(q))), atol=tolerance)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rotation_vectors_agree_with_roma(dtype):
    q = random_quats(2000, dtype)
    tolerance = TOLERANCE[dtype]
    rotvec = R.quat_to_axis_angle(q)
    expected = roma.unitquat_to_rotvec(R.wxyz_to_xyzw(q))
    # a half turn is the same about +axis and -axis: roma and this choose differently
    unambiguous = expected.norm(dim=-1) < torch.pi - 1e-3
    assert torch.allclose(rotvec[unambiguous], expected[unambiguous], atol=20 * tolerance)
    assert rotvec.norm(dim=-1).max() <= torch.pi + 1e-6
    same_rotation(R.axis_angle_to_quat(rotvec), q, 20 * tolerance)
    assert torch.allclose(R.axis_angle_to_matrix(rotvec), roma.rotvec_to_rotmat(rotvec),
                          atol=10 * tolerance)
    matrices = R.quat_to_matrix(q)
    assert torch.allclose(R.matrix_to_axis_angle(matrices)[unambiguous],
                          roma.rotmat_to_rotvec(matrices)[unambiguous], atol=50 * tolerance)
    assert torch.allclose(R.quat_power(q, 0.3)[unambiguous], R.xyzw_to_wxyz(
        roma.rotvec_to_unitquat(0.3 * expected))[unambiguous], atol=20 * tolerance)


def test_geodesic_angles_agree_with_roma_and_stay_precise_near_zero():
    q1, q2 = random_quats(1000), random_quats(1000, seed=2)
    m1, m2 = R.quat_to_matrix(q1), R.quat_to_matrix(q2)
    expected = torch.rad2deg(roma.rotmat_geodesic_distance(m1, m2))
    assert torch.allclose(R.geodesic_deg(m1, m2), expected, atol=1e-8)
    # 1e-4 degrees apart in float32: an arccos of the trace alone gives about 0.03 degrees
    turn = R.axis_angle_to_matrix(torch.tensor([[0.0, 0.0, 1e-4 * torch.pi / 180]]))
    angle = R.geodesic_deg(torch.eye(3)[None], turn)
    assert abs(angle.item() - 1e-4) < 1e-6


@pytest.mark.parametrize("convention", ["".join(p) for p in itertools.product("XYZ", repeat=3)
                                        if p[0] != p[1] and p[1] != p[2]][::2]
                         + ["xyz", "zyx", "zxz", "yxz", "X", "zy"])
def test_euler_angles_agree_with_roma(convention):
    angles = torch.empty(500, len(convention), dtype=torch.float64).uniform_(
        -180, 180, generator=torch.Generator().manual_seed(3))
    expected = roma.euler_to_unitquat(convention, angles, degrees=True)
    same_rotation(R.euler_to_quat(convention, angles), R.xyzw_to_wxyz(expected), 1e-12)


def test_bad_euler_conventions_are_refused():
    with pytest.raises(ValueError, match="one case"):
        R.euler_to_quat("Xyz", torch.zeros(3))
    with pytest.raises(ValueError, match="3 angles expected"):
        R.euler_to_quat("XYZ", torch.zeros(2))


def test_gradients_are_finite_at_the_identity_and_match_roma():
    """The fit starts from the rest pose: zero rotation vectors."""
    for rotvec in (torch.zeros(4, 3, dtype=torch.float64),
                   torch.randn(4, 3, dtype=torch.float64,
                               generator=torch.Generator().manual_seed(4))):
        mine = rotvec.clone().requires_grad_()
        theirs = rotvec.clone().requires_grad_()
        weights = torch.arange(36, dtype=torch.float64).reshape(4, 3, 3)
        (R.axis_angle_to_matrix(mine) * weights).sum().backward()
        (roma.rotvec_to_rotmat(theirs) * weights).sum().backward()
        assert torch.isfinite(mine.grad).all()
        assert torch.allclose(mine.grad, theirs.grad, atol=1e-8)
    x = torch.tensor([[1.0, 0, 0, 0, 1, 0]], requires_grad=True)
    R.sixd_to_matrix(x).sum().backward()
    assert torch.isfinite(x.grad).all()


def test_gram_schmidt_agrees_with_roma_and_gives_rotations():
    x = torch.randn(3000, 6, generator=torch.Generator().manual_seed(5))
    matrices = R.sixd_to_matrix(x)
    expected = roma.special_gramschmidt(x.reshape(-1, 2, 3).transpose(-1, -2))
    assert torch.allclose(matrices, expected, atol=1e-5)
    assert torch.allclose(matrices @ matrices.transpose(-1, -2), torch.eye(3).expand(3000, 3, 3),
                          atol=1e-5)
    assert torch.allclose(torch.linalg.det(matrices), torch.ones(3000), atol=1e-5)
    assert torch.allclose(R.matrix_to_6d(matrices)[:, :3], x[:, :3] / x[:, :3].norm(dim=-1,
                                                                                    keepdim=True))


def test_the_serving_conversions_give_a_row_the_same_bits_in_any_batch():
    x = torch.randn(67, 20, 6, generator=torch.Generator().manual_seed(6))
    whole = R.matrix_to_quat(R.sixd_to_matrix(x))
    for size in (1, 2, 5, 16, 33):
        for start in range(0, 67 - size + 1, size * 3 + 1):
            part = R.matrix_to_quat(R.sixd_to_matrix(x[start:start + size]))
            assert torch.equal(part, whole[start:start + size])
            assert torch.equal(R.quat_to_matrix(part), R.quat_to_matrix(whole)[start:start + size])


def test_the_compiled_kernels_agree_with_the_torch_ops_and_are_taken_without_autograd():
    """Serving (no gradient, float32 on the CPU) takes the kernels; training's autograd the
    torch ops. They agree to float32 rounding (torch's vectorised sqrt is not exact)."""
    x = torch.randn(5000, 20, 6, generator=torch.Generator().manual_seed(7))
    with torch.no_grad():
        assert R._compiled(x)
        fast = R.sixd_to_matrix(x)
        fast_quats = R.matrix_to_quat(fast)
    traced = x.clone().requires_grad_()
    assert not R._compiled(traced) and not R._compiled(x.double())
    slow = R.sixd_to_matrix(traced)
    slow_quats = R.matrix_to_quat(slow)
    assert slow.requires_grad and slow_quats.requires_grad  # the torch ops ran
    # Gram-Schmidt divides by the sine between the two 6D vectors: a rounding step of either
    # path grows by its inverse, so nearly parallel pairs (cosine -0.99998 in 100,000 normal
    # draws) differ by more on a CPU whose SIMD sqrt rounds otherwise.
    bound = 16 * FLOAT32_EPS * conditioning(x)  # (5000, 20); 2.9 seen on 5 seeds here
    assert ((fast - slow.detach()).abs().amax((-2, -1)) <= bound).all()
    well_conditioned = conditioning(x) < 10
    assert torch.allclose(fast[well_conditioned], slow.detach()[well_conditioned], atol=1e-5)
    assert (fast_quats[..., 0] >= 0).all()
    quat_gap = torch.minimum((fast_quats - slow_quats.detach()).abs().amax(-1),
                             (fast_quats + slow_quats.detach()).abs().amax(-1))
    assert (quat_gap <= bound).all()
    # every pivot of Shepperd's method, half turns and the identity among them
    q = random_quats(5000, torch.float32)
    with torch.no_grad():
        same_rotation(R.matrix_to_quat(R.quat_to_matrix(q)), q, 1e-5)
        assert torch.equal(R.matrix_to_quat(torch.eye(3)[None]), torch.tensor([[1.0, 0, 0, 0]]))


def test_float64_kernels_give_the_torch_ops_bits_and_are_taken_without_autograd():
    """The GLB encoder's float64 math (quaternions to matrices, the canonical joints' forward
    kinematics) takes compiled kernels without autograd; they give the bits of the torch ops,
    which training's autograd and float32 still run."""
    from model.rig import canonical_transforms

    generator = torch.Generator().manual_seed(3)
    q = random_quats(635, torch.float64).reshape(64, 10, 4)  # 5 special ones, then 635
    heads = torch.randn(64, 10, 3, dtype=torch.float64, generator=generator)
    parents = [-1, 0, 1, 1, 0, 4, 5, 2, 7, 3]
    assert R.compiled64(q, heads)
    traced = heads.clone().requires_grad_()
    assert not R.compiled64(traced) and not R.compiled64(q.float())
    rotations = R.quat_to_matrix(q)
    w, x, y, z = q.unbind(-1)
    torch_rotations = R._matrix(
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))
    assert torch.equal(rotations, torch_rotations)
    world, shift = canonical_transforms(heads, rotations, parents)
    torch_world, torch_shift = canonical_transforms(traced, rotations, parents)
    assert torch_shift.requires_grad  # the torch ops ran
    assert torch.allclose(world, torch_world, rtol=0, atol=1e-14)
    assert torch.allclose(shift, torch_shift.detach(), rtol=0, atol=1e-14)
    # a joint's world rotation is its parent's times its own; a rest pose leaves points alone
    assert torch.allclose(world[:, 6], world[:, 5] @ rotations[:, 6], atol=1e-14)
    rest_world, rest_shift = canonical_transforms(heads, torch.eye(3, dtype=torch.float64)
                                                  .expand(64, 10, 3, 3), parents)
    assert torch.equal(rest_world, torch.eye(3, dtype=torch.float64).expand(64, 10, 3, 3))
    assert rest_shift.abs().max() < 1e-15
