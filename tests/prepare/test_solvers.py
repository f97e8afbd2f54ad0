import numpy as np
from scipy.spatial.transform import Rotation

from hspose.geometry.camera import REAL275
from hspose.prepare.meshes import farthest_point_sampling
from hspose.prepare.solvers import ransac_similarity, solve_pnp, umeyama


def _pose(seed):
    rng = np.random.default_rng(seed)
    return Rotation.random(random_state=seed).as_matrix(), rng.uniform([-0.2, -0.1, 0.5], [0.2, 0.1, 1.0])


def test_umeyama_exact():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(50, 3))
    R, t = _pose(1)
    s, R1, t1 = umeyama(X, 0.3 * X @ R.T + t)
    assert np.isclose(s, 0.3) and np.allclose(R1, R) and np.allclose(t1, t)


def test_ransac_seeded_and_robust_to_outliers():
    rng = np.random.default_rng(2)
    X = rng.uniform(-0.5, 0.5, (400, 3))
    R, t = _pose(3)
    Y = 0.2 * X @ R.T + t
    Y[:120] += rng.uniform(0.2, 0.5, (120, 3)) * rng.choice([-1, 1], (120, 3))  # 30 % gross outliers
    a = ransac_similarity(X, Y, np.random.default_rng(7))
    b = ransac_similarity(X, Y, np.random.default_rng(7))
    assert a is not None and all(np.array_equal(x, y) for x, y in zip(a, b))
    s, R1, t1, ratio = a
    assert abs(s / 0.2 - 1) < 1e-9 and np.allclose(R1, R, atol=1e-9) and abs(ratio - 0.7) < 1e-9


def _project(X, R, t):
    cam = X @ R.T + t
    K = REAL275.as_matrix()
    uv = cam @ K.T
    return uv[:, :2] / uv[:, 2:], K


def test_pnp_general_and_planar():
    rng = np.random.default_rng(4)
    for seed, planar in ((5, False), (6, True)):
        X = rng.uniform(-0.05, 0.05, (300, 3))
        if planar:
            X[:, 2] = 0.0  # one visible face of a box
        R, t = _pose(seed)
        uv, K = _project(X, R, t)
        R1, t1 = solve_pnp(X, uv + rng.normal(scale=0.1, size=uv.shape), K)
        angle = np.degrees(Rotation.from_matrix(R1.T @ R).magnitude())
        assert angle < 0.5 and np.linalg.norm(t1 - t) < 0.003, (planar, angle, t1 - t)


def test_farthest_point_sampling_spreads():
    rng = np.random.default_rng(0)
    points = np.concatenate([rng.normal(scale=0.01, size=(500, 3)), [[1.0, 0, 0], [-1.0, 0, 0]]])
    chosen = farthest_point_sampling(points, 3)
    assert {tuple(p) for p in chosen[1:]} == {(1.0, 0.0, 0.0), (-1.0, 0.0, 0.0)}
