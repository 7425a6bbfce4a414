"""The ``"open3d"`` backend: ``open3d.t.geometry.RaycastingScene`` (Embree inside).

References
----------
.. [1] Q.-Y. Zhou, J. Park and V. Koltun, "Open3D: a modern library for 3D data processing,"
   arXiv:1801.09847 (2018).
"""

from __future__ import annotations

import numpy as np

from sim.raycast.base import RayCaster

__all__ = ["Open3dCaster"]


class Open3dCaster(RayCaster):
    """Ray caster on ``open3d.t.geometry.RaycastingScene`` (CPU).

    Parameters
    ----------
    vertices_local, faces, origin_body_m, n_threads, chunk_rays
        See :class:`RayCaster`.
    """

    backend = "open3d"

    def _load(self) -> None:
        try:
            import open3d as o3d
        except ImportError as exc:  # pragma: no cover - dependency is installed
            raise ImportError("backend 'open3d' needs the open3d (or open3d-cpu) package") from exc
        self._o3c = o3d.core
        self._scene = o3d.t.geometry.RaycastingScene(nthreads=self.n_threads)
        self._faces_u32 = self.faces.astype(np.uint32)
        self._scene.add_triangles(
            o3d.core.Tensor.from_numpy(self.vertices_local),
            o3d.core.Tensor.from_numpy(self._faces_u32),
        )

    def _commit(self) -> None:
        c = self.vertices_local.astype(np.float64).mean(axis=0)
        ray = np.array([[c[0], c[1], c[2] + 1.0, 0.0, 0.0, -1.0]], dtype=np.float32)
        self._scene.cast_rays(self._o3c.Tensor.from_numpy(ray), nthreads=self.n_threads)

    def _cast_f32(self, org, dirs, tfar):
        rays = np.ascontiguousarray(np.concatenate([org, dirs], axis=1), dtype=np.float32)
        res = self._scene.cast_rays(self._o3c.Tensor.from_numpy(rays), nthreads=self.n_threads)
        # copies: no numpy view keeps open3d's tensor memory alive after this call (one left at
        # exit, e.g. in a cycle the interpreter never collects, makes open3d's leak check end
        # the process with exit code 1)
        t = res["t_hit"].numpy().copy()
        prim = res["primitive_ids"].numpy().astype(np.int32)  # uint32 (invalid id: 2**32 - 1)
        # no per-ray tfar in open3d: apply it here (tfar < 0 marks rays that miss the box)
        prim[~(t <= tfar) | (prim >= self.n_faces) | (prim < 0)] = -1
        return t, prim
