"""
PointCloud2 codec: hand-packed messages (struct) decoded, every malformed kind refused.

Expectations are computed independently of the decoder: the test packs each point with
``struct`` at the offsets it chose and compares against the values it packed.
"""
import math
import struct
import tracemalloc

from foldpath_ros.ros.cloud import CloudError, decode_cloud, encode_cloud, MAX_CLOUD_POINTS
from hypothesis import given, HealthCheck, seed, settings, strategies as st
import numpy as np
import pytest
from sensor_msgs.msg import PointCloud2, PointField

F32, F64 = PointField.FLOAT32, PointField.FLOAT64
_FORMAT = {F32: 'f', F64: 'd', PointField.INT8: 'b', PointField.UINT8: 'B',
           PointField.INT16: 'h', PointField.UINT16: 'H', PointField.INT32: 'i',
           PointField.UINT32: 'I'}


def pack_cloud(rows, layout, point_step, width=None, height=1, row_padding=0,
               big_endian=False, pad_byte=0xFF, is_dense=True):
    """
    Pack ``rows`` (list of dicts name -> value) with ``layout`` [(name, offset, datatype)].

    Padding bytes are ``pad_byte`` (0xFF: a NaN pattern if the decoder read them by mistake).
    """
    width = len(rows) // height if width is None else width
    order = '>' if big_endian else '<'
    row_step = width * point_step + row_padding
    data = bytearray([pad_byte]) * (row_step * height)
    for index, row in enumerate(rows):
        r, c = divmod(index, width)
        base = r * row_step + c * point_step
        for name, offset, datatype in layout:
            struct.pack_into(order + _FORMAT[datatype], data, base + offset, row[name])
    msg = PointCloud2()
    msg.header.frame_id = 'scanner'
    msg.height, msg.width = height, width
    msg.fields = [PointField(name=name, offset=offset, datatype=datatype, count=1)
                  for name, offset, datatype in layout]
    msg.is_bigendian = big_endian
    msg.point_step = point_step
    msg.row_step = row_step
    msg.data = bytes(data)
    msg.is_dense = is_dense
    return msg


def _rows(count, seed=0, extra=()):
    rng = np.random.default_rng(seed)
    values = rng.uniform(-3.0, 3.0, size=(count, 3 + len(extra)))
    return [dict(zip(('x', 'y', 'z') + tuple(extra), row)) for row in values]


def _expected(rows, float32=('x', 'y', 'z')):
    cast = {name: (lambda v: struct.unpack('f', struct.pack('f', v))[0]) if name in float32
            else float for name in 'xyz'}
    return np.array([[cast[n](row[n]) for n in 'xyz'] for row in rows])


def test_float32_unorganized_little_endian():
    """The common layout: x, y, z FLOAT32 packed, no padding."""
    rows = _rows(50)
    msg = pack_cloud(rows, [('x', 0, F32), ('y', 4, F32), ('z', 8, F32)], 12)
    points = decode_cloud(msg)
    assert points.dtype == np.float64 and points.shape == (50, 3)
    np.testing.assert_array_equal(points, _expected(rows))


def test_float64_odd_offsets_padding_and_extra_fields():
    """FLOAT64 at unaligned offsets, extra fields before/between, point_step padding."""
    rows = _rows(37, seed=1, extra=('intensity', 'ring'))
    for row in rows:
        row['ring'] = 7
    layout = [('intensity', 0, F32), ('x', 4, F64), ('ring', 12, PointField.UINT16),
              ('y', 15, F64), ('z', 23, F32)]
    msg = pack_cloud(rows, layout, point_step=40)
    np.testing.assert_array_equal(decode_cloud(msg), _expected(rows, float32=('z',)))


def test_field_order_in_message_does_not_matter():
    """Fields listed z, x, y (offsets say where each one is) decode by name."""
    rows = _rows(10, seed=2)
    msg = pack_cloud(rows, [('z', 0, F32), ('x', 4, F32), ('y', 8, F32)], 16)
    np.testing.assert_array_equal(decode_cloud(msg), _expected(rows))


def test_organized_cloud_with_row_step_padding():
    """Height 3 x width 4 with 7 padding bytes per row (0xFF: NaN if misread)."""
    rows = _rows(12, seed=3)
    msg = pack_cloud(rows, [('x', 0, F32), ('y', 4, F32), ('z', 8, F32)], 16, height=3,
                     row_padding=7)
    assert msg.row_step == 4 * 16 + 7
    np.testing.assert_array_equal(decode_cloud(msg), _expected(rows))


@pytest.mark.parametrize('datatype', [F32, F64])
def test_big_endian(datatype):
    """is_bigendian=True clouds decode to the same values."""
    rows = _rows(20, seed=4)
    size = 4 if datatype == F32 else 8
    msg = pack_cloud(rows, [('x', 0, datatype), ('y', size, datatype),
                            ('z', 2 * size, datatype)], 3 * size + 4, big_endian=True)
    expected = _expected(rows, float32=('x', 'y', 'z') if datatype == F32 else ())
    np.testing.assert_array_equal(decode_cloud(msg), expected)


def test_non_finite_points_dropped_even_if_is_dense():
    """A cloud claiming is_dense with NaN/inf rows still loses exactly those rows."""
    rows = _rows(10, seed=5)
    rows[2]['x'] = math.nan
    rows[5]['z'] = math.inf
    rows[9]['y'] = -math.inf
    msg = pack_cloud(rows, [('x', 0, F64), ('y', 8, F64), ('z', 16, F64)], 24, is_dense=True)
    expected = _expected([row for i, row in enumerate(rows) if i not in (2, 5, 9)], ())
    np.testing.assert_array_equal(decode_cloud(msg), expected)


def test_encode_round_trip_and_layout():
    """encode_cloud writes the standard layout; decode returns the same points."""
    points = np.random.default_rng(6).normal(size=(100, 3))
    msg = encode_cloud(points, frame_id='part', dtype=np.float64)
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 100, 24, 2400)
    assert [f.name for f in msg.fields] == ['x', 'y', 'z'] and msg.header.frame_id == 'part'
    np.testing.assert_array_equal(decode_cloud(msg), points)
    msg32 = encode_cloud(points)
    np.testing.assert_array_equal(decode_cloud(msg32), points.astype(np.float32))
    with pytest.raises(ValueError, match='shape'):
        encode_cloud(np.zeros((4, 2)))


def _good():
    return pack_cloud(_rows(8, seed=7), [('x', 0, F32), ('y', 4, F32), ('z', 8, F32)], 12)


def test_missing_xyz_field():
    """No z field: CloudError naming the missing field and listing what is there."""
    msg = pack_cloud(_rows(4), [('x', 0, F32), ('y', 4, F32)], 12)
    with pytest.raises(CloudError, match=r"no z field \(fields: \['x', 'y'\]\)"):
        decode_cloud(msg)
    empty = _good()
    empty.fields = []
    with pytest.raises(CloudError, match='no x/y/z field'):
        decode_cloud(empty)


@pytest.mark.parametrize('datatype,name', [(PointField.INT16, 'INT16'),
                                           (PointField.UINT32, 'UINT32'),
                                           (PointField.INT8, 'INT8')])
def test_integer_xyz_refused(datatype, name):
    """Integer coordinates are refused with the type named."""
    rows = [{'x': 1, 'y': 2, 'z': 3}] * 4
    msg = pack_cloud(rows, [('x', 0, F32), ('y', 4, F32), ('z', 8, datatype)], 12)
    with pytest.raises(CloudError, match=f"field 'z' is {name}: integer"):
        decode_cloud(msg)


def test_data_shorter_than_row_step_times_height():
    """A truncated buffer is refused before any read."""
    msg = _good()
    msg.data = bytes(msg.data)[:-1]
    with pytest.raises(CloudError, match='fewer than row_step \\* height = 96 \\* 1'):
        decode_cloud(msg)


@pytest.mark.parametrize('width,height', [(0, 1), (5, 0), (0, 0)])
def test_zero_points(width, height):
    """Refuse a cloud of width or height 0 ("zero points")."""
    msg = _good()
    msg.width, msg.height = width, height
    with pytest.raises(CloudError, match='zero points'):
        decode_cloud(msg)


def test_all_nan():
    """A cloud whose every point is NaN: CloudError 'no finite point'."""
    msg = encode_cloud(np.full((6, 3), np.nan))
    with pytest.raises(CloudError, match='no finite point'):
        decode_cloud(msg)


def test_malformed_layouts():
    """Field past point_step, duplicate field, unknown datatype, count 0, short row_step."""
    cases = []
    msg = _good()
    msg.fields[2].offset = 9  # z would read bytes 9..12 of a 12-byte point
    cases.append((msg, "field 'z' .*does not fit in point_step 12"))
    msg = _good()
    msg.fields.append(PointField(name='x', offset=0, datatype=F32, count=1))
    cases.append((msg, "field 'x' appears more than once"))
    msg = _good()
    msg.fields[0].datatype = 0
    cases.append((msg, "field 'x' has unknown datatype 0"))
    msg = _good()
    msg.fields[1].count = 0
    cases.append((msg, "field 'y' has count 0"))
    msg = _good()
    msg.row_step = 11 * 8
    cases.append((msg, 'row_step 88 is smaller than width \\* point_step'))
    for msg, pattern in cases:
        with pytest.raises(CloudError, match=pattern):
            decode_cloud(msg)


def test_decimation_takes_a_uniform_stride():
    """Above max_points, every k-th point (k = ceil(count / max_points)) is decoded."""
    rows = _rows(1003, seed=8)
    msg = pack_cloud(rows, [('x', 0, F64), ('y', 8, F64), ('z', 16, F64)], 24)
    points = decode_cloud(msg, max_points=100)
    stride = math.ceil(1003 / 100)
    np.testing.assert_array_equal(points, _expected(rows[::stride], ()))
    assert len(points) <= 100
    # An organized cloud with row padding decimates over the flat point index too.
    msg = pack_cloud(rows[:1000], [('x', 0, F64), ('y', 8, F64), ('z', 16, F64)], 24,
                     height=20, row_padding=5)
    np.testing.assert_array_equal(decode_cloud(msg, max_points=300),
                                  _expected(rows[:1000:4], ()))


def test_ten_million_points_in_bounded_memory():
    """A 10^7-point cloud decodes to <= MAX_CLOUD_POINTS points without copying the cloud."""
    count = 10_000_000
    buffer = np.zeros((count, 4), np.float32)  # (M, 4): x, y, z, intensity
    buffer[:, 0] = np.arange(count, dtype=np.float32)
    msg = PointCloud2(height=1, width=count, point_step=16, row_step=16 * count)
    msg.fields = [PointField(name=n, offset=4 * i, datatype=F32, count=1)
                  for i, n in enumerate(('x', 'y', 'z', 'intensity'))]
    msg.data = buffer.tobytes()
    del buffer
    tracemalloc.start()
    try:
        points = decode_cloud(msg)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert len(points) == MAX_CLOUD_POINTS
    np.testing.assert_array_equal(points[:3, 0], [0.0, 10.0, 20.0])
    # Output (24 MB) + index arrays (2 x 8 MB) + a column temporary; the cloud is 160 MB.
    assert peak < 64 * 2 ** 20, f'decode peaked at {peak / 2 ** 20:.0f} MiB'


# ------------------------------------------------------------------------------- fuzzing
_names = st.sampled_from(['x', 'y', 'z', 'intensity', 'rgb', ''])
_datatypes = st.integers(min_value=0, max_value=10)
_field = st.builds(lambda name, offset, datatype, count: PointField(
    name=name, offset=offset, datatype=datatype, count=count),
    _names, st.integers(0, 40), _datatypes, st.integers(0, 3))


@st.composite
def random_clouds(draw):
    """Arbitrary (mostly malformed) PointCloud2 messages with consistent-ish sizes."""
    msg = PointCloud2()
    msg.fields = draw(st.lists(_field, max_size=6))
    msg.width = draw(st.integers(0, 40))
    msg.height = draw(st.integers(0, 4))
    msg.point_step = draw(st.integers(0, 48))
    msg.row_step = draw(st.one_of(st.just(msg.width * msg.point_step),
                                  st.integers(0, 2000)))
    msg.is_bigendian = draw(st.booleans())
    msg.is_dense = draw(st.booleans())
    size = draw(st.one_of(st.just(msg.row_step * msg.height), st.integers(0, 4000)))
    msg.data = draw(st.binary(min_size=min(size, 4000), max_size=min(size, 4000)))
    return msg


@st.composite
def mutated_clouds(draw):
    """Return a valid cloud with one to three header fields or data bytes mutated."""
    count = draw(st.integers(1, 30))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    points = rng.normal(size=(count, 3))
    msg = encode_cloud(points, dtype=draw(st.sampled_from([np.float32, np.float64])))
    for _ in range(draw(st.integers(1, 3))):
        what = draw(st.sampled_from(['width', 'height', 'point_step', 'row_step', 'offset',
                                     'datatype', 'name', 'count', 'endian', 'truncate',
                                     'bytes', 'drop_field']))
        if what in ('width', 'height', 'point_step', 'row_step'):
            setattr(msg, what, draw(st.integers(0, 2 ** 32 - 1)))
        elif what in ('offset', 'datatype', 'count', 'name') and msg.fields:
            field = msg.fields[draw(st.integers(0, len(msg.fields) - 1))]
            if what == 'offset':
                field.offset = draw(st.integers(0, 2 ** 32 - 1))
            elif what == 'datatype':
                field.datatype = draw(st.integers(0, 255))
            elif what == 'count':
                field.count = draw(st.integers(0, 2 ** 32 - 1))
            else:
                field.name = draw(st.sampled_from(['x', 'y', 'z', 'w', 'X']))
        elif what == 'endian':
            msg.is_bigendian = not msg.is_bigendian
        elif what == 'truncate':
            data = bytes(msg.data)
            msg.data = data[:draw(st.integers(0, len(data)))]
        elif what == 'bytes' and len(msg.data):
            data = bytearray(msg.data)
            for _ in range(draw(st.integers(1, 8))):
                data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
            msg.data = bytes(data)
        elif what == 'drop_field' and msg.fields:
            fields = list(msg.fields)
            fields.pop(draw(st.integers(0, len(fields) - 1)))
            msg.fields = fields
    return msg


def _check_decode(msg):
    try:
        points = decode_cloud(msg, max_points=500)
    except CloudError:
        return
    assert points.dtype == np.float64 and points.ndim == 2 and points.shape[1] == 3
    assert 0 < len(points) <= min(500, msg.width * msg.height)
    assert np.isfinite(points).all()


@settings(max_examples=1200, deadline=None, suppress_health_check=list(HealthCheck))
@given(random_clouds())
def test_fuzz_random_clouds(msg):
    """Arbitrary messages either decode to finite (M, 3) points or raise CloudError."""
    _check_decode(msg)


@settings(max_examples=1200, deadline=None, suppress_health_check=list(HealthCheck))
@given(mutated_clouds())
def test_fuzz_mutated_clouds(msg):
    """Valid clouds with mutated headers/bytes: CloudError or finite points, nothing else."""
    _check_decode(msg)


# ---------------------------------------------------------------- issue 14: impossible input
def test_overlapping_coordinate_fields_refused():
    """x, y, z all at offset 0, or x@0 y@2 z@4 (sharing bytes): refused as impossible layouts."""
    same = _good()
    for field in same.fields:
        field.offset = 0
    with pytest.raises(CloudError, match="fields 'x' .* and 'y' .* overlap"):
        decode_cloud(same)
    staggered = _good()
    for field, offset in zip(staggered.fields, (0, 2, 4)):
        field.offset = offset
    with pytest.raises(CloudError, match="'x' \\(bytes 0-3\\) and 'y' \\(bytes 2-5\\) overlap"):
        decode_cloud(staggered)
    # Adjacent FLOAT64 fields and an extra field inside the padding are fine.
    rows = _rows(5, seed=9, extra=('intensity',))
    msg = pack_cloud(rows, [('x', 0, F64), ('y', 8, F64), ('z', 16, F64),
                            ('intensity', 24, F32)], 32)
    assert decode_cloud(msg).shape == (5, 3)


def test_coordinates_beyond_float32_refused():
    """FLOAT64 box x 1e300, box x 1e39, a valid box plus one point at 1e300: CloudError."""
    box = np.random.default_rng(10).uniform(-0.5, 0.5, size=(500, 3))
    box[0] = [0.5, 0.5, 0.5]  # a 1 m box: x 1e39 reaches 5e38 > float32's 3.4e38
    one_far = box.copy()
    one_far[17] = [1e300, 0.0, 0.0]
    for points in (box * 1e300, box * 1e39, one_far, -box * 1e39):
        msg = encode_cloud(points, dtype=np.float64)
        with pytest.raises(CloudError, match='beyond the float32 range'):
            decode_cloud(msg)
    # FLOAT32 cannot hold 5e38: those rows are infinite and dropped; the rest, up to 3.4e38,
    # decode (the planner refuses their extent: test_planner).
    with np.errstate(over='ignore'):
        partial = decode_cloud(encode_cloud(box * 1e39))
    assert 0 < len(partial) < len(box) and np.isfinite(partial).all()
    assert decode_cloud(encode_cloud(box * 1e30, dtype=np.float64)).shape == (500, 3)


def test_signalling_nan_bytes_decode_silently():
    """Signalling-NaN bit patterns (as random bytes produce) are dropped without a warning."""
    import warnings

    for datatype, pattern, size in ((F32, '<I', 0x7F800001), (F64, '<Q', 0x7FF0000000000001)):
        width = 4 if datatype == F32 else 8
        rows = _rows(6, seed=11)
        msg = pack_cloud(rows, [('x', 0, datatype), ('y', width, datatype),
                                ('z', 2 * width, datatype)], 3 * width)
        data = bytearray(msg.data)
        struct.pack_into(pattern, data, 3 * width * 2, size)  # row 2's x
        msg.data = bytes(data)
        with warnings.catch_warnings():
            warnings.simplefilter('error')
            points = decode_cloud(msg)
        assert len(points) == 5 and np.isfinite(points).all()


@settings(max_examples=600, deadline=None, suppress_health_check=list(HealthCheck),
          database=None)
@seed(14)
@given(st.one_of(random_clouds(), mutated_clouds()))
def test_fuzz_raises_no_numpy_warnings(msg):
    """Seeded fuzz: decoding never emits a numpy RuntimeWarning (they reach the node's stderr)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter('error')
        _check_decode(msg)
