"""Octahedral quantisation of unit normals: round trip with its error bound, literal codes, zero vectors."""

from __future__ import annotations

import numpy as np
import pytest

from cnmprep.errors import InputError
from cnmprep.geometry.octahedral import decode_normals, encode_normals


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Accurate small angles (atan2 of the cross and dot products, in float64)."""
    a = a.astype(np.float64) / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b.astype(np.float64) / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def unit_vectors(seed: int, n: int = 100_000) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v = rng.standard_normal((n, 3))
    axes = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    diagonal = np.array([[1, 1, -1], [-1, -1, -1], [1, -1, 1]], float)
    v = np.concatenate([v, axes, diagonal])
    return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


@pytest.mark.parametrize("bits, bound_deg", [(10, 0.25), (12, 0.06), (16, 0.004)])
def test_round_trip_error_bound(bits, bound_deg):
    v = unit_vectors(bits)
    codes = encode_normals(v, bits)
    assert codes.dtype == np.uint16 and codes.shape == (len(v), 2)
    assert codes.min() >= 1 and codes.max() <= (1 << bits) - 1
    back = decode_normals(codes, bits)
    assert back.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), 1, atol=1e-6)
    error = angle_deg(back, v)
    assert error.max() < bound_deg
    assert error.max() > bound_deg / 10  # the bound is tight enough to mean something


def test_literal_codes_and_undefined_normals():
    n = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 0, 0], [np.nan, 0, 0]], np.float32)
    codes = encode_normals(n, 12)
    centre = (4094 // 2) + 1  # p = 0
    assert codes[0].tolist() == [centre, centre]  # +z maps to the centre of the square
    assert codes[1].tolist() == [4095, 4095]  # -z folds to the corner (sign(0) = +1)
    assert codes[2].tolist() == [4095, centre]
    assert codes[3].tolist() == [0, 0] and codes[4].tolist() == [0, 0]
    back = decode_normals(codes, 12)
    np.testing.assert_allclose(back[:3], n[:3], atol=1e-6)
    assert not back[3:].any()


def test_signed_zeros_and_non_finite_normals_have_literal_codes():
    """-0 folds like +0 (sign +1), non-finite and tiny vectors are undefined (codes of the release before the
    in-place encoder, 10 bits)."""
    n = np.array([[-0.0, 0.5, -0.5], [0.5, -0.0, -0.5], [0.0, 0.0, -1.0], [-0.0, -0.0, -1.0], [np.inf, 0, 1],
                  [np.nan, 0, 0], [1e-7, 0, 0], [-0.6, 0.8, 0.0], [0.3, -0.4, 0.866]], np.float32)
    with np.errstate(invalid="ignore"):
        codes = encode_normals(n, 10)
    assert codes.tolist() == [[767, 1023], [1023, 767], [1023, 1023], [1023, 1023], [0, 0], [0, 0], [0, 0],
                              [293, 804], [610, 381]]


def test_image_shapes_round_trip():
    n = unit_vectors(0, 12 * 16)[: 12 * 16].reshape(12, 16, 3)
    n[0, 0] = 0
    back = decode_normals(encode_normals(n), 12)
    assert back.shape == (12, 16, 3) and not back[0, 0].any()
    assert angle_deg(back[1:], n[1:]).max() < 0.06


def test_bad_inputs():
    with pytest.raises(InputError, match="bits"):
        encode_normals(np.zeros((2, 3), np.float32), 17)
    with pytest.raises(InputError, match=r"expected shape \(\.\.\., 3\)"):
        encode_normals(np.zeros((2, 2), np.float32))
    with pytest.raises(InputError, match=r"expected shape \(\.\.\., 2\)"):
        decode_normals(np.zeros((2, 3), np.uint16))
