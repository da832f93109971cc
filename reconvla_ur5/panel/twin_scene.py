"""The twin's table and objects in a viser scene, in two halves that run in two processes.

::

    geoms = twin_scene(twin)                     # robot side: primitives from the MuJoCo model
    nodes = TwinNodes(server.scene, geoms)       # page side: viser nodes under /twin
    nodes.move({name: twin.object_pose(name) for name in twin.object_names})
    nodes.remove()                               # a new twin: remove, then build it afresh

:func:`twin_scene` reads the compiled model once per twin (plain picklable
:class:`~.protocol.TwinGeom`\\ s, each in its body's frame); :class:`TwinNodes` draws them
(the table static, each object a frame that :meth:`TwinNodes.move` sets from the simulated
pose). The viser scene's world is the UR base frame, which is the twin's world frame
(``twin/constants.py``), so poses go over unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from reconvla_ur5.control.operator import SceneView
from reconvla_ur5.panel.protocol import TwinGeom

TABLE = "table"  # TwinGeom.parent of the table's box (MuJoCo's world body, geom "table")
OBJECT_MOVE_M, OBJECT_TURN = 5e-4, 2e-3  # smallest object move (m, quaternion component) sent to browsers


def twin_scene(scene: SceneView) -> tuple[TwinGeom, ...]:
    """The twin's table and free objects as primitives in their bodies' frames."""
    import mujoco

    m = scene.model
    # Keyed by int: model.geom_type holds numpy ints, which never equal an mjtGeom key (a
    # dict keyed by mjtGeom left the panel's 3D view without table and objects).
    kinds = {int(mujoco.mjtGeom.mjGEOM_BOX): "box", int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder",
             int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere"}
    bodies = {0: TABLE} | {m.body(name).id: name for name in scene.object_names}
    geoms = []
    for g in range(m.ngeom):
        parent = bodies.get(int(m.geom_bodyid[g]))
        kind = kinds.get(int(m.geom_type[g]))
        if parent is None or (parent == TABLE and m.geom(g).name != TABLE) or kind is None:
            continue
        geoms.append(TwinGeom(parent=parent, kind=kind, size=tuple(map(float, m.geom_size[g])),
                              rgb=tuple(int(255 * c) for c in m.geom_rgba[g][:3]),
                              position=tuple(map(float, m.geom_pos[g])), wxyz=tuple(map(float, m.geom_quat[g]))))
    return tuple(geoms)


class TwinNodes:
    """``geoms`` drawn in the viser ``scene`` under ``root``: the table's primitives under
    ``ROOT/table``, each object's under its frame ``ROOT/objects/NAME``, which starts at the
    origin until :meth:`move` places it. ``objects`` maps each object's name to its frame."""

    def __init__(self, scene, geoms: tuple[TwinGeom, ...], root: str = "/twin"):
        self.root = scene.add_frame(root, show_axes=False)
        self.objects: dict = {}
        for i, g in enumerate(geoms):
            if g.parent == TABLE:
                parent = f"{root}/table"
            else:
                parent = f"{root}/objects/{g.parent}"
                if g.parent not in self.objects:
                    self.objects[g.parent] = scene.add_frame(parent, show_axes=False)
            _add_primitive(scene, f"{parent}/g{i}", g)

    def move(self, poses: Mapping[str, tuple]) -> None:
        """Set each object's frame to its ``(position (3,), wxyz (4,))`` in the base frame; a
        resting object jitters by micrometres, so only a visible move is sent to browsers.
        Names without a frame are ignored."""
        for name, (pos, quat) in poses.items():
            node = self.objects.get(name)
            if node is not None and (np.abs(np.asarray(pos) - node.position).max() > OBJECT_MOVE_M
                                     or np.abs(np.asarray(quat) - node.wxyz).max() > OBJECT_TURN):
                node.position, node.wxyz = pos, quat

    def remove(self) -> None:
        """Take the table and the objects out of the scene (the children go with the root)."""
        self.root.remove()
        self.objects = {}


def _add_primitive(scene, name: str, g: TwinGeom) -> None:
    pose = {"wxyz": np.asarray(g.wxyz), "position": np.asarray(g.position)}
    if g.kind == "box":
        scene.add_box(name, color=g.rgb, dimensions=2 * np.asarray(g.size), **pose)  # MuJoCo: half sizes
    elif g.kind == "cylinder":
        scene.add_cylinder(name, radius=float(g.size[0]), height=float(2 * g.size[1]), color=g.rgb, **pose)
    elif g.kind == "sphere":
        scene.add_icosphere(name, radius=float(g.size[0]), color=g.rgb, **pose)
