"""The container's surface, sampled once per container, and the clearance of the hand's rigid parts
to it and to the table: what a scoop's ``collision`` reads and what holds the rigid spoon off the
container (``xsim.scoop.pose.spoon_lifts``)."""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from ..backends.base import Simulation

__all__ = ["ContainerSurface", "container_surface", "MOUNT_CLEARANCE_EXACT_M", "mount_clearance"]


class ContainerSurface:
    """The container's surface as an even, seeded sampling of its mesh (~0.85 mm apart, plus the
    vertices) in a KD-tree, with a coarse subset of it (one sample per ``coarse_m`` voxel) in a
    second tree: every sample lies within ``cover`` (about 5 mm) of a coarse point, so a point's
    coarse distance less ``cover`` bounds its distance to the samples from below, and the fine
    tree is searched only for points that could be the nearest, only as far as the nearest
    coarse point (branch and bound). A fine query of far points is slow where many samples are
    almost equally far (the hand above a bowl is almost equally far from its whole rim: about
    10 ms for the mount's 76 points); ``nearest`` with ``exact_within`` answers such points from
    the coarse tree."""

    def __init__(self, points: np.ndarray, coarse_m: float = 4e-3):
        from scipy.spatial import cKDTree

        self.points = np.asarray(points, float)
        self.fine = cKDTree(self.points)
        voxel = np.floor(self.points / coarse_m).astype(np.int64)
        _, first = np.unique(voxel, axis=0, return_index=True)
        self.coarse = cKDTree(self.points[np.sort(first)])
        self.cover = float(self.coarse.query(self.points)[0].max())

    def query(self, x: np.ndarray, distance_upper_bound: float = np.inf):
        """``cKDTree.query`` of the fine samples (k = 1)."""
        return self.fine.query(x, distance_upper_bound=distance_upper_bound)

    def nearest(self, x: np.ndarray, below: float = np.inf, exact_within: float = np.inf) -> float:
        """The smallest distance (m) from the points ``x`` (M, 3) to the samples where it is
        below ``below``; inf where every point is at least that far. Exact where it is below
        ``exact_within``; beyond, the distance to the coarse subset (at most ``cover`` more)."""
        d_coarse, _ = self.coarse.query(x, distance_upper_bound=below + self.cover)
        if d_coarse.min() - self.cover >= exact_within:  # inf too: nothing nearer than below
            return float(d_coarse.min()) if d_coarse.min() < below else np.inf
        # a coarse point is a sample: the nearest coarse distance bounds the answer from above,
        # and only points whose lower bound is under it can hold the answer
        limit = min(below, np.nextafter(d_coarse.min(), np.inf))
        candidates = d_coarse - self.cover < limit
        if not candidates.any():
            return np.inf
        d, _ = self.fine.query(x[candidates], distance_upper_bound=limit)  # strictly below limit, else inf
        return float(d.min())


@lru_cache(maxsize=16)
def container_surface(name: str) -> ContainerSurface:
    """The container's sampled surface (``ContainerSurface``), built once per container."""
    import trimesh

    from ..containers import get_container

    mesh = get_container(name).mesh()
    points, _ = trimesh.sample.sample_surface_even(mesh, int(mesh.area / 0.7e-6), seed=0)
    return ContainerSurface(np.concatenate([points, mesh.vertices]))


# where the mount's clearance is measured exactly (to the sampled surface); beyond it the coarse
# distance stands in (ContainerSurface.nearest: at most about 5 mm over, never under)
MOUNT_CLEARANCE_EXACT_M = 0.020


def mount_clearance(sim: Simulation, below: float = np.inf) -> float:
    """Smallest distance (m) of the hand's rigid parts (``Simulation.mount_points``: the mount's
    vertices on the sheet, the whole of a rigid spoon) to container or table. ``below``: only a
    distance under it is wanted (a running minimum): where every part is at least that far from
    the container the result is the table's distance or inf, found without searching the
    container surface beyond it (a rigid spoon's thousands of points cost a full search each).
    The container's distance is exact below ``MOUNT_CLEARANCE_EXACT_M`` (so a collision, under
    ``ScoopConfig.collision_dist_m``, and a running minimum under it are exact) and at most the
    coarse sampling's ``cover`` (about 5 mm) over beyond it."""
    x = sim.mount_points()
    if not np.isfinite(x).all():
        return float("nan")
    d = container_surface(sim.scene.container).nearest(x, below, exact_within=MOUNT_CLEARANCE_EXACT_M)
    return float(min(d, x[:, 2].min()))
