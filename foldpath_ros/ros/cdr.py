"""
Vectorised CDR serialisation of the bulky plan messages (Path, MultiDOFJointTrajectory).

Covers ``nav_msgs/Path`` and ``trajectory_msgs/MultiDOFJointTrajectory``.

Building one Python message object per retimed sample costs ~100 us on these CPUs (each
sample is ~15 nested rosidl objects), i.e. a second for a 10 000-sample plan. The node instead
writes the wire format directly with numpy and publishes the bytes (``Publisher.publish``
accepts serialised messages). The format is the RMW's plain little-endian CDR (XCDR1): a
4-byte encapsulation header ``00 01 00 00``, then every primitive aligned to its size
relative to the start of the data, strings as ``uint32 length (incl. NUL)`` + bytes + NUL,
sequences as ``uint32 count`` + elements. Tests check every output against
``rclpy.serialization.deserialize_message`` of the object-built message.
"""
import struct

import numpy as np

_ENCAPSULATION = b'\x00\x01\x00\x00'  # CDR little endian, no options
_NANO = 1_000_000_000


def _align(offset, size):
    return (offset + size - 1) // size * size


def _cdr_string(text):
    data = text.encode('utf-8')
    return struct.pack('<I', len(data) + 1) + data + b'\x00'


def _layout(items, start):
    """Return (offsets relative to ``start``, size) of one element starting at ``start``."""
    offset, offsets = start, []
    for kind, size in items:
        offset = _align(offset, 8 if kind == 'f8' else 4)
        offsets.append(offset - start)
        offset += size
    return offsets, offset - start


class _Sequence:
    """Writes ``count`` elements of a fixed schema; layouts depend on the start offset mod 8."""

    def __init__(self, items, count, start):
        """``items``: [(kind, size bytes)]; elements follow each other from data ``start``."""
        self.items = items
        layouts = {residue: _layout(items, residue) for residue in (0, 4)}
        # The start residue (mod 8) of element k+1 depends only on element k's: the sequence
        # becomes periodic within two steps, so build it from its prefix and cycle.
        residues, seen, residue = [], {}, start % 8
        while len(residues) < count and residue not in seen:
            seen[residue] = len(residues)
            residues.append(residue)
            residue = (residue + layouts[residue][1]) % 8
        residues = np.array(residues, np.int64)
        if len(residues) < count:
            cycle = residues[seen[residue]:]
            residues = np.concatenate([residues, np.resize(cycle, count - len(residues))])
        sizes = np.where(residues == 0, layouts[0][1], layouts[4][1])  # (K,) bytes
        starts = start + np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self.end = start + int(sizes.sum())
        # Residues are 0 or 4 and periodic with period 1 or 2 after at most one element, so
        # the elements of each residue are evenly spaced: each group is written through one
        # strided view of the buffer.
        self.groups = []  # (element indices, first data offset per item, stride bytes)
        for residue, (offsets, _) in layouts.items():
            index = np.flatnonzero(residues == residue)
            if len(index):
                gaps = np.diff(starts[index])
                if len(gaps) and not (gaps == gaps[0]).all():
                    raise AssertionError('CDR sequence elements of one residue are unevenly '
                                         'spaced')  # cannot happen (see above)
                stride = int(gaps[0]) if len(gaps) else 1
                self.groups.append((index, [int(starts[index[0]]) + o for o in offsets],
                                    stride))

    def write(self, buffer, values):
        """Scatter ``values[i]`` ((K, size) uint8 or bytes for all) into ``buffer`` (uint8)."""
        for index, first_offsets, stride in self.groups:
            for (kind, size), first, value in zip(self.items, first_offsets, values):
                row = (np.frombuffer(value, np.uint8) if isinstance(value, bytes)
                       else value if len(index) == len(value) else value[index])
                view = np.lib.stride_tricks.as_strided(
                    buffer[first + 4:], shape=(len(index), size), strides=(stride, 1),
                    writeable=True)  # (k, size) over the buffer, after the encapsulation
                view[...] = row


def _stamp_bytes(sec, nanosec):
    """Return (K, 8) uint8: int32 sec + uint32 nanosec per row."""
    packed = np.empty(len(sec), dtype=[('sec', '<i4'), ('nanosec', '<u4')])
    packed['sec'], packed['nanosec'] = sec, nanosec
    return packed.view(np.uint8).reshape(len(sec), 8)


def _float_bytes(values):
    values = np.ascontiguousarray(values, dtype='<f8')
    return values.view(np.uint8).reshape(len(values), -1)


def _stamps_after(stamp, seconds):
    """Return (sec, nanosec) int arrays of ``stamp + seconds`` (exact nanoseconds)."""
    total = (int(stamp.sec) * _NANO + int(stamp.nanosec)
             + np.round(np.asarray(seconds, np.float64) * 1e9).astype(np.int64))
    total = np.maximum(total, 0)
    return total // _NANO, total % _NANO


def _header_bytes(header):
    return struct.pack('<iI', int(header.stamp.sec), int(header.stamp.nanosec)) + _cdr_string(
        header.frame_id)


def _pad_to(data, size):
    return data + b'\x00' * (_align(len(data), size) - len(data))


def serialize_path(samples, header):
    """
    Return the serialised ``nav_msgs/Path`` of ``ToolSamples`` (same as ``path_message``).

    Each pose: header (frame of ``header``, stamp = header stamp + t), TCP position and
    orientation quaternion.
    """
    count = len(samples.t)
    head = _pad_to(_header_bytes(header), 4) + struct.pack('<I', count)
    frame = _cdr_string(header.frame_id)
    items = [('stamp', 8), ('string', len(frame)), ('f8', 56)]
    sequence = _Sequence(items, count, len(head))
    buffer = np.zeros(4 + sequence.end, np.uint8)
    buffer[:4] = np.frombuffer(_ENCAPSULATION, np.uint8)
    buffer[4:4 + len(head)] = np.frombuffer(head, np.uint8)
    if count:
        sec, nanosec = _stamps_after(header.stamp, samples.t)
        pose = np.concatenate([samples.positions, samples.quaternions], axis=1)  # (K, 7)
        sequence.write(buffer, [_stamp_bytes(sec, nanosec), frame, _float_bytes(pose)])
    return buffer.tobytes()


def serialize_trajectory(samples, header, joint_name='tcp'):
    """
    Return the serialised one-joint ``MultiDOFJointTrajectory`` (same as trajectory_message).

    Per point: one transform (TCP position + quaternion), one twist (linear, angular velocity),
    one acceleration twist and ``time_from_start`` = t.
    """
    count = len(samples.t)
    head = _pad_to(_header_bytes(header), 4) + struct.pack('<I', 1)
    head = _pad_to(head + _cdr_string(joint_name), 4) + struct.pack('<I', count)
    one = struct.pack('<I', 1)
    items = [('count', 4), ('f8', 56), ('count', 4), ('f8', 48), ('count', 4), ('f8', 48),
             ('stamp', 8)]
    sequence = _Sequence(items, count, len(head))
    buffer = np.zeros(4 + sequence.end, np.uint8)
    buffer[:4] = np.frombuffer(_ENCAPSULATION, np.uint8)
    buffer[4:4 + len(head)] = np.frombuffer(head, np.uint8)
    if count:
        total = np.maximum(np.round(np.asarray(samples.t, np.float64) * 1e9).astype(np.int64),
                           0)
        transform = np.concatenate([samples.positions, samples.quaternions], axis=1)  # (K, 7)
        twist = np.concatenate([samples.velocities, samples.angular_velocities], axis=1)
        acceleration = np.concatenate([samples.accelerations, samples.angular_accelerations],
                                      axis=1)  # (K, 6)
        sequence.write(buffer, [one, _float_bytes(transform), one, _float_bytes(twist), one,
                                _float_bytes(acceleration),
                                _stamp_bytes(total // _NANO, total % _NANO)])
    return buffer.tobytes()
