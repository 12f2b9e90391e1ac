"""Foxglove messages (foxglove-sdk's own schemas) from the mapper's arrays.

Frames: ``map`` (z up, REP 103), ``body`` (the vehicle), ``sonar_horizontal`` and
``sonar_vertical`` (each sonar, x boresight); lengths in m, stamps in s of the dive.
"""

from __future__ import annotations

import numpy as np
from foxglove.messages import (
    Color,
    FrameTransform,
    FrameTransforms,
    ImageAnnotations,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    PackedElementField,
    PackedElementFieldNumericType,
    Point2,
    Point3,
    PointCloud,
    PointsAnnotation,
    PointsAnnotationType,
    Pose,
    PosesInFrame,
    Quaternion,
    RawImage,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
    VoxelGrid,
)
from scipy.spatial.transform import Rotation

from mapper.transforms import matrix_to_quat
from mapper.view.mirror import GridData

MAP, BODY = "map", "body"
SONAR_FRAME = {"horizontal": "sonar_horizontal", "vertical": "sonar_vertical"}
_F32 = PackedElementFieldNumericType.Float32
_U8 = PackedElementFieldNumericType.Uint8


def stamp_ns(stamp: float) -> int:
    """Dive seconds -> integer nanoseconds (the messages' log time)."""
    return max(0, int(round(float(stamp) * 1e9)))


def timestamp(stamp: float) -> Timestamp:
    ns = stamp_ns(stamp)
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _parts(T: np.ndarray, q: np.ndarray | None = None) -> tuple[Vector3, Quaternion]:
    T = np.asarray(T, np.float64)
    x, y, z, w = (float(v) for v in (matrix_to_quat(T[:3, :3]) if q is None else q))
    p = T[:3, 3]
    return Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])), Quaternion(x=x, y=y, z=z, w=w)


def pose(T: np.ndarray, q: np.ndarray | None = None) -> Pose:
    """``T`` (4, 4) as a Pose; ``q`` its quaternion (xyzw) when already known."""
    position, orientation = _parts(T, q)
    return Pose(position=position, orientation=orientation)


def transform(stamp: float, parent: str, child: str, T: np.ndarray) -> FrameTransform:
    """``T`` (4, 4) places ``child`` in ``parent`` (``T_parent_child``)."""
    translation, rotation = _parts(T)
    return FrameTransform(
        timestamp=timestamp(stamp),
        parent_frame_id=parent,
        child_frame_id=child,
        translation=translation,
        rotation=rotation,
    )


def transforms(
    stamp: float, T_map_body: np.ndarray, mounts: dict[str, np.ndarray]
) -> FrameTransforms:
    """map -> body and body -> each sonar (``mounts``: which -> ``T_body_sonar``)."""
    tfs = [transform(stamp, MAP, BODY, T_map_body)]
    tfs += [transform(stamp, BODY, SONAR_FRAME[w], T) for w, T in mounts.items()]
    return FrameTransforms(transforms=tfs)


def point_cloud(stamp: float, frame: str, points: np.ndarray, value: np.ndarray, name: str):
    """x, y, z (float32) and one float32 field ``name`` per point."""
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    rec = np.empty(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("v", "<f4")])
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec["v"] = np.asarray(value, np.float32).reshape(-1)
    fields = [
        PackedElementField(name=n, offset=4 * i, type=_F32)
        for i, n in enumerate(("x", "y", "z", name))
    ]
    return PointCloud(
        timestamp=timestamp(stamp),
        frame_id=frame,
        pose=pose(np.eye(4)),
        point_stride=16,
        fields=fields,
        data=rec.tobytes(),
    )


def voxel_grid(stamp: float, grid: GridData) -> VoxelGrid:
    """Field ``state``: 1 occupied, 0 free, 0.5 unknown, NaN not shown (map frame)."""
    nz, ny, nx = grid.values.shape
    T = np.eye(4)
    T[:3, 3] = grid.origin
    return VoxelGrid(
        timestamp=timestamp(stamp),
        frame_id=MAP,
        pose=pose(T),
        row_count=ny,
        column_count=nx,
        cell_size=Vector3(x=grid.cell, y=grid.cell, z=grid.cell),
        slice_stride=4 * nx * ny,
        row_stride=4 * nx,
        cell_stride=4,
        fields=[PackedElementField(name="state", offset=0, type=_F32)],
        data=np.ascontiguousarray(grid.values, np.float32).tobytes(),
    )


def poses_in_frame(stamp: float, T: np.ndarray) -> PosesInFrame:
    """A trajectory (K, 4, 4) ``T_map_body``."""
    T = np.asarray(T, np.float64).reshape(-1, 4, 4)
    quats = Rotation.from_matrix(T[:, :3, :3]).as_quat() if len(T) else np.zeros((0, 4))
    return PosesInFrame(
        timestamp=timestamp(stamp),
        frame_id=MAP,
        poses=[pose(t, q) for t, q in zip(T, quats, strict=True)],
    )


def _color(rgba: tuple[float, float, float, float]) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def graph_scene(
    stamp: float, keyframes: np.ndarray, closures: list[tuple[np.ndarray, np.ndarray]]
) -> SceneUpdate:
    """Keyframe positions (K, 3) as small spheres and accepted loop closures as segments
    between their two keyframes (map frame)."""
    spheres = [
        SpherePrimitive(
            pose=pose(_at(p)),
            size=Vector3(x=0.15, y=0.15, z=0.15),
            color=_color((1.0, 0.8, 0.1, 1.0)),
        )
        for p in np.asarray(keyframes).reshape(-1, 3)
    ]
    entities = [
        SceneEntity(timestamp=timestamp(stamp), frame_id=MAP, id="keyframes", spheres=spheres)
    ]
    if closures:
        pts = [Point3(x=float(a), y=float(b), z=float(c)) for seg in closures for (a, b, c) in seg]
        entities.append(
            SceneEntity(
                timestamp=timestamp(stamp),
                frame_id=MAP,
                id="loop_closures",
                lines=[
                    LinePrimitive(
                        type=LinePrimitiveLineType.LineList,
                        pose=pose(np.eye(4)),
                        thickness=3.0,
                        scale_invariant=True,
                        points=pts,
                        color=_color((1.0, 0.2, 0.8, 1.0)),
                    )
                ],
            )
        )
    return SceneUpdate(entities=entities)


def _at(p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    return T


def raw_image(stamp: float, frame: str, pixels: np.ndarray) -> RawImage:
    px = np.ascontiguousarray(pixels, np.uint8)
    h, w = px.shape
    return RawImage(
        timestamp=timestamp(stamp),
        frame_id=frame,
        width=w,
        height=h,
        encoding="mono8",
        step=w,
        data=px.tobytes(),
    )


def detections(stamp: float, pixels: np.ndarray, what: str) -> ImageAnnotations:
    """CFAR detections as image points ((K, 2) column, row)."""
    pts = [Point2(x=float(c), y=float(r)) for c, r in np.asarray(pixels).reshape(-1, 2)]
    return ImageAnnotations(
        timestamp=timestamp(stamp),
        points=[
            PointsAnnotation(
                timestamp=timestamp(stamp),
                type=PointsAnnotationType.Points,
                points=pts,
                outline_color=_color((1.0, 0.1, 0.1, 1.0)),
                thickness=3.0,
            )
        ],
        metadata=[KeyValuePair(key="source", value=what)],
    )
