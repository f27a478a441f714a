"""The sensor model applied to a clean (linear) render to make the observed image.

The steps, in order, each optional:

1. **exposure**: ``x * exposure``;
2. **shot noise** at photon scale ``k`` (``photons``): ``Poisson(k x) / k``, so that the
   mean is ``x`` and the variance ``x / k``;
3. **read noise**: ``+ Normal(0, read_sigma^2)``;
4. **clipping** to ``[0, 1]`` (saturation);
5. **quantisation**: sRGB encoding (colour-science) and rounding to ``bits`` = 8 or 16 bit
   code values, decoded back to linear; the observed image is then stored as a PNG that
   holds exactly these codes. Quantising always clips (as any integer image does).

The random draws come from a NumPy ``PCG64`` generator seeded with the data of a JAX PRNG
key, so a given key gives the same noise on every platform and in both float modes.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any

import jax
import numpy as np

from diffphong._colour import srgb_decode, srgb_encode
from diffphong._scene_io import float_or_inf

from ._errors import LARGEST, ConfigError, show

NOISE_KEYS = ("exposure", "photons", "read_sigma", "clip", "bits")


def _number(section: str, key: str, value: Any, *, minimum: float = 0.0,
            above: bool = False) -> float:
    """A finite number ``>= minimum`` (``> minimum`` with ``above``) within +-``LARGEST``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ConfigError(f"{section}.{key} = {show(value)}: must be a number")
    x = float_or_inf(value)  # (+-inf: an integer beyond any float, JSON has no limit)
    if not math.isfinite(x) and not isinstance(value, numbers.Integral):
        raise ConfigError(f"{section}.{key} = {show(value)}: must be finite")
    if x < minimum or (above and x == minimum):
        raise ConfigError(f"{section}.{key} = {show(value)}: must be {'>' if above else '>='} "
                          f"{minimum:g}")
    if x > LARGEST:
        raise ConfigError(f"{section}.{key} = {show(value)}: must be <= {LARGEST:.3g}")
    return x


#: The most photons per unit of linear value (``photons * exposure``): beyond it the shot
#: noise, ``1 / sqrt(k)`` relative, is below float32's resolution (1e15: 3e-8).
MOST_PHOTONS = 1e15


@dataclasses.dataclass(frozen=True)
class SensorModel:
    """Sensor/noise parameters (the ``[noise]`` table of a synthesis configuration).

    Attributes:
        exposure: Multiplies the clean image first (default 1, > 0).
        photons: Photon scale ``k`` of the Poisson shot noise, ``Poisson(k x) / k``; 0 turns
            shot noise off (default 1000, >= 0).
        read_sigma: Standard deviation of the additive Gaussian read noise, linear units
            (default 0.002, >= 0).
        clip: Clip to ``[0, 1]`` (default true). Quantising (``bits`` 8 or 16) clips
            whatever ``clip`` says; ``clip = false`` keeps values outside ``[0, 1]`` only
            with ``bits = 0``.
        bits: 8 or 16: clip, sRGB-encode and quantise, observed images are PNG; 0: keep
            floats, observed images are EXR (default 8).

    ``SensorModel(photons=0, read_sigma=0, bits=0)`` only clips.
    """

    exposure: float = 1.0
    photons: float = 1000.0
    read_sigma: float = 0.002
    clip: bool = True
    bits: int = 8

    def __post_init__(self):
        s = "noise"
        # (exposure 0 would leave nothing but noise: no signal to fit)
        object.__setattr__(self, "exposure", _number(s, "exposure", self.exposure,
                                                     above=True))
        object.__setattr__(self, "photons", _number(s, "photons", self.photons))
        object.__setattr__(self, "read_sigma", _number(s, "read_sigma", self.read_sigma))
        if self.photons * self.exposure > MOST_PHOTONS:
            raise ConfigError(
                f"{s}.photons = {show(self.photons)} at exposure = {show(self.exposure)}: "
                f"photons * exposure must be <= {MOST_PHOTONS:g} (the shot noise is below "
                f"float32's resolution beyond; photons = 0 turns it off)")
        if not isinstance(self.clip, bool):
            raise ConfigError(f"{s}.clip = {show(self.clip)}: must be true or false")
        # (an integer, as the other integer keys: 8.0 had been taken as 8, a review)
        if (isinstance(self.bits, bool) or not isinstance(self.bits, numbers.Integral)
                or self.bits not in (0, 8, 16)):
            shown = repr(self.bits) if isinstance(self.bits, float) else show(self.bits)
            raise ConfigError(f"{s}.bits = {shown}: must be 0 (float EXR), 8 or 16 (PNG)")
        object.__setattr__(self, "bits", int(self.bits))

    @property
    def observed_extension(self) -> str:
        """``".png"`` when quantising, else ``".exr"``."""
        return ".png" if self.bits else ".exr"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_record(cls, record: dict) -> SensorModel:
        """The sensor of a sample's noise record (``Dataset.noise(i)``, :func:`apply_noise`):
        its sensor keys, all required; the rest (steps, keys, clipped fractions) is
        ignored."""
        missing = [k for k in NOISE_KEYS if k not in record]
        if missing:
            raise ConfigError(f"noise record has no {', '.join(missing)} (a diffphong synth "
                              f"sample's *_noise.json has {', '.join(NOISE_KEYS)})")
        return cls.from_dict({k: record[k] for k in NOISE_KEYS})

    def variance(self, mean) -> np.ndarray:
        """The noise variance of an observed linear value whose noise-free value (after
        exposure) is ``mean``: ``mean / photons`` (shot) ``+ read_sigma^2`` (read) ``+``
        the quantisation error, uniform over one ``bits``-bit sRGB code, ``step^2 / 12``,
        taken to linear units through the sRGB decode's slope at ``mean``.

        For values away from the clip limits (clipping only removes variance) and noise
        spanning at least a few code values (the quantisation term is a linearisation).
        """
        m = np.maximum(np.asarray(mean, dtype=np.float64), 0.0)
        var = np.full(m.shape, self.read_sigma**2)
        if self.photons > 0:
            var = var + m / self.photons
        if self.bits:
            step = 1.0 / ((1 << self.bits) - 1)
            var = var + (srgb_decode_slope(srgb_encode(np.minimum(m, 1.0))) * step) ** 2 / 12
        return var

    def weights(self, observed) -> np.ndarray:
        """Least-squares weights ``1 / sigma`` per value of an ``observed`` image, from
        :meth:`variance` at the observed value (a plug-in estimate of the mean): with
        ``fitting.fit(..., weights=w, scale_covariance=False)`` the standard errors are
        those of this sensor's noise, not of one pooled residual variance (shot noise
        makes highlights noisier than shadows). The plug-in mean is at least one photon
        (``1 / photons``), so that a value observed as 0 keeps a finite weight without read
        noise; non-finite observed values get weight 0 (a fit rejects or masks them by its
        ``nan_policy``).

        A plug-in from the noisy values biases a fit low (the draws above the mean get
        the smaller weights): fits weight by :meth:`target_variance` at the model's
        predictions instead (``fitting.fit(..., variance=...)``)."""
        if self.photons == 0 and self.read_sigma == 0 and not self.bits:
            raise ValueError("this sensor model adds no noise (photons = read_sigma = bits = "
                             "0): there are no noise weights")
        obs = np.asarray(observed, dtype=np.float64)
        finite = np.isfinite(obs)
        mean = np.where(finite, obs, 1.0)
        with np.errstate(over="ignore", divide="ignore"):
            if self.photons > 0:
                mean = np.maximum(mean, 1.0 / self.photons)
            var = self.variance(mean)
        if not np.all(np.isfinite(var)):  # (every weight had been 0: "all masked out")
            raise ValueError(f"photons = {show(self.photons)}: the shot-noise variance of "
                             f"these values (at least 1 / photons^2) overflows float64")
        return np.where(finite, 1.0 / np.sqrt(var), 0.0)

    def target_variance(self, mean) -> np.ndarray:
        """The noise variance of a fit's target, ``observed / exposure``
        (:meth:`fit_inputs`), where the render is ``mean``: :meth:`variance` at ``exposure
        * mean``, over ``exposure^2``; the noise-free value is at least one photon
        (``1 / photons``), as in :meth:`weights`. For ``fitting.fit(target, scene, free,
        variance=sensor.target_variance)``, which weights the residuals from the model's
        predictions rather than from the noisy observations: plug-in weights from the
        observations had biased fitted values by up to 1.2 standard errors (an audit:
        100 draws at 800 photons)."""
        if self.photons == 0 and self.read_sigma == 0 and not self.bits:
            raise ValueError("this sensor model adds no noise (photons = read_sigma = bits = "
                             "0): there is no noise variance")
        m = self.exposure * np.asarray(mean, dtype=np.float64)
        if self.photons > 0:
            m = np.maximum(m, 1.0 / self.photons)
        with np.errstate(over="ignore"):
            return self.variance(m) / self.exposure**2

    def fit_inputs(self, observed) -> tuple[np.ndarray, np.ndarray]:
        """``(target, weights)`` for fitting a render to ``observed``: the observed image
        divided by the exposure (it is ``exposure`` times the render) and the
        :meth:`weights` rescaled to match (``exposure / sigma``; the exposure is > 0)."""
        obs = np.asarray(observed, dtype=np.float64)
        return obs / self.exposure, self.weights(obs) * self.exposure

    @classmethod
    def from_dict(cls, data: dict) -> SensorModel:
        unknown = sorted(set(data) - set(NOISE_KEYS))
        if unknown:
            bad = unknown[0]
            raise ConfigError(
                f"noise.{bad} = {data[bad]!r}: unknown key (valid: {', '.join(NOISE_KEYS)})"
            )
        return cls(**data)


def srgb_decode_slope(encoded) -> np.ndarray:
    """``d linear / d encoded`` of the sRGB decode (IEC 61966-2-1): ``1 / 12.92`` up to
    ``0.04045``, else ``2.4 / 1.055 ((s + 0.055) / 1.055)^1.4``."""
    s = np.asarray(encoded, dtype=np.float64)
    return np.where(s <= 0.04045, 1.0 / 12.92,
                    2.4 / 1.055 * ((np.maximum(s, 0.04045) + 0.055) / 1.055) ** 1.4)


def host_rng(key) -> np.random.Generator:
    """A NumPy generator seeded with the data of a JAX PRNG key (typed or raw ``uint32``).

    An integer is taken as the seed of ``jax.random.key``; an existing
    ``np.random.Generator`` is returned as is.
    """
    if isinstance(key, np.random.Generator):
        return key
    if isinstance(key, numbers.Integral) and not isinstance(key, bool):
        key = jax.random.key(int(key))
    if isinstance(key, jax.Array) and jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    data = np.asarray(key)
    if data.dtype.kind not in "ui" or data.ndim != 1:
        raise TypeError(f"expected a JAX PRNG key or its uint32 key data, got {key!r}")
    return np.random.default_rng(data.astype(np.uint64).tolist())


def apply_noise(image, sensor: SensorModel, key) -> tuple[np.ndarray, dict]:
    """Apply ``sensor`` to a linear image; returns ``(observed float32, record)``.

    Args:
        image: ``(H, W, 3)`` linear RGB (any array; computed in float64).
        sensor: The :class:`SensorModel`.
        key: A JAX PRNG key (or its ``uint32`` data, or a ``np.random.Generator``) that
            seeds every random draw.

    A value of more than ``MOST_PHOTONS`` (1e15) expected photons (an unclamped render's
    highlight) keeps its value: its shot noise is below float32's resolution. An image
    with NaN or inf, or whose observed values overflow float32, is a ``ValueError``.

    Returns:
        The observed image (float32, linear) and a JSON-able record of what was applied:
        the sensor parameters, ``steps`` (the steps applied, in order) and the fractions of
        channel values clipped low and high.
    """
    rng = host_rng(key)
    kind = np.asarray(image).dtype.kind
    if kind not in "f":  # (8-bit codes of 200 had been taken as linear values and clipped)
        raise ValueError(f"image of dtype {np.asarray(image).dtype}: must be linear float "
                         f"values (a render; codes of an 8- or 16-bit file decode with "
                         f"diffphong.load_image)")
    x = np.asarray(image, dtype=np.float64)
    if x.ndim != 3 or x.shape[-1] != 3:  # (other shapes had been noised as given)
        raise ValueError(f"image of shape {x.shape}: must be (H, W, 3) linear RGB")
    steps = []
    if not np.all(np.isfinite(x)):  # (whatever the sensor: NaN had been "beyond float32")
        raise ValueError(f"the image holds {int(np.sum(~np.isfinite(x)))} NaN or infinite "
                         f"value(s)")
    if sensor.exposure != 1.0:
        x = x * sensor.exposure
        steps.append("exposure")
    if sensor.photons > 0:
        k = sensor.photons
        if not np.all(np.isfinite(x)):
            raise ValueError("the exposed image holds infinite values (the exposure "
                             "overflows float64)")
        lam = k * np.maximum(x, 0.0)
        # An HDR value of more than MOST_PHOTONS photons keeps its value: its shot noise is
        # below float32's resolution (numpy's draw had failed beyond ~9e18, "lam value too
        # large"); every other value is drawn as before
        faint = lam <= MOST_PHOTONS
        drawn = rng.poisson(np.where(faint, lam, 0.0)).astype(np.float64) / k
        x = np.where(faint, drawn, x)
        steps.append("shot")
    if sensor.read_sigma > 0:
        x = x + rng.normal(0.0, sensor.read_sigma, size=x.shape)
        steps.append("read")
    low = high = 0.0  # without the clip step nothing is clipped
    if sensor.clip or sensor.bits:
        low = float(np.mean(x < 0.0)) if x.size else 0.0
        high = float(np.mean(x > 1.0)) if x.size else 0.0
        x = np.clip(x, 0.0, 1.0)
        steps.append("clip")
    if sensor.bits:
        top = (1 << sensor.bits) - 1
        codes = np.rint(np.clip(srgb_encode(x), 0.0, 1.0) * top)
        x = srgb_decode(codes / top)
        steps.append(f"quantise{sensor.bits}")
    record = {**sensor.to_dict(), "steps": steps, "clipped_low": low, "clipped_high": high}
    with np.errstate(over="ignore"):
        observed = x.astype(np.float32)
    if not np.all(np.isfinite(observed)):  # (an HDR render at a large exposure)
        raise ValueError(f"the observed image holds values up to "
                         f"{float(np.nanmax(np.abs(x))):.3g}, beyond float32; lower the "
                         f"exposure, or render clamped")
    return observed, record
