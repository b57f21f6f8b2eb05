"""Color encodings: linear radiance versus the sRGB values that 8-bit images hold.

jaxshade shades in linear radiance. Images from cameras and 8-bit files (PNG, JPEG) are sRGB-encoded
(IEC 61966-2-1): ``V = 12.92 x`` for ``x <= 0.0031308``, else ``V = 1.055 x^(1/2.4) - 0.055``. Float arrays
and EXR/HDR files are linear.

:data:`ENCODINGS` names the encodings every option takes (``render(..., encoding=)``, ``fitting.fit(...,
encoding=)``, ``jaxshade fit --encoding``). Both transfer functions are finite with finite gradients on
[0, 1] (the power is evaluated only above the linear segment); inputs are clipped to [0, 1] first.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .errors import OptionError

__all__ = ["ENCODINGS", "check_encoding", "linear_to_srgb", "srgb_to_linear", "encode", "decode",
           "srgb_to_linear_numpy", "linear_to_srgb_numpy", "srgb_slope_numpy"]

ENCODINGS = ("linear", "srgb")
_LIN_CUT = 0.0031308  # linear value where the power segment starts
_ENC_CUT = 0.04045  # its encoded value (12.92 * 0.0031308, rounded as the standard gives it)


def check_encoding(encoding: str) -> str:
    """The encoding name, or :class:`OptionError` naming the choices."""
    if not isinstance(encoding, str) or encoding not in ENCODINGS:
        raise OptionError(f"unknown encoding {encoding!r}: choose one of {ENCODINGS} (8-bit PNG/JPEG images are "
                          "'srgb', float arrays and EXR/HDR files 'linear')")
    return encoding


def linear_to_srgb(x):
    """sRGB-encoded values of linear ones (float [...], clipped to [0, 1])."""
    x = jnp.clip(x, 0.0, 1.0)
    power = x > _LIN_CUT
    # NaN shim: x^(1/2.4) has an infinite derivative at 0; evaluated on 1 where the linear segment applies
    safe = jnp.where(power, x, 1.0)
    return jnp.where(power, 1.055 * safe ** (1 / 2.4) - 0.055, 12.92 * x)


def srgb_to_linear(v):
    """Linear values of sRGB-encoded ones (float [...], clipped to [0, 1])."""
    v = jnp.clip(v, 0.0, 1.0)
    power = v > _ENC_CUT
    safe = jnp.where(power, v, 1.0)
    return jnp.where(power, ((safe + 0.055) / 1.055) ** 2.4, v / 12.92)


def encode(image, encoding: str):
    """A linear image in ``encoding`` (the identity for "linear")."""
    return linear_to_srgb(image) if check_encoding(encoding) == "srgb" else image


def decode(image, encoding: str):
    """An image in ``encoding`` as linear values (the identity for "linear")."""
    return srgb_to_linear(image) if check_encoding(encoding) == "srgb" else image


def linear_to_srgb_numpy(x) -> np.ndarray:
    """:func:`linear_to_srgb` in NumPy float64 (for files written on the host)."""
    x = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
    return np.where(x > _LIN_CUT, 1.055 * np.maximum(x, _LIN_CUT) ** (1 / 2.4) - 0.055, 12.92 * x)


def srgb_to_linear_numpy(v) -> np.ndarray:
    """:func:`srgb_to_linear` in NumPy float64 (for files read on the host)."""
    v = np.clip(np.asarray(v, np.float64), 0.0, 1.0)
    return np.where(v > _ENC_CUT, ((np.maximum(v, _ENC_CUT) + 0.055) / 1.055) ** 2.4, v / 12.92)


def srgb_slope_numpy(x) -> np.ndarray:
    """The derivative of :func:`linear_to_srgb` at linear values ``x`` (NumPy float64, ``x`` clipped to [0, 1]):
    12.92 on the linear segment, ``1.055 / 2.4 x^(1/2.4 - 1)`` above it (0.44 at 1). How much the encoding
    stretches a radiance error: the dark end of an sRGB image magnifies it up to 12.92 times."""
    x = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
    return np.where(x > _LIN_CUT, 1.055 / 2.4 * np.maximum(x, _LIN_CUT) ** (1 / 2.4 - 1), 12.92)
