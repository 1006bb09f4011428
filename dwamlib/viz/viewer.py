"""A viser 3D viewer of the simulator: robot, target, carrier, props and camera frusta.

``SimViewer(model)`` serves the scene on localhost; ``update(data)`` moves every body to the
state in ``data``. ``follow(env)`` draws a live environment after each step, ``replay(episode)``
plays a recorded episode back from its stored simulator states. Robot meshes are the visual meshes
(geom group 2), scene geoms group 0; collision meshes are not drawn.
"""

from __future__ import annotations

import time

import mujoco
import numpy as np

_PRIMITIVES = {
    int(t)
    for t in (
        mujoco.mjtGeom.mjGEOM_BOX,
        mujoco.mjtGeom.mjGEOM_SPHERE,
        mujoco.mjtGeom.mjGEOM_CYLINDER,
        mujoco.mjtGeom.mjGEOM_CAPSULE,
        mujoco.mjtGeom.mjGEOM_ELLIPSOID,
        mujoco.mjtGeom.mjGEOM_MESH,
    )
}


def _geom_mesh(model: mujoco.MjModel, g: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices and faces of geom g in its own frame, or None if it is not drawable."""
    import trimesh

    t = int(model.geom_type[g])
    size = model.geom_size[g]
    if t == mujoco.mjtGeom.mjGEOM_MESH:
        m = model.geom_dataid[g]
        va, vn = model.mesh_vertadr[m], model.mesh_vertnum[m]
        fa, fn = model.mesh_faceadr[m], model.mesh_facenum[m]
        return model.mesh_vert[va : va + vn].copy(), model.mesh_face[fa : fa + fn].copy()
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        tm = trimesh.creation.box(extents=2 * size)
    elif t == mujoco.mjtGeom.mjGEOM_SPHERE:
        tm = trimesh.creation.icosphere(subdivisions=2, radius=size[0])
    elif t == mujoco.mjtGeom.mjGEOM_CYLINDER:
        tm = trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=24)
    elif t == mujoco.mjtGeom.mjGEOM_CAPSULE:
        tm = trimesh.creation.capsule(radius=size[0], height=2 * size[1])
    elif t == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        tm = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        tm.apply_scale(size)
    else:
        return None
    return np.asarray(tm.vertices, np.float32), np.asarray(tm.faces, np.int32)


def _quat(mat: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(mat, float).reshape(-1))
    return q


# MuJoCo cameras look along their -z axis with +y up; viser frusta look along +z with -y up
_CAM_FLIP = np.array([0.0, 1.0, 0.0, 0.0])


class SimViewer:
    """Serve a MuJoCo scene with viser on ``host:port`` (localhost by default)."""

    def __init__(
        self,
        model: mujoco.MjModel,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        groups: tuple[int, ...] = (0, 2),
    ):
        import viser

        self.model = model
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.port = self.server.get_port()
        self.nodes: dict[int, object] = {}
        self.frusta: dict[int, object] = {}
        for g in range(model.ngeom):
            if model.geom_group[g] not in groups or model.geom_rgba[g, 3] == 0:
                continue
            if int(model.geom_type[g]) not in _PRIMITIVES:
                continue
            mesh = _geom_mesh(model, g)
            if mesh is None:
                continue
            rgba = model.geom_rgba[g]
            if model.geom_matid[g] >= 0:
                rgba = model.mat_rgba[model.geom_matid[g]]
            name = model.geom(g).name or f"geom{g}"
            body = model.body(model.geom_bodyid[g]).name or "world"
            self.nodes[g] = self.server.scene.add_mesh_simple(
                f"/world/{body}/{name}",
                mesh[0],
                mesh[1],
                color=tuple(int(255 * c) for c in rgba[:3]),
                opacity=float(rgba[3]) or None,
            )
        for c in range(model.ncam):
            fov = np.deg2rad(model.cam_fovy[c])
            self.frusta[c] = self.server.scene.add_camera_frustum(
                f"/cameras/{model.camera(c).name}",
                fov=float(fov),
                aspect=1.0,
                scale=0.08,
                color=(240, 120, 30),
            )
        self.server.scene.add_grid("/grid", width=2.0, height=2.0, position=(0.4, 0.0, -0.001))

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def node_names(self) -> list[str]:
        return [h.name for h in self.nodes.values()] + [h.name for h in self.frusta.values()]

    def update(self, data: mujoco.MjData) -> None:
        """Move every drawn geom and camera to the state in ``data``."""
        with self.server.atomic():
            for g, h in self.nodes.items():
                h.position = tuple(data.geom_xpos[g])
                h.wxyz = tuple(_quat(data.geom_xmat[g]))
            for c, h in self.frusta.items():
                q = np.zeros(4)
                mujoco.mju_mulQuat(q, _quat(data.cam_xmat[c]), _CAM_FLIP)
                h.position = tuple(data.cam_xpos[c])
                h.wxyz = tuple(q)

    def follow(self, env) -> None:
        """Draw ``env``'s current state (call after each step)."""
        self.update(env.data)

    def replay(self, qpos: np.ndarray, *, fps: float = 20.0, loops: int = 1) -> None:
        """Play stored simulator states (T, nq) back at ``fps``."""
        data = mujoco.MjData(self.model)
        for _ in range(loops):
            for q in qpos:
                data.qpos[:] = q
                mujoco.mj_kinematics(self.model, data)
                mujoco.mj_camlight(self.model, data)
                self.update(data)
                time.sleep(1.0 / fps)

    def stop(self) -> None:
        self.server.stop()
