"""Synthetic rig scenes for the structure and ground-plane tests: a street seen by a roof
LiDAR and a tilted side one."""
import numpy as np

from vrhcf_core.transforms import apply_transform, inverse_transform, rotation_angle_deg


def rotation(axis, angle_deg):
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    a = np.radians(angle_deg)
    return np.eye(3) + np.sin(a) * K + (1.0 - np.cos(a)) * K @ K


def make_T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def street(rng, count, *, noise_m=0.01):
    """(count, 3) a street in the roof sensor's frame (z up, the ground 1.8 m below it): road,
    two facades, a cross wall and poles, sampled at random with Gaussian noise."""
    share = rng.choice(4, count, p=[0.55, 0.25, 0.1, 0.1])
    points = np.empty((count, 3))
    n = (share == 0).sum()
    points[share == 0] = np.column_stack([rng.uniform(-20, 20, n), rng.uniform(-8, 8, n),
                                          np.full(n, -1.8)])
    n = (share == 1).sum()
    points[share == 1] = np.column_stack([rng.uniform(-20, 20, n),
                                          rng.choice([-8.0, 8.0], n), rng.uniform(-1.8, 6, n)])
    n = (share == 2).sum()
    points[share == 2] = np.column_stack([np.full(n, 15.0), rng.uniform(-8, 8, n),
                                          rng.uniform(-1.8, 4, n)])
    n = (share == 3).sum()
    centres = np.array([[-10.0, 5.0], [3.0, -6.0], [9.0, 4.0], [-4.0, -5.0]])
    pick = centres[rng.integers(4, size=n)]
    angle = rng.uniform(0, 2 * np.pi, n)
    points[share == 3] = np.column_stack([pick[:, 0] + 0.15 * np.cos(angle),
                                          pick[:, 1] + 0.15 * np.sin(angle),
                                          rng.uniform(-1.8, 3, n)])
    return points + rng.normal(0.0, noise_m, points.shape)


# the side sensor: 0.8 m beside and 0.5 m below the roof one, tilted 45 deg sideways
T_ROOF_SIDE = make_T(rotation([1, 0, 0], 45.0), [0.5, 0.8, -0.5])
T_SIDE_ROOF = inverse_transform(T_ROOF_SIDE)


def rig(rng):
    source = street(rng, 30_000)  # the roof scan, its own frame
    target = apply_transform(street(rng, 8_000), T_SIDE_ROOF)  # another sampling, side frame
    return source, target


def errors(T, T_true):
    delta = inverse_transform(T_true) @ T
    return rotation_angle_deg(delta[:3, :3]), np.linalg.norm(T[:3, 3] - T_true[:3, 3])


def grid_street(spacing_m=0.4):
    """(N, 3) a ground 1.8 m below the roof sensor, two facades and a row of posts."""
    g = np.arange(-30.0, 30.0, spacing_m)
    a, b = np.meshgrid(g, g)
    parts = [np.c_[a.ravel(), b.ravel(), np.full(a.size, -1.8)]]
    h = np.arange(-1.8, 6.0, spacing_m)
    for y in (-9.0, 11.0):
        u, v = np.meshgrid(g, h)
        parts.append(np.c_[u.ravel(), np.full(u.size, y), v.ravel()])
    for x in np.arange(-25.0, 25.0, 7.0):
        angle = np.arange(0.0, 2.0 * np.pi, 0.3)
        u, v = np.meshgrid(angle, h)
        parts.append(np.c_[x + 0.2 * np.cos(u.ravel()), 6.0 + 0.2 * np.sin(u.ravel()),
                           v.ravel()])
    return np.concatenate(parts)
