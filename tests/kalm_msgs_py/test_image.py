import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kalm_msgs_py import MessageFormatError
from kalm_msgs_py.image import (
    ENCODINGS,
    array_to_image,
    color_to_rgb,
    depth_to_metres,
    image_to_array,
    metres_to_depth_image,
)


def _random_image(encoding: str, height: int, width: int, seed: int) -> np.ndarray:
    dtype, channels = ENCODINGS[encoding]
    rng = np.random.default_rng(seed)
    shape = (height, width, channels) if channels > 1 else (height, width)
    if dtype.kind == "f":
        return rng.normal(size=shape).astype(dtype)
    return rng.integers(0, np.iinfo(dtype).max, size=shape, endpoint=True).astype(dtype)


@settings(max_examples=60, deadline=None)
@given(encoding=st.sampled_from(sorted(ENCODINGS)), height=st.integers(1, 17), width=st.integers(1, 23),
       seed=st.integers(0, 2**31))
def test_round_trip_is_exact(encoding, height, width, seed):
    array = _random_image(encoding, height, width, seed)
    msg = array_to_image(array, encoding, frame_id="cam", stamp=12.5)
    decoded = image_to_array(msg)
    assert decoded.dtype == array.dtype
    np.testing.assert_array_equal(decoded, array)
    assert msg.header.frame_id == "cam" and msg.header.stamp.sec == 12 and msg.header.stamp.nanosec == 500_000_000


@settings(max_examples=30, deadline=None)
@given(height=st.integers(1, 9), width=st.integers(1, 9), padding=st.integers(1, 7), seed=st.integers(0, 999))
def test_row_padding_is_skipped(height, width, padding, seed):
    array = _random_image("16UC1", height, width, seed)
    msg = array_to_image(array, "16UC1")
    rows = np.frombuffer(bytes(msg.data), np.uint8).reshape(height, -1)
    padded = np.concatenate([rows, np.full((height, padding), 0xAB, np.uint8)], axis=1)
    msg.step = rows.shape[1] + padding
    msg.data = padded.tobytes()
    np.testing.assert_array_equal(image_to_array(msg), array)


def test_big_endian_depth_is_decoded_in_host_order():
    array = np.array([[1, 258], [513, 65535]], np.uint16)
    msg = array_to_image(array, "16UC1")
    msg.is_bigendian = True
    msg.data = array.astype(">u2").tobytes()
    np.testing.assert_array_equal(image_to_array(msg), array)


def test_depth_millimetres_and_metres_agree():
    metres = np.array([[0.5, 1.2345], [0.0, np.nan]], np.float32)
    from_mm = depth_to_metres(metres_to_depth_image(metres, "16UC1"))
    from_m = depth_to_metres(metres_to_depth_image(metres, "32FC1"))
    np.testing.assert_allclose(from_mm[0], [0.5, 1.234], atol=1e-6)  # whole millimetres
    np.testing.assert_array_equal(from_m[0], metres[0])
    assert np.isnan(from_mm[1]).all() and np.isnan(from_m[1]).all()


def test_colour_encodings_decode_to_rgb():
    rgb = _random_image("rgb8", 3, 4, 1)
    bgr = rgb[..., ::-1].copy()
    np.testing.assert_array_equal(color_to_rgb(array_to_image(bgr, "bgr8")), rgb)
    mono = rgb[..., 0].copy()
    assert color_to_rgb(array_to_image(mono, "mono8")).shape == (3, 4, 3)


@pytest.mark.parametrize(("mutate", "field"), [
    (lambda m: setattr(m, "encoding", "yuv422"), "image.encoding"),
    (lambda m: setattr(m, "step", 3), "image.step"),
    (lambda m: setattr(m, "data", bytes(m.data)[:-1]), "image.data"),
    (lambda m: setattr(m, "height", 0), "image.height/width"),
])
def test_bad_image_names_the_field(mutate, field):
    msg = array_to_image(_random_image("rgb8", 4, 5, 0), "rgb8")
    mutate(msg)
    with pytest.raises(MessageFormatError) as err:
        image_to_array(msg)
    assert err.value.field == field
    assert str(err.value).startswith(field + ":")


def test_encoding_mismatch_is_rejected():
    with pytest.raises(MessageFormatError, match="array.dtype"):
        array_to_image(np.zeros((2, 2), np.float64), "32FC1")
    with pytest.raises(MessageFormatError, match="array.shape"):
        array_to_image(np.zeros((2, 2), np.uint8), "rgb8")
    with pytest.raises(MessageFormatError, match="depth.encoding"):
        depth_to_metres(array_to_image(np.zeros((2, 2, 3), np.uint8), "rgb8"))
    with pytest.raises(MessageFormatError, match="65.535"):
        metres_to_depth_image(np.full((2, 2), 70.0, np.float32))
