"""A tiny synthetic 'real scan' for the scan-pair and training tests (no shared data)."""
import numpy as np


def synthetic_room(rng: np.random.Generator, spacing_m: float = 0.02) -> np.ndarray:
    """(N, 3) points on a 4 x 3 x 2.5 m room shell with two boxes and a pillar inside."""
    def plane(origin, u, v, size_u, size_v):
        a, b = np.meshgrid(np.arange(0, size_u, spacing_m), np.arange(0, size_v, spacing_m))
        return origin + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v

    ex, ey, ez = np.eye(3)
    parts = [plane(np.zeros(3), ex, ey, 4.0, 3.0), plane(np.zeros(3), ex, ez, 4.0, 2.5),
             plane(np.zeros(3), ey, ez, 3.0, 2.5), plane(np.array([4.0, 0, 0]), ey, ez, 3.0,
                                                          2.5)]
    for corner, size in (((1.0, 1.0, 0.0), (0.6, 0.4, 0.8)), ((2.5, 2.0, 0.0), (0.5, 0.7, 1.2))):
        c, (sx, sy, sz) = np.array(corner), size
        parts += [plane(c, ex, ez, sx, sz), plane(c, ey, ez, sy, sz),
                  plane(c + sz * ez, ex, ey, sx, sy), plane(c + sy * ey, ex, ez, sx, sz),
                  plane(c + sx * ex, ey, ez, sy, sz)]
    angle = np.arange(0, 2 * np.pi, spacing_m / 0.15)
    height = np.arange(0, 2.5, spacing_m)
    a, h = np.meshgrid(angle, height)
    parts.append(np.c_[3.2 + 0.15 * np.cos(a.ravel()), 0.8 + 0.15 * np.sin(a.ravel()),
                       h.ravel()])
    points = np.concatenate(parts)
    return points + rng.normal(0.0, 0.002, points.shape)
