"""Foxglove's well-known schemas (the pinned `foxglove-schemas-protobuf` package) in our MCAP
files, so that Foxglove's 3D panel (and any reader of those schemas) shows the geometry.

    schema = descriptor_set(PointCloud)             # the FileDescriptorSet an MCAP schema holds
    groups = keypoint_groups(meta["obs_names"])     # [("palm", (i_x, i_y, i_z)), ...]
    data = point_cloud(t_ns, xyz, "world")          # one serialised foxglove.PointCloud
    data = compressed_image(t_ns, jpeg, "vil_camera", "jpeg")   # one foxglove.CompressedImage

Key points come from the observation's own names: a triple `P_x`, `P_y`, `P_z` is the world
position of P (the Adroit names of pipeline/envs/names.py: palm, handle, object, target,
pen); differences (`*_minus_*`), axes and velocities are not positions and are left out.
"""
from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from google.protobuf import descriptor_pb2

__all__ = ["CompressedImage", "FrameTransforms", "compressed_image", "PointCloud", "PosesInFrame", "descriptor_set", "keypoint_groups", "point_cloud",
           "stamp"]

_NOT_POSITIONS = ("minus", "axis", "vel")


def descriptor_set(message_class) -> bytes:
    """The serialised FileDescriptorSet of `message_class`'s file and everything it imports,
    dependencies first (what an MCAP protobuf schema record holds)."""
    files, seen = [], set()

    def add(fd) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        proto = descriptor_pb2.FileDescriptorProto()
        fd.CopyToProto(proto)
        files.append(proto)
    add(message_class.DESCRIPTOR.file)
    return descriptor_pb2.FileDescriptorSet(file=files).SerializeToString()


def keypoint_groups(names: list[str] | None) -> list[tuple[str, tuple[int, int, int]]]:
    """[(point name, (index of _x, _y, _z))] for every complete position triple in `names`."""
    if not names:
        return []
    index = {n: i for i, n in enumerate(names)}
    groups = []
    for n in names:
        if not n.endswith("_x") or any(word in n for word in _NOT_POSITIONS):
            continue
        base = n[:-2]
        if f"{base}_y" in index and f"{base}_z" in index:
            groups.append((base, (index[n], index[f"{base}_y"], index[f"{base}_z"])))
    return groups


def stamp(message, t_ns: int) -> None:
    message.timestamp.seconds, message.timestamp.nanos = int(t_ns // 1_000_000_000), int(t_ns % 1_000_000_000)


def point_cloud(t_ns: int, xyz: np.ndarray, frame_id: str) -> bytes:
    """A foxglove.PointCloud of the (K, 3) points `xyz` in `frame_id`, float32 x, y, z."""
    pc = PointCloud()
    stamp(pc, t_ns)
    pc.frame_id = frame_id
    pc.pose.position.SetInParent()      # present at the origin (an absent pose reads as null)
    pc.pose.orientation.w = 1.0
    pc.point_stride = 12
    for k, axis in enumerate("xyz"):
        pc.fields.add(name=axis, offset=4 * k, type=PackedElementField.FLOAT32)
    pc.data = np.ascontiguousarray(xyz, dtype="<f4").tobytes()
    return pc.SerializeToString()


def compressed_image(t_ns: int, data: bytes, frame_id: str, fmt: str = "jpeg") -> bytes:
    """A foxglove.CompressedImage holding the encoded image `data` ("jpeg", "png", ...)."""
    img = CompressedImage()
    stamp(img, t_ns)
    img.frame_id, img.data, img.format = frame_id, data, fmt
    return img.SerializeToString()
