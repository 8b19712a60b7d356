import msgpack
import numpy as np
import pytest

from maniflow_envs import wire
from wire_samples import same, samples

DTYPES = [np.float32, np.float64, np.uint8, np.int64, np.bool_, np.int32]
SHAPES = [(), (0,), (3,), (0, 3), (2, 0, 4), (512, 3), (2, 3, 4)]


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: np.dtype(d).str)
@pytest.mark.parametrize("shape", SHAPES, ids=str)
def test_array_round_trip(dtype, shape):
    n = int(np.prod(shape))
    a = (np.arange(n) % 7 - 3).astype(dtype).reshape(shape)
    b = wire.unpack(wire.pack(a))
    same(a, b)


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: np.dtype(d).str)
def test_scalar_round_trip(dtype):
    s = np.dtype(dtype).type(1)
    same(s, wire.unpack(wire.pack(s)))


def test_all_samples_round_trip():
    for name, obj in samples().items():
        same(obj, wire.unpack(wire.pack(obj)), name)


def test_encoding_layout():
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    raw = msgpack.unpackb(wire.pack({"x": a}), raw=False)
    m = raw["x"]
    assert set(m) == {b"__ndarray__", b"data", b"dtype", b"shape"}  # bin keys, not str
    assert m[b"__ndarray__"] is True
    assert m[b"dtype"] == "<f4" and m[b"shape"] == [2, 3]
    assert m[b"data"] == a.tobytes()
    g = msgpack.unpackb(wire.pack(np.float32(2.5)), raw=False)
    assert g == {b"__npgeneric__": True, b"data": 2.5, b"dtype": "<f4"}
    # np.float64 subclasses float: msgpack packs it natively, exactly as openpi-client does
    assert wire.pack(np.float64(2.5)) == wire.pack(2.5)
    assert type(wire.unpack(wire.pack(np.float64(2.5)))) is float
    # a str-keyed map is an ordinary map, not an array
    plain = {"__ndarray__": True, "data": b"", "dtype": "<f4", "shape": [0]}
    assert wire.unpack(msgpack.packb(plain, use_bin_type=True)) == plain


def test_non_contiguous_is_c_order():
    a = np.arange(12, dtype=np.int32).reshape(3, 4)[:, ::2].T
    b = wire.unpack(wire.pack(a))
    np.testing.assert_array_equal(a, b)


def test_decoded_arrays_are_readonly_views():
    b = wire.unpack(wire.pack(np.zeros(3, np.float32)))
    assert not b.flags.writeable
    c = np.array(b)
    c[0] = 1  # a copy is writable


@pytest.mark.parametrize("bad", [np.array([1 + 2j]), np.array([object()], dtype=object),
                                 np.zeros(2, dtype="V4"), np.complex64(1j)], ids=["c16", "O", "V", "c8"])
def test_pack_rejects_dtypes(bad):
    with pytest.raises(ValueError, match="Unsupported dtype"):
        wire.pack({"x": bad})


@pytest.mark.parametrize("dtype", ["|O", "<c8", "|V4"])
def test_unpack_rejects_dtypes(dtype):
    m = {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": dtype, b"shape": [1]}
    with pytest.raises(ValueError):
        wire.unpack(msgpack.packb(m, use_bin_type=True))


def test_unpack_rejects_size_mismatch():
    m = {b"__ndarray__": True, b"data": b"\0" * 7, b"dtype": "<f4", b"shape": [2]}
    with pytest.raises(wire.WireError, match="needs 8"):
        wire.unpack(msgpack.packb(m, use_bin_type=True))


def test_packer_matches_pack():
    obj = samples()["observation"]
    assert wire.Packer().pack(obj) == wire.pack(obj)


def test_python_float_travels_as_float64():
    raw = wire.pack(0.1)
    assert raw[0] == 0xCB  # msgpack float 64
