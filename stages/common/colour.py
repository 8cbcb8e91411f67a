"""Colour constants and transfer curves, one copy for every stage and library.

Two curves, on purpose:

* ``srgb_to_linear`` / ``linear_to_srgb``: the exact piecewise sRGB transfer function
  (IEC 61966-2-1, f64), for colours that must be right in absolute terms: the bracelet's
  materials (stages/splat/_bracelets.py), the demo scene's albedos, `flow show`.
* ``to_linear`` / ``to_srgb``: a pure power law with :data:`GAMMA` = 2.2 (f32), the
  approximation the paper's enhancement maths (intrinsic decomposition, relighting, shadow
  ratios, the learned enhancers' sRGB conditioning) is built on. The enhancement stages go
  sRGB -> linear and back with it, so its round trip is what keeps their bytes.

They are not interchangeable: decoding, they differ by up to ~0.009 (linear, around
sRGB 0.75); encoding, by up to ~0.034 (sRGB, in the darks). Do not mix them on one image.
"""

from __future__ import annotations

import numpy as np

# Rec. 709 / sRGB luminance weights of linear R, G, B (Y = 0.2126 R + 0.7152 G + 0.0722 B)
REC709_LUMA = (0.2126, 0.7152, 0.0722)
LUMA = np.array(REC709_LUMA, np.float32)      # f32 (the enhancement stages' arrays)
LUMA64 = np.array(REC709_LUMA, np.float64)    # f64 (geometry and the demo's shading)


# ----------------------------------------------------------------------------- exact sRGB
def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """f64, same shape: sRGB-encoded values in [0, 1] (clipped) to linear light."""
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """f64, same shape: linear light in [0, 1] (clipped) to sRGB-encoded values."""
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1 / 2.4) - 0.055)


# ----------------------------------------------------------------------------- gamma 2.2
GAMMA = 2.2         # the paper's display gamma: to_linear / to_srgb (not the sRGB curve)


def to_linear(img_srgb: np.ndarray) -> np.ndarray:
    """f32 linear RGB from sRGB values 0..1 (or u8) by the power law x ** 2.2 (the paper's
    approximation, not the piecewise sRGB curve: see the module docstring)."""
    a = np.asarray(img_srgb)
    a = a.astype(np.float32) / 255.0 if a.dtype == np.uint8 else a.astype(np.float32)
    return np.power(np.clip(a, 0.0, None), GAMMA)


def to_srgb(img_lin: np.ndarray) -> np.ndarray:
    """f32 sRGB values 0..1 from linear RGB by x ** (1 / 2.2), clipped to 0..1 (the inverse
    of :func:`to_linear`, not the piecewise sRGB curve)."""
    return np.power(np.clip(img_lin, 0.0, 1.0), 1.0 / GAMMA).astype(np.float32)


def to_u8(img_srgb: np.ndarray) -> np.ndarray:
    """u8 from values 0..1: x 255, rounded half to even, clipped."""
    return np.clip(np.rint(img_srgb * 255.0), 0, 255).astype(np.uint8)
