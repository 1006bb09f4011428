"""A viser 3D viewer of the simulator: robot, target, carrier, props and camera frusta.

``SimViewer(model)`` serves the scene on localhost; ``update(data)`` moves every body to the
state in ``data``. ``follow(env)`` draws a live environment after each step, ``replay(episode)``
plays a recorded episode back from its stored simulator states. Robot meshes are the visual meshes
(geom group 2), scene geoms group 0; collision meshes are not drawn.

For deployment (``python -m dwamlib deploy --viewer``) the viewer also draws the predicted action
chunk as the end-effector path it commands (``show_chunk``), the queue and latency state
(``show_status``) and the flow-history thumbnails the policy saw (``show_flow``).
"""

from __future__ import annotations

import time

import mujoco
import numpy as np

from dwamlib.sim.robot import GRIP_SITE, joint_ids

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

    # deployment overlays -------------------------------------------------------------------
    def chunk_path(self, qpos: np.ndarray, q_chunk: np.ndarray) -> np.ndarray:
        """Grip-site positions (H, 3) reached by the joint targets of a chunk (H, >= 7), by
        forward kinematics from the simulator state ``qpos``."""

        if not hasattr(self, "_fk"):
            self._fk = mujoco.MjData(self.model)
            self._qadr = joint_ids(self.model)[0]
            self._site = self.model.site(GRIP_SITE).id
        d = self._fk
        out = np.zeros((len(q_chunk), 3))
        for i, q in enumerate(np.asarray(q_chunk)):
            d.qpos[:] = qpos
            d.qpos[self._qadr] = q[:7]
            mujoco.mj_kinematics(self.model, d)
            out[i] = d.site_xpos[self._site]
        return out

    def show_chunk(self, qpos: np.ndarray, q_chunk: np.ndarray, executed: int = 0) -> np.ndarray:
        """Draw a chunk as its end-effector path: the part still to run in green, the part
        already executed (the first ``executed`` actions) in grey. Returns the path."""
        path = self.chunk_path(qpos, q_chunk)
        scene = self.server.scene
        todo, done = path[executed:], path[: executed + 1]
        if len(todo) >= 2:
            self.chunk_node = scene.add_spline_catmull_rom(
                "/plan/chunk", points=todo, thickness=0.006, color=(40, 200, 90)
            )
        if len(done) >= 2:
            scene.add_spline_catmull_rom(
                "/plan/executed", points=done, thickness=0.004, color=(150, 150, 150)
            )
        scene.add_point_cloud(
            "/plan/waypoints", path.astype(np.float32), (40, 200, 90), point_size=0.012
        )
        return path

    def show_status(self, text: str) -> None:
        """A markdown panel (queue depth, latency, idle ticks...)."""
        if getattr(self, "_status", None) is None:
            self._status = self.server.gui.add_markdown(text)
        else:
            self._status.content = text

    def show_flow(self, flow_rgb: np.ndarray) -> None:
        """Thumbnails of the flow history (K, H, W, 3) uint8 side by side."""
        strip = np.concatenate(list(np.asarray(flow_rgb, np.uint8)), axis=1)
        if getattr(self, "_flow", None) is None:
            self._flow = self.server.gui.add_image(strip, label="flow history (oldest left)")
        else:
            self._flow.image = strip

    def stop(self) -> None:
        self.server.stop()
