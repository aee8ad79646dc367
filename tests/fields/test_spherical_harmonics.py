"""Tests for poro_nerfstudio.fields.spherical_harmonics: worked values, independent references, orthonormality, properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from poro_nerfstudio.fields.spherical_harmonics import reference_spherical_harmonics, spherical_harmonics

# Closed forms against float64 references: each component is a polynomial of degree <= 4 in |d| = 1 with
# coefficients <= 36 (35 z^4): float64 round-off stays below 1e-14 absolute; we allow 1e-13.
ATOL64 = 1e-13


def unit(n: int, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return (d / d.norm(dim=-1, keepdim=True)).to(dtype)


# --- tier 1: worked examples -------------------------------------------------------------------------------------


def test_pole_keeps_only_zonal_harmonics():
    # d = +z: Y_l0 = sqrt((2l + 1) / (4 pi)) = 0.28209, 0.48860, 0.63078, 0.74635, 0.84628; every m != 0 is 0.
    out = spherical_harmonics(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), 5)
    zonal = [band * band + band for band in range(5)]  # component l^2 + l + m at m = 0: 0, 2, 6, 12, 20
    expected = torch.zeros(25, dtype=torch.float64)
    values = [math.sqrt((2 * band + 1) / (4 * math.pi)) for band in range(5)]
    expected[zonal] = torch.tensor(values, dtype=torch.float64)
    torch.testing.assert_close(out, expected, rtol=0, atol=ATOL64)


def test_band_one_is_the_direction_scaled():
    # Y_1,-1 = c y, Y_1,0 = c z, Y_1,1 = c x with c = sqrt(3 / (4 pi)) = 0.4886025: no Condon-Shortley sign.
    d = torch.tensor([0.6, 0.0, 0.8], dtype=torch.float64)
    out = spherical_harmonics(d, 2)
    c = math.sqrt(3 / (4 * math.pi))
    expected = torch.tensor([0.5 / math.sqrt(math.pi), 0.0, c * 0.8, c * 0.6], dtype=torch.float64)
    torch.testing.assert_close(out, expected, rtol=0, atol=ATOL64)


@pytest.mark.parametrize("degree, components", [(1, 1), (2, 4), (3, 9), (4, 16), (5, 25)])
def test_shape_is_degree_squared(degree, components):
    assert spherical_harmonics(unit(7).view(7, 1, 3), degree).shape == (7, 1, components)


# --- tier 2: independent references -------------------------------------------------------------------------------


@pytest.mark.parametrize("degree", [1, 2, 3, 4, 5])
def test_matches_textbook_reference(degree):
    d = unit(500, seed=degree)
    torch.testing.assert_close(
        spherical_harmonics(d, degree), reference_spherical_harmonics(d, degree), rtol=0, atol=ATOL64
    )


def test_matches_scipy_complex_harmonics_made_real():
    special = pytest.importorskip("scipy.special")
    if not hasattr(special, "sph_harm_y"):
        pytest.skip("scipy < 1.15 has no sph_harm_y")
    d = unit(400, seed=3)
    polar = np.arccos(d[:, 2].numpy())
    azimuth = np.arctan2(d[:, 1].numpy(), d[:, 0].numpy())
    columns = []
    for band in range(5):
        for m in range(-band, band + 1):
            # scipy keeps the Condon-Shortley phase (-1)^m; ours drops it, hence the (-1)^m.
            y = special.sph_harm_y(band, abs(m), polar, azimuth)
            if m > 0:
                columns.append(math.sqrt(2) * (-1) ** m * y.real)
            elif m < 0:
                columns.append(math.sqrt(2) * (-1) ** m * y.imag)
            else:
                columns.append(y.real)
    expected = torch.from_numpy(np.stack(columns, axis=-1))
    torch.testing.assert_close(spherical_harmonics(d, 5), expected, rtol=0, atol=ATOL64)


def test_orthonormal_by_exact_quadrature():
    # Products of two bands l, l' <= 4 are trigonometric polynomials of degree <= 8 in the azimuth (exact on >= 9
    # equispaced nodes) and, after it, polynomials of degree <= 8 in z (exact for Gauss-Legendre with >= 5 nodes).
    z_nodes, z_weights = np.polynomial.legendre.leggauss(10)
    azimuth = np.arange(24) * 2 * np.pi / 24
    zz, aa = np.meshgrid(z_nodes, azimuth, indexing="ij")
    r = np.sqrt(1 - zz**2)
    d = torch.from_numpy(np.stack([r * np.cos(aa), r * np.sin(aa), zz], axis=-1).reshape(-1, 3))
    weights = torch.from_numpy((z_weights[:, None] * np.full(24, 2 * np.pi / 24)[None, :]).reshape(-1))
    y = spherical_harmonics(d, 5)
    gram = (y * weights[:, None]).T @ y
    torch.testing.assert_close(gram, torch.eye(25, dtype=torch.float64), rtol=0, atol=1e-12)  # 240 nodes' round-off


def test_same_as_nerfstudio_given_the_direction_itself():
    from nerfstudio.field_components.encodings import SHEncoding
    from nerfstudio.utils.math import components_from_spherical_harmonics

    d = unit(300, seed=5, dtype=torch.float32)
    for degree in range(1, 6):
        # nerfstudio writes into float32 zeros: same polynomials, float32 round-off (1e-6 on values <= 1).
        torch.testing.assert_close(
            spherical_harmonics(d, degree), components_from_spherical_harmonics(degree, d), rtol=0, atol=1e-6
        )
    # ... but NerfactoField feeds its torch SHEncoding (d + 1) / 2 (tcnn's input convention): different numbers.
    fed_as_nerfacto_does = SHEncoding(levels=4, implementation="torch")((d + 1) / 2)
    assert (fed_as_nerfacto_does - spherical_harmonics(d, 4)).abs().max() > 0.1


# --- tier 3: properties -------------------------------------------------------------------------------------------

unit_vectors = st.tuples(
    st.floats(-1, 1, allow_nan=False), st.floats(-1, 1, allow_nan=False), st.floats(-1, 1, allow_nan=False)
).filter(lambda v: sum(c * c for c in v) > 1e-6)


@settings(max_examples=60, deadline=None)
@given(unit_vectors, st.integers(1, 5))
def test_addition_theorem_band_energy(v, degree):
    # sum_m Y_lm(d)^2 = (2l + 1) / (4 pi) for every unit d (rotation invariance of each band).
    d = torch.tensor(v, dtype=torch.float64)
    d = d / d.norm()
    y = spherical_harmonics(d, degree)
    for band in range(degree):
        energy = (y[band * band : (band + 1) ** 2] ** 2).sum()
        torch.testing.assert_close(energy, torch.tensor((2 * band + 1) / (4 * math.pi), dtype=torch.float64))


@settings(max_examples=60, deadline=None)
@given(unit_vectors)
def test_parity(v):
    # Y_lm(-d) = (-1)^l Y_lm(d).
    d = torch.tensor(v, dtype=torch.float64)
    d = d / d.norm()
    sign = torch.tensor([(-1.0) ** band for band in range(5) for _ in range(2 * band + 1)], dtype=torch.float64)
    torch.testing.assert_close(spherical_harmonics(-d, 5), sign * spherical_harmonics(d, 5), rtol=0, atol=ATOL64)


@pytest.mark.parametrize("dtype, atol", [(torch.float32, 2e-6), (torch.bfloat16, 6e-2), (torch.float16, 1e-2)])
def test_low_precision_keeps_dtype_and_is_close(dtype, atol):
    # Worst errors seen over 20k random directions: float32 6.4e-7, bfloat16 3.8e-2 (8 bits; 35 z^4 - 30 z^2 + 3
    # cancels), float16 5.3e-3 (11 bits). Tolerances are those with about 1.5-3x headroom.
    d = unit(200, seed=9)
    out = spherical_harmonics(d.to(dtype), 5)
    assert out.dtype == dtype
    torch.testing.assert_close(out.double(), spherical_harmonics(d, 5), rtol=0, atol=atol)


def test_empty_batch_and_gradcheck():
    assert spherical_harmonics(torch.zeros(0, 3), 4).shape == (0, 16)
    d = unit(6, seed=11).requires_grad_()
    assert torch.autograd.gradcheck(lambda t: spherical_harmonics(t, 5), (d,))


@pytest.mark.parametrize("degree", [0, 6, 2.0, True])
def test_rejects_bad_degree(degree):
    with pytest.raises(ValueError, match="degree"):
        spherical_harmonics(unit(2), degree)


def test_rejects_bad_shape_and_dtype():
    with pytest.raises(ValueError, match=r"\[\.\.\., 3\]"):
        spherical_harmonics(torch.zeros(4, 2), 3)
    with pytest.raises(TypeError, match="floating"):
        spherical_harmonics(torch.zeros(4, 3, dtype=torch.int64), 3)
