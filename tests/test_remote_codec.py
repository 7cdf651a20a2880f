"""policies.codec: openpi msgpack-numpy round trips, interop both ways, and a decoder fuzz test."""

from __future__ import annotations

import pickle
import warnings

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from policies import codec

import openpi_client.msgpack_numpy as openpi

SAMPLES = [
    {"observation/image": np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3),
     "observation/state": np.linspace(-1, 1, 8), "prompt": "pick up the bowl"},
    {"actions": np.ones((32, 7), np.float32), "server_timing": {"infer_ms": 1.5}},
    {"zero_d": np.array(3.5), "bools": np.array([True, False]), "strs": np.array(["ab", "c"]),
     "nan": np.array([np.nan, np.inf, -np.inf]), "i64": np.int64(7), "f32": np.float32(0.25),
     "nested": [{"a": np.zeros((0, 3))}, (1, 2)], "big_endian": np.arange(3, dtype=">i4")},
    {"noncontig": np.arange(12, dtype=np.float64).reshape(3, 4)[:, ::2]},
    {"empty_str": np.str_(""), "empty_bytes": np.bytes_(b""), "empties": np.array(["", ""])},
]


def _same(a, b):
    if isinstance(a, dict):
        assert set(a) == set(b)
        for k in a:
            _same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _same(x, y)
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    else:
        assert a == b and type(np.asarray(a).dtype) is type(np.asarray(b).dtype)


@pytest.mark.parametrize("obj", SAMPLES)
def test_round_trip_and_interop_both_ways(obj):
    _same(obj, codec.decode(codec.encode(obj)))
    _same(obj, codec.decode(openpi.packb(obj)))     # openpi -> us
    _same(obj, openpi.unpackb(codec.encode(obj)))   # us -> openpi
    assert codec.encode(obj) == openpi.packb(obj)   # byte-identical frames


def test_decoded_arrays_are_read_only_views():
    a = codec.decode(codec.encode({"x": np.zeros(3)}))["x"]
    assert not a.flags.writeable


def test_encoder_refuses_object_and_complex():
    for bad in (np.array([object()]), np.array([1j]), np.zeros(2, dtype="i4,i4")):
        with pytest.raises(ValueError):
            codec.encode({"x": bad})


def _array_map(dtype, shape, data):
    return msgpack.packb({"x": {b"__ndarray__": True, b"data": data, b"dtype": dtype,
                                b"shape": shape}}, use_bin_type=True)


@pytest.mark.parametrize("dtype, shape, data", [
    ("|O", [1], b"\0" * 8),                 # object pointers from raw bytes
    ("|V8", [1], b"\0" * 8),                # void
    ("<i4,<i4", [1], b"\0" * 8),            # structured
    ("(2,)<i4", [1], b"\0" * 8),            # sub-array
    ("<c16", [1], b"\0" * 16),              # complex (openpi never sends it)
    ("not-a-dtype", [1], b"\0"),
    ("<f8", [2], b"\0" * 8),                # too few bytes for the shape
    ("<f8", [-1], b""),
    ("<f8", "3", b"\0" * 24),
    ("<f8", [2**40, 2**40], b""),
    ("|S0", [10**9], b""),
    ("1f", [1], b"\0" * 4),                 # a deprecated spelling: refused, no warning leaks
])
def test_decoder_rejects_dangerous_or_inconsistent_arrays(dtype, shape, data):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(codec.DecodeError):
            codec.decode(_array_map(dtype, shape, data))
    assert not caught, [str(w.message) for w in caught]


def test_decoder_never_unpickles():
    class Boom:
        def __reduce__(self):
            return (exec, ("raise SystemExit('unpickled!')",))

    with pytest.raises(codec.DecodeError):
        codec.decode(pickle.dumps(Boom()))


@settings(max_examples=400, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.binary(max_size=512))
def test_fuzz_arbitrary_bytes_never_crash(frame):
    try:
        codec.decode(frame)
    except codec.DecodeError:
        pass


_scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1), st.floats(),
                     st.text(max_size=8), st.binary(max_size=16))
_dtypes = st.one_of(st.sampled_from(["<f4", "<f8", "|u1", "<i8", "|b1", "<U2", "|S3", ">f2", "|O",
                                     "|V4", "<M8[s]", "<c8", "", "f4,f4", "(3,)u1"]),
                    st.text(max_size=6), st.binary(max_size=6), st.integers(-2**63, 2**63))
_shapes = st.one_of(st.lists(st.integers(-2, 2**33), max_size=4), _scalars)
_marker_maps = st.one_of(
    st.fixed_dictionaries({b"__ndarray__": st.just(True), b"data": st.binary(max_size=64),
                           b"dtype": _dtypes, b"shape": _shapes}),
    st.fixed_dictionaries({b"__npgeneric__": st.just(True), b"data": _scalars,
                           b"dtype": _dtypes}),
    st.dictionaries(st.sampled_from([b"__ndarray__", b"data", b"dtype", b"shape",
                                     b"__npgeneric__"]), _scalars, max_size=4),
)
_values = st.recursive(st.one_of(_scalars, _marker_maps),
                       lambda inner: st.one_of(st.lists(inner, max_size=3),
                                               st.dictionaries(st.text(max_size=4), inner,
                                                               max_size=3)), max_leaves=8)


@settings(max_examples=400, deadline=None, suppress_health_check=list(HealthCheck))
@given(_values)
def test_fuzz_structured_frames_never_crash(value):
    frame = msgpack.packb(value, use_bin_type=True)
    try:
        codec.decode(frame)
    except codec.DecodeError:
        pass


# --- what one frame may build (issue 28) --------------------------------------------------------
@pytest.mark.parametrize("frame, match", [
    (b"\xdd" + (16 << 20).to_bytes(4, "big") + b"\x80" * (16 << 20),
     r"exceeds max_array_len\(1024\)"),                        # 16M empty maps, one header
    (msgpack.packb([[0] * 1000] * 5), "more than 4,096 elements"),  # small containers add up
    (msgpack.packb([{"a": [{}] * 900}] * 5), "more than 4,096 elements"),
    (msgpack.packb({str(i): 0 for i in range(257)}), r"exceeds max_map_len\(256\)"),
    (msgpack.packb("x" * (64 << 10 | 1)), r"exceeds max_str_len\(65536\)"),
    (msgpack.packb(msgpack.ExtType(1, b"x")), r"exceeds max_ext_len\(0\)"),
    (msgpack.packb(msgpack.Timestamp(1)), r"exceeds max_ext_len\(0\)"),
])
def test_limits_bound_what_one_frame_builds(frame, match):
    import time

    t = time.perf_counter()
    with pytest.raises(codec.DecodeError, match=match):
        codec.decode(frame)
    assert time.perf_counter() - t < 0.5


def test_a_servers_frames_get_roomier_limits_and_observations_fit_both():
    assert codec.decode(msgpack.packb({"stats": [[0.5] * 3000] * 4}),
                        codec.SERVER_FRAME)["stats"][3][2999] == 0.5
    with pytest.raises(codec.DecodeError):
        codec.decode(msgpack.packb({"stats": [[0.5] * 3000] * 4}))
    for limits in (codec.OBSERVATION, codec.SERVER_FRAME):
        _same(SAMPLES[0], codec.decode(codec.encode(SAMPLES[0]), limits))
        big = {"observation/image": np.zeros((1024, 1024, 3), np.uint8), "prompt": "p" * 4000}
        _same(big, codec.decode(codec.encode(big), limits))  # bytes are not elements
