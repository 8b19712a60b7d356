"""Deterministic wire-format samples shared by both venvs (numpy 1.26 in .venv-openpi, numpy 2.x
in .venv-metaworld). Depends on numpy only."""

import numpy as np


def samples() -> dict:
    f32 = (np.arange(512 * 3, dtype=np.float32).reshape(512, 3) - 700.0) / 7.0
    return {
        "f32_pointcloud": f32,
        "f32_agent_pos": np.linspace(-1, 1, 9, dtype=np.float32),
        "f64_vec": np.array([0.1, -2.5, 1e300, -0.0], dtype=np.float64),
        "u8_image": (np.arange(2 * 3 * 3) * 29 % 256).astype(np.uint8).reshape(2, 3, 3),
        "i64_vec": np.array([-(2**62), -1, 0, 1, 2**62], dtype=np.int64),
        "bool_vec": np.array([True, False, True, True]),
        "i32_mat": np.arange(-3, 3, dtype=np.int32).reshape(2, 3),
        "f16_vec": np.array([1.5, -2.0], dtype=np.float16),
        "big_endian_f4": np.array([1.0, 2.0], dtype=">f4"),
        "noncontig_T": np.arange(6, dtype=np.float32).reshape(2, 3).T,
        "zero_d_f32": np.array(3.25, dtype=np.float32),
        "zero_d_i64": np.array(-7, dtype=np.int64),
        "empty_f32": np.zeros((0, 3), dtype=np.float32),
        "empty_i64": np.zeros((0,), dtype=np.int64),
        "empty_u8_3d": np.zeros((2, 0, 4), dtype=np.uint8),
        "scalar_f32": np.float32(1.5),
        "scalar_f64": np.float64(-0.25),
        "scalar_i64": np.int64(123456789012),
        "scalar_i32": np.int32(-5),
        "scalar_u8": np.uint8(200),
        "scalar_bool": np.bool_(True),
        "observation": {
            "point_cloud": f32,
            "agent_pos": np.linspace(-1, 1, 9, dtype=np.float32),
            "prompt": "press the button",
            "nested": {"a": [1, 2.5, None, True, "x"], "b": b"\x00\x01raw"},
            "py_float": 0.1,
            "py_int": -3,
        },
        "result": {
            "actions": np.linspace(-1, 1, 64, dtype=np.float32).reshape(16, 4),
            "server_timing": {"infer_ms": 1.25, "prev_total_ms": 3.5},
        },
        "metadata_empty": {},
    }


def same(a, b, path="") -> None:
    """Raise AssertionError unless a and b are equal with identical numpy types/shapes."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        assert isinstance(a, np.ndarray) and isinstance(b, np.ndarray), f"{path}: {type(a)} vs {type(b)}"
        assert a.dtype == b.dtype, f"{path}: dtype {a.dtype} vs {b.dtype}"
        assert a.shape == b.shape, f"{path}: shape {a.shape} vs {b.shape}"
        assert a.tobytes() == b.tobytes(), f"{path}: data differs"
    elif type(a) is np.float64 and type(b) is float:
        # np.float64 subclasses Python float, so msgpack packs it natively (no __npgeneric__
        # map) -- in openpi-client too: it comes back as a plain float.
        assert a == b or (a != a and b != b), f"{path}: {a!r} vs {b!r}"
    elif isinstance(a, np.generic) or isinstance(b, np.generic):
        assert type(a) is type(b), f"{path}: {type(a)} vs {type(b)}"
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), f"{path}: {a!r} vs {b!r}"
    elif isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), f"{path}: keys {set(a)} vs {set(b) if isinstance(b, dict) else b}"
        for k in a:
            same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), f"{path}: {a!r} vs {b!r}"
        for i, (x, y) in enumerate(zip(a, b)):
            same(x, y, f"{path}[{i}]")
    else:
        assert type(a) is type(b) and a == b, f"{path}: {a!r} vs {b!r}"
