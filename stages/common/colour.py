"""The sRGB transfer function (IEC 61966-2-1), one copy for every stage and library."""

from __future__ import annotations

import numpy as np


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """f64, same shape: sRGB-encoded values in [0, 1] (clipped) to linear light."""
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """f64, same shape: linear light in [0, 1] (clipped) to sRGB-encoded values."""
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1 / 2.4) - 0.055)


GAMMA = 2.2


LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


# ----------------------------------------------------------------------------- colour
def to_linear(img_srgb: np.ndarray) -> np.ndarray:
    """f32 linear RGB from sRGB values 0..1 (or u8), gamma 2.2 as the paper."""
    a = np.asarray(img_srgb)
    a = a.astype(np.float32) / 255.0 if a.dtype == np.uint8 else a.astype(np.float32)
    return np.power(np.clip(a, 0.0, None), GAMMA)


def to_srgb(img_lin: np.ndarray) -> np.ndarray:
    """f32 sRGB values 0..1 from linear RGB (gamma 1/2.2, clipped)."""
    return np.power(np.clip(img_lin, 0.0, 1.0), 1.0 / GAMMA).astype(np.float32)


def to_u8(img_srgb: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(img_srgb * 255.0), 0, 255).astype(np.uint8)
