"""The simulated cell on a physics engine: a UR5e, its stethoscope, a table and the patient in MuJoCo.

:class:`MujocoWorld` is a :class:`~auscultate.adapters.sim.world.SimWorld` (same patient, clock, seeded
device streams, contact bookkeeping) that also holds a MuJoCo model of the cell, written here from
published numbers (no downloaded robot model):

* **Arm**: the UR5e's Denavit-Hartenberg parameters (d1 = 0.1625, a2 = -0.425, a3 = -0.3922,
  d4 = 0.1333, d5 = 0.0997, d6 = 0.0996 m; alpha = pi/2, 0, 0, pi/2, -pi/2, 0), the same chain as
  :class:`~auscultate.planning.kinematics.UR5eKinematics` (one body per DH row, hinge about its z), so
  MuJoCo's forward kinematics equals the planner's. Link masses 3.761, 8.058, 2.846, 1.37, 1.3, 0.365 kg
  (UR's figures), each link a capsule from its joint to the next (centre of mass at the capsule's middle,
  inertia of a solid cylinder of the capsule's size). Joint ranges +-2 pi (shoulder lift and elbow
  +-pi, as the planner), torque limits 150, 150, 150, 28, 28, 28 N m (motors clamp to them).
* **Stethoscope**: a 0.2 kg shaft from the flange and a 0.05 kg chest piece (a sphere of radius 2 cm
  whose far side is the tool point, ``tool_length_m`` from the flange) welded to it; a force sensor at
  the weld (site ``ft``) measures what the chest piece transmits to the arm.
* **Table** under the robot base (the arm's links collide with it and with the patient).
* **Patient**: the seeded body surface as one MuJoCo height field per side (front, back), sampled on a
  :data:`HFIELD_RES_M` grid over the coronal plane by ray casting the body mesh along the body's z axis
  (the body model is a height map over the coronal plane on each side, so nothing is lost but the
  grid's resolution; MuJoCo would collide a mesh as its convex hull). Only the side facing the robot
  collides. Cells outside the torso's outline are at the field's floor.

Tissue
------
A height field touches a sphere at several grid cells at once (one contact per cell the sphere
overlaps, up to 50, their normals spread over the patch), and MuJoCo's "direct"
``solref = (-stiffness, -damping)`` is a reference *acceleration* (a single contact's force is
``F = k r / ((1 - d) A)``, ``r`` penetration, ``d`` the solimp impedance, ``A`` the contact's inverse
effective mass, ``efc_diagA``): the springs of a sphere on a height field add up to no law of the
patient's. So the chest piece touches the skin through one **tangent patch**: a mocap box whose top
face is the height field's tangent plane under the chest piece (height and slope bilinear in the
height field's own samples), moved there before every step. Chest piece and patch make one contact,
whose ``solref`` the arm sets every step to ``(-k_t (1 - d) A, -c_t (1 - d) A)`` so that its normal
force is the patient's Kelvin-Voigt law ``F = k_t r + c_t r'`` (``k_t``, ``c_t`` the patient's stiffness
and damping): see :meth:`MujocoWorld.tune_tissue`. Friction between chest piece and skin is the patch's
sliding friction (:attr:`MujocoWorld.skin_friction`, default 0.5); the patch follows the curved
surface as the chest piece slides. The arm's links collide with the height fields themselves.

Depth camera
------------
The default world's camera model (:func:`~auscultate.planning.scan_sim.simulate_scan`: the same pose,
rays, noise and dropouts), its rays cast into the MuJoCo scene with ``mj_multiRay``
(:func:`height_field_caster`), normals MuJoCo's at the hit (the height field's triangle). It sees the
facing height field only (``geomgroup``, :func:`camera_groups`): not the arm (``bodyexclude`` takes one
body, the arm has seven), although at home the arm stands between that camera and the patient, nor the
table unless ``camera_sees_table`` (low cameras see it in front of the lower torso; with its returns the
registration's landmark error grows from 1 mm to 50 mm on average: ``auscultate bench registration
--world mujoco``). Only MuJoCo's stepping and ray casting are used: nothing needs
OpenGL.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from auscultate.adapters.contracts import SimClock
from auscultate.adapters.sim import mujoco_control as mc
from auscultate.adapters.sim.patient import Patient
from auscultate.adapters.sim.world import SimWorld
from auscultate.logs.vocabulary import Side
from auscultate.planning.kinematics import (
    DH_A,
    DH_ALPHA,
    DH_D,
    HOME_JOINTS,
    JOINT_LIMITS,
    LINK_RADII_M,
    TABLE_CENTER_M,
    TABLE_HALF_M,
    UR5eKinematics,
)
from auscultate.planning.scan_sim import RayCaster

__all__ = [
    "HFIELD_RES_M",
    "LINK_MASSES_KG",
    "TORQUE_LIMITS_NM",
    "MujocoWorld",
    "build_mjcf",
    "camera_groups",
    "height_field_caster",
    "surface_heights",
]

LINK_MASSES_KG = (3.761, 8.058, 2.846, 1.37, 1.3, 0.365)
TORQUE_LIMITS_NM = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)
HFIELD_RES_M = 0.01
CHEST_PIECE_R_M = 0.02
CHEST_PIECE_KG = 0.05
SHAFT_KG = 0.2
TIMESTEP_S = 0.002
#: solimp impedance of the chest piece-skin pair (constant: dmin = dmax)
TISSUE_D = 0.9
PATCH_HALF_M = 0.05
#: sign of MuJoCo's force sensor (the force on the chest piece from the shaft, or its opposite), measured
#: the tangent patch is placed again once the chest piece has moved this far since its last placement (m)
PATCH_REPLACE_M = 1e-5
SENSOR_SIGN = -1.0


def _quat_x(angle: float) -> str:
    return f"{math.cos(angle / 2):.12g} {math.sin(angle / 2):.12g} 0 0"


def _capsule_inertia(mass: float, r: float, length: float) -> tuple[float, float, float]:
    """Diagonal inertia (about the centre, axis along local x or z handled by the caller) of a cylinder."""
    ia = 0.5 * mass * r * r
    it = mass * (3 * r * r + length * length) / 12.0
    return ia, it, it


def surface_heights(patient: Patient, side: Side, res: float = HFIELD_RES_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The body surface of ``side`` as a height map in the side's own frame: ``(xs, ys, h)``.

    The side frame is the body frame for the front (z out of the chest) and the body frame turned
    half a turn about its y axis for the back (x' = -x, z' = -z): ``h[i, j]`` is the height (m) of the
    surface above the plane z' = 0 at ``(xs[j], ys[i])``, NaN where the ray misses the body."""
    import open3d as o3d

    v = np.asarray(patient.body.vertices, dtype=np.float64)
    if side == "back":
        v = v * np.array([-1.0, 1.0, -1.0])
    lo, hi = v.min(axis=0), v.max(axis=0)
    xs = np.arange(lo[0] - res, hi[0] + 2 * res, res)
    ys = np.arange(lo[1] - res, hi[1] + 2 * res, res)
    gx, gy = np.meshgrid(xs, ys)
    top = hi[2] + 0.1
    rays = np.zeros((gx.size, 6), dtype=np.float32)
    rays[:, 0] = gx.ravel()
    rays[:, 1] = gy.ravel()
    rays[:, 2] = top
    rays[:, 5] = -1.0
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor.from_numpy(np.ascontiguousarray(v, dtype=np.float32))
    faces = np.asarray(patient.body.faces, dtype=np.int32)
    if side == "back":  # the mirror flips the winding
        faces = faces[:, ::-1]
    mesh.triangle.indices = o3d.core.Tensor.from_numpy(np.ascontiguousarray(faces))
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(mesh)
    t = sc.cast_rays(o3d.core.Tensor.from_numpy(rays))["t_hit"].numpy().astype(np.float64)
    h = np.where(np.isfinite(t), top - t, np.nan).reshape(gx.shape)
    return xs, ys, h


def _side_frame(side: Side) -> np.ndarray:
    f = np.eye(4)
    if side == "back":
        f[:3, :3] = np.diag([-1.0, 1.0, -1.0])
    return f


def _mat_to_quat(r: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(r, dtype=np.float64).ravel())
    return q


class Surface:
    """One side's height map in its own frame (``world_from_side``): heights ``h[i, j]`` (m) at
    ``(x0 + j res, y0 + i res)``, the floor where the torso's outline ends."""

    def __init__(
        self, world_from_side: np.ndarray, xs: np.ndarray, ys: np.ndarray, h: np.ndarray,
        inside: np.ndarray | None = None,
    ) -> None:
        self.world_from_side = world_from_side
        self.side_from_world = np.linalg.inv(world_from_side)
        self.x0, self.y0 = float(xs[0]), float(ys[0])
        self.res = float(xs[1] - xs[0])
        self.h = h
        self.elevation = np.zeros_like(h)
        #: ``inside[i, j]``: the sample hit the body (False where the field is at its floor)
        self.inside = np.ones(h.shape, dtype=bool) if inside is None else np.asarray(inside, dtype=bool)
        # a grid cell is the body's surface when its four samples are
        ok = self.inside
        self._cell_inside = ok[:-1, :-1] & ok[:-1, 1:] & ok[1:, :-1] & ok[1:, 1:]
        self._rows: list[list[float]] = np.asarray(h, dtype=np.float64).tolist()
        # the slopes at the grid's nodes (central differences), interpolated like the heights: a normal
        # that turns continuously as the chest piece slides (the bilinear surface's own slopes jump at
        # every cell edge, which on the steep sides of the torso rocks the tangent patch and the force)
        ddy, ddx = np.gradient(np.asarray(h, dtype=np.float64), self.res)
        self._gx: list[list[float]] = np.asarray(ddx).tolist()
        self._gy: list[list[float]] = np.asarray(ddy).tolist()
        #: the same as C-ordered float64 arrays (mujoco_control.patch_pose)
        self.h64 = np.ascontiguousarray(h, dtype=np.float64)
        self.gx64 = np.ascontiguousarray(ddx, dtype=np.float64)
        self.gy64 = np.ascontiguousarray(ddy, dtype=np.float64)
        # 1 + the largest slope of the bilinear surface: the vertical gap cz - h(x, y) of a point changes
        # by at most ``lipschitz`` times the point's displacement
        gx = np.abs(np.diff(h, axis=1)).max(initial=0.0) / self.res
        gy = np.abs(np.diff(h, axis=0)).max(initial=0.0) / self.res
        self.lipschitz = 1.0 + math.hypot(float(gx), float(gy))

    def height(self, x: float, y: float) -> tuple[float, float, float]:
        """Bilinear height and slopes ``(h, dh/dx, dh/dy)`` at side-frame ``(x, y)`` (clamped to the grid);
        the slopes are the nodes' central differences interpolated bilinearly (continuous across cells)."""
        ny, nx = self.h.shape
        u = min(max((x - self.x0) / self.res, 0.0), nx - 1.000001)
        v = min(max((y - self.y0) / self.res, 0.0), ny - 1.000001)
        j, i = int(u), int(v)
        fu, fv = u - j, v - i
        w00, w01, w10, w11 = (1 - fv) * (1 - fu), (1 - fv) * fu, fv * (1 - fu), fv * fu

        def lerp(g: list[list[float]]) -> float:
            r0, r1 = g[i], g[i + 1]
            return w00 * r0[j] + w01 * r0[j + 1] + w10 * r1[j] + w11 * r1[j + 1]

        return lerp(self._rows), lerp(self._gx), lerp(self._gy)

    def on_body(self, points_world: np.ndarray) -> np.ndarray:
        """Whether each world point lies over a grid cell whose four samples hit the body (not over the
        field's floor, its walls or the cells reaching down to the floor at the torso's outline)."""
        q = np.asarray(points_world, dtype=np.float64) @ self.side_from_world[:3, :3].T + self.side_from_world[:3, 3]
        j = np.floor((q[:, 0] - self.x0) / self.res).astype(np.int64)
        i = np.floor((q[:, 1] - self.y0) / self.res).astype(np.int64)
        ny, nx = self._cell_inside.shape
        ok = (i >= 0) & (i < ny) & (j >= 0) & (j < nx)
        out = np.zeros(len(q), dtype=bool)
        out[ok] = self._cell_inside[i[ok], j[ok]]
        return out


#: geom groups of the cell: the front and back height fields, the table, the arm (links, shaft, chest
#: piece), the tangent patch
GROUP_FRONT, GROUP_BACK, GROUP_TABLE, GROUP_ARM, GROUP_PATCH = 1, 2, 3, 4, 5


def camera_groups(side: Side, table: bool = False) -> np.ndarray:
    """The geom groups the depth camera sees (``mj_multiRay``'s ``geomgroup``): the facing side's height
    field, and the table if ``table``; never the arm nor the tangent patch (module docstring)."""
    g = np.zeros(6, dtype=np.uint8)
    g[GROUP_FRONT if side == "front" else GROUP_BACK] = 1
    g[GROUP_TABLE] = 1 if table else 0
    return g

#: geoms further than this from the camera are not tested (``mj_multiRay``'s ``cutoff``), m
CAMERA_CUTOFF_M = 10.0


def height_field_caster(
    model: Any, data: Any, side: Side, surface: Surface, skin_geom: int, world_from_body: np.ndarray,
    table: bool = False,
) -> RayCaster:
    """The depth camera's ray-cast backend on the MuJoCo cell (:data:`~auscultate.planning.scan_sim.RayCaster`):
    the rays (body frame) posed into the base frame and cast with ``mj_multiRay`` into the geoms of
    :func:`camera_groups`; the normals are MuJoCo's at the hit (the height field triangle's). A hit on the
    height field off the body (:meth:`Surface.on_body`: the field's floor and walls, where the mesh has
    nothing) is no return, as a ray past the mesh is in the default world."""
    import mujoco

    r = np.asarray(world_from_body, dtype=np.float64)[:3, :3]
    p = np.asarray(world_from_body, dtype=np.float64)[:3, 3]
    group = camera_groups(side, table)

    def cast(eye: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = len(dirs)
        pnt = r @ np.asarray(eye, dtype=np.float64) + p
        vec = np.ascontiguousarray(np.asarray(dirs, dtype=np.float64) @ r.T)
        geomid = np.empty(n, dtype=np.int32)
        dist = np.empty(n)
        normal = np.empty(3 * n)
        mujoco.mj_multiRay(model, data, pnt, vec.reshape(-1), group, 1, -1, geomid, dist, normal, n, CAMERA_CUTOFF_M)
        t = np.where(dist >= 0.0, dist, np.inf)
        skin = np.flatnonzero(geomid == skin_geom)
        off = ~surface.on_body(pnt + t[skin, None] * vec[skin])
        t[skin[off]] = np.inf
        return t, normal.reshape(n, 3) @ r  # back to the body frame

    return cast


def build_mjcf(patient: Patient, tool_length_m: float) -> tuple[str, dict[str, Surface]]:
    """The cell's MJCF text and each side's :class:`Surface` (its ``elevation`` normalised for MuJoCo)."""
    links = []
    for i in range(6):
        a, dd = DH_A[i], DH_D[i]
        length = max(math.hypot(a, dd), 1e-3)
        m = LINK_MASSES_KG[i]
        r = LINK_RADII_M[i]
        ia, it, _ = _capsule_inertia(m, r, length)
        # the link's axis runs from its joint to the next joint: (a, 0, d) in the body frame
        axis = np.array([a, 0.0, dd]) / length
        inertia = f"{it:.6g} {it:.6g} {ia:.6g}" if abs(axis[2]) > 0.5 else f"{ia:.6g} {it:.6g} {it:.6g}"
        links.append((a, dd, m, r, inertia))
    parts = []
    parts.append(
        "<mujoco model='auscultate-cell'>\n"
        f"<option timestep='{TIMESTEP_S}' integrator='implicitfast' cone='elliptic' gravity='0 0 -9.81'/>\n"
        "<compiler angle='radian' autolimits='true'/>\n"
        "<default><geom contype='1' conaffinity='0' friction='0.5 0.005 0.0001'/>"
        "<joint damping='0' armature='0.1'/></default>\n<asset>\n"
    )
    elevations: dict[str, Surface] = {}
    hf_geoms = []
    for side in ("front", "back"):
        xs, ys, h = surface_heights(patient, side)  # type: ignore[arg-type]
        hmin = float(np.nanmin(h))
        hmax = float(np.nanmax(h))
        floor = hmin - 0.005
        hh = np.where(np.isnan(h), floor, h)
        span = max(hmax - floor, 1e-3)
        nrow, ncol = h.shape
        rx = (xs[-1] - xs[0]) / 2
        ry = (ys[-1] - ys[0]) / 2
        parts.append(f"<hfield name='skin_{side}' nrow='{nrow}' ncol='{ncol}' size='{rx:.6g} {ry:.6g} {span:.6g} 0.05'/>\n")
        # geom frame: world_from_body @ side_frame @ Trans(centre, floor)
        t = patient.world_from_body[side] @ _side_frame(side)  # type: ignore[index]
        c = np.array([(xs[0] + xs[-1]) / 2, (ys[0] + ys[-1]) / 2, floor, 1.0])
        pos = (t @ c)[:3]
        q = _mat_to_quat(t[:3, :3])
        surf = Surface(t, xs, ys, hh, inside=~np.isnan(h))
        surf.elevation = ((hh - floor) / span).astype(np.float64)
        elevations[side] = surf
        group = GROUP_FRONT if side == "front" else GROUP_BACK
        hf_geoms.append(
            f"<geom name='skin_{side}' type='hfield' hfield='skin_{side}' pos='{pos[0]:.9g} {pos[1]:.9g} {pos[2]:.9g}' "
            f"quat='{q[0]:.12g} {q[1]:.12g} {q[2]:.12g} {q[3]:.12g}' contype='0' conaffinity='1' group='{group}' "
            f"rgba='0.9 0.75 0.65 1'/>\n"
        )
    parts.append("</asset>\n<worldbody>\n")
    # the table the arm is mounted on (kinematics.TABLE_*: the planner keeps the links off it)
    tc, th = TABLE_CENTER_M, TABLE_HALF_M
    parts.append(f"<geom name='table' type='box' size='{th[0]:.9g} {th[1]:.9g} {th[2]:.9g}' "
                 f"pos='{tc[0]:.9g} {tc[1]:.9g} {tc[2]:.9g}' contype='0' conaffinity='1' group='{GROUP_TABLE}'/>\n")
    parts.append(
        "<body name='skin_patch' mocap='true' pos='0 0 -50'>"
        f"<geom name='skin_patch' type='box' size='{PATCH_HALF_M} {PATCH_HALF_M} {PATCH_HALF_M}' contype='0' conaffinity='2' "
        f"friction='0.5 0.005 0.0001' solref='-1000 -10' solimp='{TISSUE_D} {TISSUE_D} 0.001 0.5 2' group='{GROUP_PATCH}'/></body>\n"
    )
    parts.extend(hf_geoms)
    # the chain: body i at the previous row's (a, 0, d), turned by the previous alpha about x
    pos = (0.0, 0.0, 0.0)
    alpha = 0.0
    close = 0
    names = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
    for i, (a, dd, m, r, inertia) in enumerate(links):
        lo, hi = JOINT_LIMITS[i]
        parts.append(
            f"<body name='link{i + 1}' pos='{pos[0]:.9g} {pos[1]:.9g} {pos[2]:.9g}' quat='{_quat_x(alpha)}'>\n"
            f"<joint name='{names[i]}' type='hinge' axis='0 0 1' range='{lo:.9g} {hi:.9g}'/>\n"
            f"<inertial pos='{a / 2:.9g} 0 {dd / 2:.9g}' mass='{m}' diaginertia='{inertia}'/>\n"
            f"<geom type='capsule' fromto='0 0 0 {a:.9g} 0 {dd:.9g}' size='{r}' group='{GROUP_ARM}'/>\n"
        )
        close += 1
        pos = (a, 0.0, dd)
        alpha = DH_ALPHA[i]
    shaft = tool_length_m - 2 * CHEST_PIECE_R_M
    parts.append(
        f"<body name='tool' pos='{pos[0]:.9g} {pos[1]:.9g} {pos[2]:.9g}' quat='{_quat_x(alpha)}'>\n"
        f"<geom name='shaft' type='capsule' fromto='0 0 0.01 0 0 {max(shaft, 0.011):.9g}' size='0.012' mass='{SHAFT_KG}' group='{GROUP_ARM}'/>\n"
        f"<body name='chest_piece' pos='0 0 {tool_length_m - CHEST_PIECE_R_M:.9g}'>\n"
        f"<geom name='chest_piece' type='sphere' size='{CHEST_PIECE_R_M}' mass='{CHEST_PIECE_KG}' group='{GROUP_ARM}' contype='2' "
        f"friction='0 0 0' solref='-1000 -10' solimp='{TISSUE_D} {TISSUE_D} 0.001 0.5 2' rgba='0.7 0.7 0.75 1'/>\n"
        "<site name='ft' pos='0 0 0' size='0.005'/>\n"
        f"<site name='tip' pos='0 0 {CHEST_PIECE_R_M}' size='0.003'/>\n"
        "</body>\n</body>\n"
    )
    parts.append("</body>\n" * close)
    # the base stands on the table: its capsule and the table top do not collide (they did before
    # 2026-12-18: a 6 cm overlap, one contact with friction against the shoulder pan at every step)
    parts.append("</worldbody>\n<contact><exclude body1='world' body2='link1'/></contact>\n<actuator>\n")
    for i, n in enumerate(names):
        lim = TORQUE_LIMITS_NM[i]
        parts.append(f"<motor name='{n}' joint='{n}' gear='1' ctrlrange='{-lim} {lim}'/>\n")
    parts.append("</actuator>\n<sensor>\n<force name='ft_force' site='ft'/>\n<torque name='ft_torque' site='ft'/>\n</sensor>\n</mujoco>\n")
    return "".join(parts), elevations


class MujocoWorld(SimWorld):
    """A :class:`SimWorld` whose arm, chest piece and patient surface are a MuJoCo model."""

    def __init__(
        self,
        patient: Patient,
        clock: SimClock,
        seed: int,
        kinematics: UR5eKinematics | None = None,
        skin_friction: float = 0.5,
        camera_sees_table: bool = False,
    ) -> None:
        import mujoco

        super().__init__(patient, clock, seed, kinematics)
        xml, surfaces = build_mjcf(patient, self.kin.tool_length_m)
        self.mjcf = xml
        self.surfaces = surfaces
        self.model = mujoco.MjModel.from_xml_string(xml)
        m = self.model
        for side, sf in surfaces.items():
            hid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_HFIELD, f"skin_{side}")
            adr = int(m.hfield_adr[hid])
            m.hfield_data[adr : adr + sf.elevation.size] = sf.elevation.ravel()
        self.data = mujoco.MjData(m)
        self.site_tip = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tip")
        self.site_ft = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "ft")
        self.geom_cp = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "chest_piece")
        self.body_cp = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "chest_piece")
        self.geom_patch = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "skin_patch")
        self.mocap_patch = int(m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "skin_patch")])
        self.geom_skin = {s: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"skin_{s}") for s in ("front", "back")}
        self.sensor_adr = int(m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "ft_force")])
        self.skin_friction = float(skin_friction)
        #: whether the depth camera's rays also hit the table (its returns then enter the scan)
        self.camera_sees_table = bool(camera_sees_table)
        self._hf_pos = {s: m.geom_pos[g].copy() for s, g in self.geom_skin.items()}
        self._sw = {s: np.ascontiguousarray(sf.side_from_world, dtype=np.float64) for s, sf in surfaces.items()}
        self._ws = {s: np.ascontiguousarray(sf.world_from_side, dtype=np.float64) for s, sf in surfaces.items()}
        self._parked = False
        self._park_at = (0.0, 0.0, 0.0)
        self._park_margin = 0.0
        self._placed_at: tuple[float, float, float] | None = None
        self._solref = (math.nan, math.nan)
        #: efc address of the contact ``tissue_contact`` found last (its index and the step it looked at)
        self._tissue_efc = -1
        #: the chest piece's body position in MuJoCo's buffer (fixed for the life of the MjData)
        self._cp_xpos = self.data.xpos[self.body_cp]
        self._mocap_pos = self.data.mocap_pos[self.mocap_patch]
        self._mocap_quat = self.data.mocap_quat[self.mocap_patch]
        self.data.qpos[:] = np.array(HOME_JOINTS)
        self._sync_facing()
        self.physics_steps = 0

    @classmethod
    def generate(cls, seed: int, clock: SimClock, bmi: float | None = None) -> MujocoWorld:
        return cls(Patient.generate(seed, bmi=bmi), clock, seed)

    def describe(self) -> dict[str, object]:
        d = super().describe()
        d["world"] = "mujoco"
        d["arm"] = (f"UR5e (DH, link masses, torque limits) in MuJoCo, {1 / TIMESTEP_S:.0f} Hz control, "
                    f"stethoscope tool {self.kin.tool_length_m:.2f} m")
        d["skin_friction"] = round(self.skin_friction, 3)
        return d

    # ---------------------------------------------------------------------------------- patient
    def _sync_facing(self) -> None:
        """Only the facing side's height field collides (the other one is moved far below the cell)."""
        import mujoco

        m = self.model
        self._placed_at = None
        self._park_margin = 0.0
        for side, g in self.geom_skin.items():
            on = side == self.facing
            m.geom_conaffinity[g] = 1 if on else 0
            m.geom_pos[g] = self._hf_pos[side] if on else self._hf_pos[side] + np.array([0.0, 0.0, -50.0])
        m.geom_friction[self.geom_patch, 0] = self.skin_friction
        self.place_patch()
        mujoco.mj_forward(m, self.data)

    def present(self, side: Side) -> None:
        super().present(side)
        self._sync_facing()

    def scan_caster(self) -> RayCaster:
        """The depth camera casts its rays into the MuJoCo scene (:func:`height_field_caster`)."""
        side = self.facing
        return height_field_caster(self.model, self.data, side, self.surfaces[side], self.geom_skin[side],
                                   self.world_from_body, table=self.camera_sees_table)

    def set_friction(self, mu: float) -> None:
        """Sliding friction between chest piece and skin."""
        if not (math.isfinite(mu) and 0.0 <= mu <= 3.0):
            raise ValueError(f"friction {mu!r} must be in [0, 3]")
        self.skin_friction = float(mu)
        self._sync_facing()

    def set_tissue(self, k: float, c: float | None = None) -> None:
        """Change the patient's tissue stiffness (N/m) and damping (N s/m) (property tests, benchmarks)."""
        import dataclasses

        self.patient = dataclasses.replace(
            self.patient, stiffness_n_per_m=float(k),
            damping_n_s_per_m=float(self.patient.damping_n_s_per_m if c is None else c),
        )

    # ---------------------------------------------------------------------------------- contact
    def place_patch(self) -> None:
        """Put the tangent patch's top face on the facing height field's tangent plane under the chest
        piece's centre (the foot of the centre on the surface, found by two projections); more than
        2 cm off the skin the patch is parked far below the cell."""
        sf = self.surfaces[self.facing]
        c0, c1, c2 = self._cp_xpos.tolist()
        if self._parked and self._park_margin > 0.0:
            # still parked for certain while the chest piece has moved less than the margin allows
            # (the same decision as the test below, without the height look-up)
            r = self._park_at
            if math.sqrt((c0 - r[0]) ** 2 + (c1 - r[1]) ** 2 + (c2 - r[2]) ** 2) < self._park_margin:
                return
        pa = self._placed_at
        if not self._parked and pa is not None and (
            (c0 - pa[0]) ** 2 + (c1 - pa[1]) ** 2 + (c2 - pa[2]) ** 2 < PATCH_REPLACE_M**2
        ):
            # pressed and (nearly) still, as in a hold: the tangent plane moved less than curvature x 10 um
            return
        gap = mc.patch_pose(self._cp_xpos, self._sw[self.facing], self._ws[self.facing], sf.h64, sf.gx64,
                            sf.gy64, sf.x0, sf.y0, sf.res, CHEST_PIECE_R_M + 0.02, PATCH_HALF_M,
                            self._mocap_pos, self._mocap_quat)
        if gap > 0.0:
            if not self._parked:
                self.data.mocap_pos[self.mocap_patch] = (0.0, 0.0, -50.0)
                self._parked = True
            self._park_at = (c0, c1, c2)
            self._placed_at = None
            self._park_margin = gap / sf.lipschitz
            return
        self._park_margin = 0.0
        self._parked = False
        self._placed_at = (c0, c1, c2)

    def tissue_contact(self) -> int:
        """Index of the chest piece-skin contact in ``data.contact``, or -1."""
        d = self.data
        if d.ncon == 0:
            return -1
        con = d.contact
        cp = self.geom_cp
        for i, ((g1, g2), ea) in enumerate(zip(con.geom.tolist(), con.efc_address.tolist(), strict=True)):
            if (g1 == cp or g2 == cp) and ea >= 0:
                self._tissue_efc = ea
                return i
        return -1

    def tune_tissue(self, inv_mass: float, ci: int | None = None) -> None:
        """Set the chest piece-skin solref so that the contact's normal force is ``k_t r + c_t r'``:
        ``solref = (-k_t (1 - d) A, -c_t (1 - d) A)``, ``A`` MuJoCo's inverse effective mass of the
        contact (``efc_diagA``; ``inv_mass`` from the arm's mass matrix before the first touch); ``ci`` the
        contact's index in ``data.contact`` when the caller just looked it up (with
        :meth:`tissue_contact`, on the current step)."""
        d = self.data
        i = self.tissue_contact() if ci is None else ci
        a = float(d.efc_diagA[self._tissue_efc]) if i >= 0 else float(inv_mass)
        k = self.patient.stiffness_n_per_m * (1 - TISSUE_D) * a
        b = self.patient.damping_n_s_per_m * (1 - TISSUE_D) * a
        if (k, b) == self._solref:
            return
        self._solref = (k, b)
        m = self.model
        m.geom_solref[self.geom_patch] = (-k, -b)
        m.geom_solref[self.geom_cp] = (-k, -b)

    def tissue_force(self) -> tuple[float, np.ndarray, float]:
        """The chest piece-skin contact's normal force (N), its normal (out of the skin, base frame) and
        its penetration (m); zeros without contact."""
        import mujoco

        d = self.data
        i = self.tissue_contact()
        if i < 0:
            return 0.0, np.zeros(3), 0.0
        f6 = np.zeros(6)
        mujoco.mj_contactForce(self.model, d, i, f6)
        c = d.contact[i]
        n = np.array(c.frame[:3])
        if c.geom1 == self.geom_cp:  # the frame's normal points from geom1 to geom2
            n = -n
        return float(f6[0]), n, max(0.0, -float(c.dist))

    def contact_position(self) -> np.ndarray | None:
        i = self.tissue_contact()
        return None if i < 0 else np.array(self.data.contact[i].pos)

    def sensor_force(self) -> np.ndarray:
        """The force (base frame, N) of the skin on the chest piece from the sensor at the weld, the
        chest piece's weight removed (quasi-static)."""
        d = self.data
        f_site = d.sensordata[self.sensor_adr : self.sensor_adr + 3]
        r = d.site_xmat[self.site_ft].reshape(3, 3)
        return np.asarray(SENSOR_SIGN * (r @ f_site) - CHEST_PIECE_KG * self.model.opt.gravity)

    # ---------------------------------------------------------------------------------- raycast
    def mj_raycast(self, origins: np.ndarray, dirs: np.ndarray, max_dist: float) -> np.ndarray:
        """Distances along rays to the facing height field (MuJoCo ``mj_ray``); inf where nothing is hit."""
        import mujoco

        o = np.ascontiguousarray(origins, dtype=np.float64).reshape(-1, 3)
        dv = np.ascontiguousarray(dirs, dtype=np.float64).reshape(-1, 3)
        group = camera_groups(self.facing)
        gid = np.zeros(1, dtype=np.int32)
        out = np.empty(len(o))
        for i in range(len(o)):
            t = mujoco.mj_ray(self.model, self.data, o[i], dv[i], group, 1, -1, gid)
            out[i] = t if 0 <= t <= max_dist else math.inf
        return out
