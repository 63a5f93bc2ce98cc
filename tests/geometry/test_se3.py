import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from vihe.geometry import se3

RNG = np.random.default_rng(0)


def random_quats(n):
    return Rotation.random(n, random_state=1).as_quat()  # xyzw


def gimbal_quats():
    """Rotations at and near pitch = +-90 degrees, where roll and yaw coincide."""
    eulers = []
    for pitch in (90.0, -90.0, 89.999, -89.999, 89.9, -89.9, 87.5, -87.5):
        for roll, yaw in ((0, 0), (30, -40), (-170, 120), (179, 179)):
            eulers.append((roll, pitch, yaw))
    return Rotation.from_euler("xyz", eulers, degrees=True).as_quat()


def assert_same_rotation(qa, qb, atol=1e-5):
    angle = (Rotation.from_quat(qa).inv() * Rotation.from_quat(qb)).magnitude()
    assert np.max(angle) < atol, np.max(angle)


def test_quat_to_matrix_matches_scipy():
    q = random_quats(500)
    np.testing.assert_allclose(
        se3.quat_to_matrix(torch.tensor(q)).numpy(), Rotation.from_quat(q).as_matrix(), atol=1e-12
    )


def test_matrix_to_quat_matches_scipy_and_is_sign_normalised():
    q = np.concatenate([random_quats(500), gimbal_quats(), [[0, 0, 0, 1], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]])
    R = Rotation.from_quat(q).as_matrix()
    ours = se3.matrix_to_quat(torch.tensor(R)).numpy()
    ref = Rotation.from_matrix(R).as_quat()
    ref = np.where(ref[:, 3:] < 0, -ref, ref)
    np.testing.assert_allclose(ours[np.abs(ref[:, 3]) > 1e-9], ref[np.abs(ref[:, 3]) > 1e-9], atol=1e-9)
    assert (ours[:, 3] >= 0).all()
    assert_same_rotation(ours, q, atol=1e-9)


def test_quat_normalize_sign_and_norm():
    q = torch.tensor([[0.0, 0.0, 0.0, -2.0], [0.0, -1.0, 0.0, 0.0], [1.0, 2.0, 3.0, -4.0]])
    n = se3.quat_normalize(q)
    torch.testing.assert_close(n.norm(dim=-1), torch.ones(3))
    torch.testing.assert_close(n[0], torch.tensor([0.0, 0.0, 0.0, 1.0]))
    torch.testing.assert_close(n[1], torch.tensor([0.0, 1.0, 0.0, 0.0]))
    assert n[2, 3] > 0
    with pytest.raises(ValueError, match="zero-norm"):
        se3.quat_normalize(torch.zeros(1, 4))


def test_quat_multiply_and_apply_match_scipy():
    a, b = random_quats(100), Rotation.random(100, random_state=2).as_quat()
    prod = se3.quat_multiply(torch.tensor(a), torch.tensor(b)).numpy()
    assert_same_rotation(prod, (Rotation.from_quat(a) * Rotation.from_quat(b)).as_quat(), atol=1e-9)
    v = RNG.normal(size=(100, 3))
    np.testing.assert_allclose(
        se3.quat_apply(torch.tensor(a), torch.tensor(v)).numpy(), Rotation.from_quat(a).apply(v), atol=1e-12
    )


def test_euler_both_ways_match_scipy():
    q = random_quats(1000)
    ours = se3.quat_to_euler(torch.tensor(q)).numpy()
    np.testing.assert_allclose(ours, Rotation.from_quat(q).as_euler("xyz"), atol=1e-9)
    np.testing.assert_allclose(
        se3.euler_to_matrix(torch.tensor(ours)).numpy(), Rotation.from_euler("xyz", ours).as_matrix(), atol=1e-12
    )


def test_euler_at_gimbal_lock_reconstructs_rotation():
    q = gimbal_quats()
    euler = se3.quat_to_euler(torch.tensor(q))
    assert torch.isfinite(euler).all()
    assert (euler[:, 1].abs() <= np.pi / 2 + 1e-12).all()
    assert_same_rotation(se3.euler_to_quat(euler).numpy(), q, atol=1e-7)


def rvt_quaternion_to_discrete_euler(q, resolution):
    """RVT's ``quaternion_to_discrete_euler`` with its ``sensitive_gimble_fix``: pitch within 1
    degree of +-90 is set to +-90 and the angles recomputed (scipy then gives yaw 0)."""
    import warnings

    euler = Rotation.from_quat(q).as_euler("xyz", degrees=True)
    if 89 < abs(euler[1]) < 91:
        euler[1] = np.sign(euler[1]) * 90
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # scipy's gimbal-lock warning
            euler = Rotation.from_euler("xyz", euler, degrees=True).as_euler("xyz", degrees=True)
    disc = np.around((euler + 180) / resolution).astype(int)
    disc[disc == int(360 / resolution)] = 0
    return disc


def near_lock_quats(n=300):
    pitch = RNG.uniform(89.0, 90.0, n) * RNG.choice([-1, 1], n)
    euler = np.stack((RNG.uniform(-180, 180, n), pitch, RNG.uniform(-180, 180, n)), -1)
    return Rotation.from_euler("xyz", euler, degrees=True).as_quat()


def test_rotation_bins_match_rvt():
    q = np.concatenate([random_quats(2000), near_lock_quats()])
    ours = se3.quat_to_bins(torch.tensor(q), 5.0).numpy()
    ref = np.stack([rvt_quaternion_to_discrete_euler(x, 5.0) for x in q])
    assert (ours == ref).mean() > 0.999  # only exact .5 rounding ties may differ
    # By hand, bin = round((deg + 180) / 5) mod 72: negatives count up from bin 0 at -180, and
    # +180 (and anything rounding up to it, 179) wraps around to bin 0.
    by_hand = {
        (0.0, 0.0, 0.0): (36, 36, 36),
        (10.0, -20.0, 30.0): (38, 32, 42),
        (-90.0, 45.0, -2.6): (18, 45, 35),
        (179.0, 0.0, -177.4): (0, 36, 1),
        (177.4, -60.0, 180.0): (71, 24, 0),
    }
    euler = np.array(list(by_hand))
    bins = se3.quat_to_bins(torch.tensor(Rotation.from_euler("xyz", euler, degrees=True).as_quat()), 5.0)
    assert bins.tolist() == [list(b) for b in by_hand.values()]


def test_gimbal_snap_near_the_lock():
    q = near_lock_quats()
    R = torch.tensor(Rotation.from_quat(q).as_matrix())
    euler = se3.matrix_to_euler(R, snap_deg=1.0)
    # Snapped onto the lock: pitch exactly +-90, yaw 0, and the rotation within the 1 degree moved.
    torch.testing.assert_close(euler[:, 1].abs(), torch.full((len(q),), np.pi / 2, dtype=torch.float64))
    assert (euler[:, 2] == 0).all()
    assert np.degrees(se3.rotation_angle(R, se3.euler_to_matrix(euler)).max()) <= 1.0 + 1e-6
    # Two poses 0.4 degrees apart across the lock region get the same classes (without the snap
    # roll and yaw can be tens of bins apart).
    a = Rotation.from_euler("xyz", [30, 89.4, 50], degrees=True)
    b = a * Rotation.from_euler("xyz", [0, 0.4, 0], degrees=True)
    bins = se3.quat_to_bins(torch.tensor(np.stack([a.as_quat(), b.as_quat()])))
    assert (bins[0] == bins[1]).all()
    unsnapped = se3.euler_to_bins(se3.matrix_to_euler(torch.tensor(np.stack([a.as_matrix(), b.as_matrix()]))))
    assert (unsnapped[0] != unsnapped[1]).any()
    # Outside the snap zone nothing changes.
    far = Rotation.from_euler("xyz", [30, 88.0, 50], degrees=True).as_matrix()
    torch.testing.assert_close(se3.matrix_to_euler(torch.tensor(far), 1.0), se3.matrix_to_euler(torch.tensor(far)))


def test_bins_round_trip_within_bin_error():
    q = np.concatenate([random_quats(2000), gimbal_quats()])
    back = se3.bins_to_quat(se3.quat_to_bins(torch.tensor(q))).double().numpy()
    angle = (Rotation.from_quat(back).inv() * Rotation.from_quat(q)).magnitude()
    # Each of three angles is off by at most half a bin (2.5 deg): at most 7.5 deg together.
    assert np.degrees(angle).max() <= 7.5 + 1e-6
    ref = Rotation.from_euler("xyz", se3.quat_to_bins(torch.tensor(q)).numpy() * 5.0 - 180, degrees=True).as_quat()
    assert_same_rotation(back, ref, atol=1e-5)


def test_bins_of_known_angles():
    assert se3.euler_to_bins(torch.tensor([[-np.pi, 0.0, np.pi]])).tolist() == [[0, 36, 0]]
    assert se3.euler_to_bins(torch.deg2rad(torch.tensor([[2.4, 2.6, -90.0]]))).tolist() == [[36, 37, 18]]
    torch.testing.assert_close(se3.bins_to_euler(torch.tensor([[36, 54, 0]])), torch.tensor([[0.0, np.pi / 2, -np.pi]]))
    with pytest.raises(ValueError, match="divide"):
        se3.bins_per_axis(7.0)


def test_pose_compose_invert_and_transform():
    q1, q2 = random_quats(50), Rotation.random(50, random_state=5).as_quat()
    p1 = torch.tensor(np.concatenate([RNG.normal(size=(50, 3)), q1], -1))
    p2 = torch.tensor(np.concatenate([RNG.normal(size=(50, 3)), q2], -1))
    T1, T2 = se3.pose_to_matrix(p1), se3.pose_to_matrix(p2)
    np.testing.assert_allclose(se3.pose_to_matrix(se3.compose_poses(p1, p2)).numpy(), (T1 @ T2).numpy(), atol=1e-12)
    np.testing.assert_allclose(se3.pose_to_matrix(se3.invert_pose(p1)).numpy(), np.linalg.inv(T1.numpy()), atol=1e-12)
    np.testing.assert_allclose(se3.invert_transform(T1).numpy(), np.linalg.inv(T1.numpy()), atol=1e-12)
    pts = torch.tensor(RNG.normal(size=(50, 10, 3)))
    ref = (
        Rotation.from_quat(q1[:, None].repeat(10, 1).reshape(-1, 4))
        .apply(pts.reshape(-1, 3).numpy())
        .reshape(50, 10, 3)
    )
    np.testing.assert_allclose(se3.transform_points(T1, pts).numpy(), ref + p1[:, None, :3].numpy(), atol=1e-12)
    np.testing.assert_allclose(se3.matrix_to_pose(T1).numpy()[:, :3], p1[:, :3].numpy())
    assert_same_rotation(se3.matrix_to_pose(T1).numpy()[:, 3:], q1, atol=1e-9)


def test_angles_between_rotations():
    q1, q2 = random_quats(100), Rotation.random(100, random_state=9).as_quat()
    ref = (Rotation.from_quat(q1).inv() * Rotation.from_quat(q2)).magnitude()
    np.testing.assert_allclose(se3.quat_angle(torch.tensor(q1), torch.tensor(q2)).numpy(), ref, atol=1e-6)
    R1, R2 = se3.quat_to_matrix(torch.tensor(q1)), se3.quat_to_matrix(torch.tensor(q2))
    np.testing.assert_allclose(se3.rotation_angle(R1, R2).numpy(), ref, atol=1e-6)


def test_shape_errors_name_the_argument():
    with pytest.raises(se3.ShapeError, match="pose"):
        se3.pose_to_matrix(torch.zeros(3, 6))
    with pytest.raises(se3.ShapeError, match="quaternion"):
        se3.quat_to_matrix(torch.zeros(3))


def test_slerp_against_scipy():
    from scipy.spatial.transform import Slerp

    rng = np.random.default_rng(7)
    for _ in range(20):
        pair = Rotation.random(2, random_state=rng)
        q0, q1 = pair.as_quat()
        q1 = -q1 if rng.random() < 0.5 else q1  # either sign of the same rotation: the short arc
        for t in (0.0, 0.3, 0.5, 1.0):
            ours = se3.quat_slerp(torch.tensor(q0), torch.tensor(q1), t).numpy()
            ref = Slerp([0, 1], pair)([t]).as_quat()[0]
            ref = ref if ref[3] >= 0 else -ref
            np.testing.assert_allclose(ours, ref, atol=1e-9)
    q = torch.tensor([0.0, 0.0, np.sin(1e-4), np.cos(1e-4)], dtype=torch.float64)  # nearly equal ends
    mid = se3.quat_slerp(torch.tensor([0, 0, 0, 1.0], dtype=torch.float64), q, 0.5)
    assert abs(float(mid.norm()) - 1) < 1e-12 and abs(float(mid[2]) - np.sin(0.5e-4)) < 1e-9


def test_quaternion_orders_for_sapien():
    q = np.array([0.1, -0.2, 0.3, -0.9])
    wxyz = se3.xyzw_to_wxyz(q)
    np.testing.assert_array_equal(wxyz, [-0.9, 0.1, -0.2, 0.3])
    np.testing.assert_array_equal(se3.wxyz_to_xyzw(wxyz, sign_normalise=False), q)
    np.testing.assert_array_equal(se3.wxyz_to_xyzw(wxyz), -q)  # w >= 0
    t = se3.wxyz_to_xyzw(torch.tensor(wxyz))
    assert torch.is_tensor(t) and t.tolist() == (-q).tolist()


def test_bins_circular_mean_is_the_expected_angle_of_the_classes():
    n = se3.bins_per_axis(5.0)
    centre = lambda b: np.deg2rad(b * 5.0 - 180.0)
    logits = torch.full((4, 3, n), -30.0)
    logits[0, :, 40] = 10.0  # one sure class: its centre
    logits[1, :, 35:38] = torch.tensor([1.0, 3.0, 1.0])  # broad and symmetric about 36: 36's centre
    logits[2, :, 10:12] = 2.0  # two equal classes: between them
    logits[3, :, [0, 71]] = 2.0  # across the +-180 wrap: at 180, not at 0
    mean = se3.bins_circular_mean(logits).double()

    def expect(angle):
        return torch.full((3,), angle, dtype=torch.float64)

    torch.testing.assert_close(mean[0], expect(centre(40)), atol=1e-6, rtol=0)
    torch.testing.assert_close(mean[1], expect(centre(36)), atol=1e-6, rtol=0)
    torch.testing.assert_close(mean[2], expect((centre(10) + centre(11)) / 2), atol=1e-6, rtol=0)
    assert torch.allclose(mean[3].abs(), expect(np.deg2rad(177.5)), atol=1e-5)
    # the broad symmetric case: the argmax is the same class
    assert torch.allclose(se3.bins_to_euler(logits[1].argmax(-1)).double(), mean[1], atol=1e-6)
    with pytest.raises(se3.ShapeError, match="expected 72 classes"):
        se3.bins_circular_mean(torch.zeros(3, 36))


def test_span_bins_cover_a_narrow_range_finely_and_the_full_circle_as_before():
    g = torch.Generator().manual_seed(0)
    angles = (torch.rand(200, 3, generator=g, dtype=torch.float64) * 2 - 1) * np.deg2rad(44.0)
    bins = se3.span_bins(angles, 72, 90.0)
    back = se3.span_bins_to_euler(bins, 72, 90.0).double()
    assert (back - angles).abs().max() <= np.deg2rad(90.0 / 72 / 2) + 1e-9  # within half a 1.25-degree class
    zero = se3.span_bins(torch.zeros(1, 3), 72, 90.0)
    assert zero.tolist() == [[36, 36, 36]]  # "no correction" is a class centre
    far = se3.span_bins(torch.tensor([[np.deg2rad(80.0), np.deg2rad(-80.0), 0.0]]), 72, 90.0)
    assert far.tolist() == [[71, 0, 36]]  # beyond the span: the edge classes
    full = (torch.rand(50, 3, generator=g, dtype=torch.float64) * 2 - 1) * np.pi
    assert torch.equal(se3.span_bins(full, 72, 360.0), se3.euler_to_bins(full))
    assert torch.equal(se3.span_bins_to_euler(bins, 72, 360.0), se3.bins_to_euler(bins))
    logits = torch.full((2, 3, 72), -30.0)
    logits[0, :, 40] = 10.0
    logits[1, :, 10:12] = 2.0
    mean = se3.span_bins_mean(logits, 90.0).double()
    centre = lambda b: np.deg2rad(b * 1.25 - 45.0)
    torch.testing.assert_close(mean[0], torch.full((3,), centre(40), dtype=torch.float64), atol=1e-6, rtol=0)
    expected = torch.full((3,), (centre(10) + centre(11)) / 2, dtype=torch.float64)
    torch.testing.assert_close(mean[1], expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(se3.span_bins_mean(logits, 360.0), se3.bins_circular_mean(logits))


@pytest.mark.parametrize("span", [360.0, 90.0])
def test_soft_rotation_targets_peak_at_the_class_and_wrap_round_the_circle(span):
    """Soft targets sum to 1 per axis, peak at :func:`span_bins`' class, fall off with the class
    centres' distance, wrap across +-180 degrees on the full circle, and become one-hot as the
    std shrinks."""
    g = torch.Generator().manual_seed(0)
    angles = torch.deg2rad((torch.rand(50, 3, generator=g, dtype=torch.float64) * 2 - 1) * (span / 2 - 3))
    soft = se3.span_bins_soft(angles, 72, span, 5.0)
    assert soft.shape == (50, 3, 72)
    torch.testing.assert_close(soft.sum(-1), torch.ones(50, 3))
    torch.testing.assert_close(soft.argmax(-1), se3.span_bins(angles, 72, span))
    width = span / 72  # near class centres, a std far under the class width is one-hot
    near = se3.span_bins_to_euler(se3.span_bins(angles, 72, span), 72, span).double()
    near = near + torch.deg2rad((torch.rand(50, 3, generator=g, dtype=torch.float64) * 2 - 1) * width / 4)
    sharp = se3.span_bins_soft(near, 72, span, width / 20)
    torch.testing.assert_close(sharp.argmax(-1), se3.span_bins(near, 72, span))
    assert sharp.max(-1).values.min() > 0.999
    if span == 360.0:
        edge = se3.span_bins_soft(torch.tensor([[np.deg2rad(179.0), 0.0, 0.0]]), 72, span, 5.0)[0, 0]
        assert edge[0] > 0.1 and edge[-1] > 0.1, "the classes either side of +-180 share the mass"
