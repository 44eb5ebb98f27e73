"""Foxglove's well-known schemas (the pinned `foxglove-schemas-protobuf` package) in our MCAP
files, so that Foxglove's 3D panel (and any reader of those schemas) shows the geometry.

    schema = descriptor_set(PointCloud)             # the FileDescriptorSet an MCAP schema holds
    groups = keypoint_groups(meta["obs_names"])     # [("palm", (i_x, i_y, i_z)), ...]
    data = point_cloud(t_ns, xyz, "world", point_colours(len(groups)))  # one foxglove.PointCloud
    data = frame_transforms(t_ns, "world", ["palm", "handle"], xyz)     # one foxglove.FrameTransforms
    data = compressed_image(t_ns, jpeg, "vil_camera", "jpeg")   # one foxglove.CompressedImage

Key points come from the observation's own names: a triple `P_x`, `P_y`, `P_z` is the world
position of P (the Adroit names of pipeline/envs/names.py: palm, handle, object, target,
pen); differences (`*_minus_*`), axes and velocities are not positions and are left out.
Each point gets a colour of its own (POINT_COLOURS, in order; red, green, blue, alpha uint8
fields beside x, y, z, which Foxglove's 3D panel shows as "RGBA (separate fields)"), and a
frame of its own: a foxglove.FrameTransform from "world" (the root) to a frame named after
the point, so the 3D panel resolves "world" and draws each point's frame with its name.
"""
from __future__ import annotations

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from google.protobuf import descriptor_pb2

__all__ = ["CompressedImage", "FrameTransforms", "compressed_image", "PointCloud", "PosesInFrame", "descriptor_set",
           "cloud_points", "colour_hex", "frame_transforms", "keypoint_groups", "point_cloud", "point_colours",
           "POINT_COLOURS", "stamp"]

# one colour a key point, in order (RGBA, 0..255): palm, handle / object, target, ...
POINT_COLOURS = ((230, 159, 0, 255), (0, 114, 178, 255), (0, 158, 115, 255), (204, 121, 167, 255),
                 (213, 94, 0, 255), (86, 180, 233, 255), (240, 228, 66, 255), (0, 0, 0, 255))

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


def point_colours(k: int) -> np.ndarray:
    """(k, 4) uint8 RGBA: POINT_COLOURS in order, round again after the last."""
    return np.array([POINT_COLOURS[i % len(POINT_COLOURS)] for i in range(k)], dtype=np.uint8).reshape(k, 4)


def colour_hex(rgba) -> str:
    return "#" + "".join(f"{int(c):02x}" for c in rgba)


def point_cloud(t_ns: int, xyz: np.ndarray, frame_id: str, rgba: np.ndarray | None = None) -> bytes:
    """A foxglove.PointCloud of the (K, 3) points `xyz` in `frame_id`, float32 x, y, z; with
    `rgba` (K, 4) uint8, also red, green, blue, alpha uint8 fields (a 16-byte stride)."""
    pc = PointCloud()
    stamp(pc, t_ns)
    pc.frame_id = frame_id
    pc.pose.position.SetInParent()      # present at the origin (an absent pose reads as null)
    pc.pose.orientation.w = 1.0
    for k, axis in enumerate("xyz"):
        pc.fields.add(name=axis, offset=4 * k, type=PackedElementField.FLOAT32)
    xyz = np.ascontiguousarray(xyz, dtype="<f4").reshape(-1, 3)
    if rgba is None:
        pc.point_stride = 12
        pc.data = xyz.tobytes()
    else:
        pc.point_stride = 16
        for k, channel in enumerate(("red", "green", "blue", "alpha")):
            pc.fields.add(name=channel, offset=12 + k, type=PackedElementField.UINT8)
        rows = np.zeros(len(xyz), dtype=[("xyz", "<f4", 3), ("rgba", "u1", 4)])
        rows["xyz"], rows["rgba"] = xyz, np.asarray(rgba, dtype=np.uint8).reshape(-1, 4)
        pc.data = rows.tobytes()
    return pc.SerializeToString()


def cloud_points(pc) -> tuple[np.ndarray, np.ndarray | None]:
    """((K, 3) float32 x, y, z, (K, 4) uint8 RGBA or None) of a decoded foxglove.PointCloud as
    point_cloud writes it (float32 x, y, z at offsets 0, 4, 8; uint8 colours after them)."""
    raw = np.frombuffer(pc.data, dtype=np.uint8).reshape(-1, pc.point_stride)
    xyz = raw[:, :12].copy().view("<f4").reshape(-1, 3)
    names = [f.name for f in pc.fields]
    if names[3:7] != ["red", "green", "blue", "alpha"]:
        return xyz, None
    return xyz, raw[:, 12:16].copy()


def frame_transforms(t_ns: int, parent: str, children: list[str], xyz: np.ndarray) -> bytes:
    """A foxglove.FrameTransforms: for each child frame, a transform from `parent` that puts it
    at its row of the (K, 3) positions `xyz`, unrotated."""
    msg = FrameTransforms()
    for child, (x, y, z) in zip(children, np.asarray(xyz, dtype=np.float64).reshape(-1, 3).tolist()):
        tr = msg.transforms.add()
        stamp(tr, t_ns)
        tr.parent_frame_id, tr.child_frame_id = parent, child
        tr.translation.x, tr.translation.y, tr.translation.z = x, y, z
        tr.rotation.w = 1.0
    return msg.SerializeToString()


def compressed_image(t_ns: int, data: bytes, frame_id: str, fmt: str = "jpeg") -> bytes:
    """A foxglove.CompressedImage holding the encoded image `data` ("jpeg", "png", ...)."""
    img = CompressedImage()
    stamp(img, t_ns)
    img.frame_id, img.data, img.format = frame_id, data, fmt
    return img.SerializeToString()
