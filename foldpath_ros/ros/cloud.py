"""
sensor_msgs/PointCloud2 <-> numpy, without sensor_msgs_py (not shipped as a Jazzy wheel).

Decoding reads the ``x``, ``y`` and ``z`` fields straight out of the message buffer through
strided numpy views, so it copes with any field offsets, ``point_step`` padding, ``row_step``
padding of organized clouds and either byte order, and never copies more than the points it
returns. Extra fields (intensity, rgb, normals, ...) are ignored. Non-finite points are dropped
whatever ``is_dense`` claims.

Point limit: a cloud with more than ``max_points`` points (default :data:`MAX_CLOUD_POINTS`,
one million) is decimated with a uniform stride over its point index *before* anything is
copied, so memory stays bounded by ``max_points`` whatever the cloud size (a 10^7-point scan
costs the same ~24 MB as a 10^6-point one). The planner farthest-point-samples a few thousand
points out of this anyway. Set ``max_points=None`` to decode every point.

Refused besides malformed headers: x/y/z fields that share bytes (an impossible layout) and
coordinates beyond the float32 range (a FLOAT64 field holding 1e300 is no scan in metres).
Errors are :class:`CloudError` (a ``ValueError``) with a message naming the offending field.
"""
import math

import numpy as np
from sensor_msgs.msg import PointCloud2, PointField

#: Default cap on decoded points; larger clouds are decimated (uniform index stride).
MAX_CLOUD_POINTS = 1_000_000
#: Coordinates beyond this (float32's largest value) are refused, even in FLOAT64 fields.
FLOAT32_MAX = float(np.finfo(np.float32).max)

_FLOAT_TYPES = {PointField.FLOAT32: 'f4', PointField.FLOAT64: 'f8'}
_INTEGER_TYPE_NAMES = {
    PointField.INT8: 'INT8', PointField.UINT8: 'UINT8', PointField.INT16: 'INT16',
    PointField.UINT16: 'UINT16', PointField.INT32: 'INT32', PointField.UINT32: 'UINT32',
}
_XYZ = ('x', 'y', 'z')


class CloudError(ValueError):
    """A PointCloud2 message that cannot be decoded into points (the message says why)."""


def cloud_size(msg):
    """Return the number of points ``width * height`` a PointCloud2 header declares."""
    return int(msg.width) * int(msg.height)


def _xyz_fields(msg):
    """Return {name: (offset, numpy dtype)} for the x/y/z fields, validating each one."""
    found = {}
    for field in msg.fields:
        if field.name not in _XYZ:
            continue
        if field.name in found:
            raise CloudError(f"PointCloud2 field '{field.name}' appears more than once")
        if field.datatype in _INTEGER_TYPE_NAMES:
            raise CloudError(
                f"PointCloud2 field '{field.name}' is {_INTEGER_TYPE_NAMES[field.datatype]}: "
                'integer coordinates are not supported (x/y/z must be FLOAT32 or FLOAT64 metres)')
        if field.datatype not in _FLOAT_TYPES:
            raise CloudError(
                f"PointCloud2 field '{field.name}' has unknown datatype {field.datatype}")
        if field.count < 1:
            raise CloudError(f"PointCloud2 field '{field.name}' has count {field.count}")
        byte_order = '>' if msg.is_bigendian else '<'
        dtype = np.dtype(byte_order + _FLOAT_TYPES[field.datatype])
        if field.offset + dtype.itemsize > msg.point_step:
            raise CloudError(
                f"PointCloud2 field '{field.name}' (offset {field.offset}, {dtype.itemsize} "
                f'bytes) does not fit in point_step {msg.point_step}')
        found[field.name] = (int(field.offset), dtype)
    missing = [name for name in _XYZ if name not in found]
    if missing:
        names = [field.name for field in msg.fields]
        raise CloudError(
            f'PointCloud2 has no {"/".join(missing)} field (fields: {names or "none"})')
    # Two coordinates sharing bytes cannot be a real layout (x, y, z all at offset 0 read the
    # same number three times; x@0, y@2, z@4 mix halves of floats).
    spans = sorted((offset, offset + dtype.itemsize, name)
                   for name, (offset, dtype) in found.items())
    for (start, end, name), (next_start, next_end, next_name) in zip(spans, spans[1:]):
        if next_start < end:
            raise CloudError(
                f"PointCloud2 fields '{name}' (bytes {start}-{end - 1}) and '{next_name}' "
                f'(bytes {next_start}-{next_end - 1}) overlap: not a valid point layout')
    return found


def decode_cloud(msg, max_points=MAX_CLOUD_POINTS):
    """
    Return the finite points of a PointCloud2 as an ``(M, 3)`` float64 array (metres).

    Organized clouds are read row by row (``row_step`` may pad each row); unorganized clouds
    have ``height == 1``. Clouds above ``max_points`` points are decimated with a uniform
    stride first (see the module docstring). Raises :class:`CloudError` for a cloud without
    x/y/z fields, integer coordinates, a buffer shorter than ``row_step * height``, zero points
    or no finite point.
    """
    width, height = int(msg.width), int(msg.height)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    fields = _xyz_fields(msg)
    count = width * height
    if count == 0:
        raise CloudError(f'PointCloud2 has zero points (width {width}, height {height})')
    if row_step < width * point_step:
        raise CloudError(
            f'PointCloud2 row_step {row_step} is smaller than width * point_step '
            f'= {width} * {point_step}')
    buffer = memoryview(msg.data).cast('B')
    if buffer.nbytes < row_step * height:
        raise CloudError(
            f'PointCloud2 data has {buffer.nbytes} bytes, fewer than row_step * height '
            f'= {row_step} * {height} = {row_step * height}')

    if max_points is not None and count > max_points:
        stride = math.ceil(count / max_points)
        flat_index = np.arange(0, count, stride, dtype=np.int64)  # (M,) decimated point ids
        rows, cols = np.divmod(flat_index, width)
    else:
        rows = cols = None

    points = np.empty((count if rows is None else len(rows), 3), np.float64)  # (M, 3)
    # Signalling NaNs in the bytes raise 'invalid value' when cast to float64: they are
    # dropped with the other non-finite points below, so the cast stays silent.
    with np.errstate(invalid='ignore', over='ignore'):
        for axis, name in enumerate(_XYZ):
            offset, dtype = fields[name]
            # A zero-copy (height, width) view of this coordinate inside the byte buffer.
            view = np.ndarray((height, width), dtype=dtype, buffer=buffer, offset=offset,
                              strides=(row_step, point_step))
            points[:, axis] = view.reshape(-1) if rows is None else view[rows, cols]
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        points = points[finite]
    if len(points) == 0:
        raise CloudError(f'PointCloud2 has no finite point (all {count} are NaN or infinite)')
    largest = max(float(points.max()), -float(points.min()))  # no (M, 3) temporary
    if largest > FLOAT32_MAX:
        raise CloudError(
            f'PointCloud2 has a coordinate of {largest:.3g}, beyond the float32 range '
            f'({FLOAT32_MAX:.3g}): not a scan in metres')
    return points


def encode_cloud(points, frame_id='', stamp=None, dtype=np.float32):
    """
    Return an unorganized PointCloud2 (x, y, z of ``dtype``) holding ``points`` (M, 3) metres.

    ``stamp`` is a ``builtin_interfaces/Time`` (left at zero when None). Non-finite rows are
    kept as they are, so tests can build dirty clouds.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f'points must have shape (M, 3), got {points.shape}')
    dtype = np.dtype(dtype).newbyteorder('<')
    if dtype.kind != 'f' or dtype.itemsize not in (4, 8):
        raise ValueError(f'dtype must be float32 or float64, got {dtype}')
    datatype = PointField.FLOAT32 if dtype.itemsize == 4 else PointField.FLOAT64
    msg = PointCloud2()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.height = 1
    msg.width = len(points)
    msg.fields = [PointField(name=name, offset=axis * dtype.itemsize, datatype=datatype, count=1)
                  for axis, name in enumerate(_XYZ)]
    msg.is_bigendian = False
    msg.point_step = 3 * dtype.itemsize
    msg.row_step = msg.point_step * len(points)
    msg.data = points.astype(dtype).tobytes()
    msg.is_dense = bool(np.isfinite(points).all())
    return msg
