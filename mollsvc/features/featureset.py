"""The feature set: parameters, rescale ranges and fitted mixture, as one versioned object.

A model trained on one scene applies to another only through the same feature set: the
same raw features, rescaled with the same stored ranges, with memberships in the same
mixture. Its `id` is a content hash, so equal feature sets have equal ids.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from mollsvc.features.mixture import MixtureModel
from mollsvc.features.texture import gabor_radius, odd_window

FORMAT_VERSION = 1
MEMBERSHIP_PREFIX = "gmm_"
"""Name prefix of the mixture-membership bands (gmm_0, gmm_1, …)."""
CONSTANT_BAND = "const"
"""Name of the constant band (1 everywhere): the intercept."""


@dataclass(frozen=True)
class FeatureParams:
    """How features are computed; sizes in metres (converted with the scene resolution).

    - gabor_wavelength_m: wavelength of the Gabor bank (m);
    - gabor_orientations: number of evenly spaced orientations in [0, π);
    - window_m: side of the window for intensity mean/std and elevation roughness (m);
    - context_m: sides of further windows (m), each adding the intensity mean and std over
      it and, for colour imagery, the CIELAB a* and b* means (context around a cell: what
      surrounds water, a yard or a canopy); () none, as first proposed;
    - height_steps_m: heights above ground (m) at each of which a soft step feature
      `hag_over_<t>m` rises from 0 to 1 (a logistic of width t/4 m), on scenes with a DSM
      and a DTM: a linear model of the height itself cannot tell 0.3 m of grass from 1 m of
      shrub on a range of tens of metres; one weight per step can. An octave apart from
      0.25 m (a kerb) to 8 m (a roof); () none, as before;
    - mixture_components / mixture_samples: Gaussian mixture size and fit subsample size;
    - range_percentiles: (low, high) percentiles of each raw feature mapped to -1 and 1;
    - seed: makes the subsample, and so the ranges and mixture, reproducible.
    """

    gabor_wavelength_m: float = 2.0
    gabor_orientations: int = 10
    window_m: float = 5.0
    context_m: tuple[float, ...] = ()
    height_steps_m: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
    mixture_components: int = 6
    mixture_samples: int = 20000
    range_percentiles: tuple[float, float] = (0.5, 99.5)
    seed: int = 0

    def __post_init__(self) -> None:
        context = tuple(float(w) for w in self.context_m)
        object.__setattr__(self, "context_m", context)
        if not all(math.isfinite(w) and w > 0 for w in context) or len(set(context)) != len(
            context
        ):
            raise ValueError(f"context windows must be distinct and > 0 m, got {context}")
        if self.window_m in context:
            raise ValueError(f"context windows must differ from window_m ({self.window_m:g} m)")
        steps = tuple(float(h) for h in self.height_steps_m)
        object.__setattr__(self, "height_steps_m", steps)
        if not all(math.isfinite(h) and h > 0 for h in steps) or len(set(steps)) != len(steps):
            raise ValueError(f"height steps must be distinct and > 0 m, got {steps}")

    def for_inputs(self, inputs: tuple[str, ...]) -> FeatureParams:
        """These parameters as a feature set of `inputs` holds them: without both a DSM and
        a DTM there is no height above ground, so no height steps (and a set of imagery
        keeps the id it had before height steps existed)."""
        if {"dsm", "dtm"} <= set(inputs) or not self.height_steps_m:
            return self
        return replace(self, height_steps_m=())

    def gabor_wavelength_px(self, resolution_m: float) -> float:
        """Wavelength in pixels (at least 3 px, so the bank stays below Nyquist)."""
        return max(3.0, self.gabor_wavelength_m / resolution_m)

    def window_px(self, resolution_m: float) -> int:
        return odd_window(self.window_m, resolution_m)

    def halo_px(self, resolution_m: float) -> int:
        """Pixels of context every block needs around it for exact features."""
        return max(
            gabor_radius(self.gabor_wavelength_px(resolution_m)),
            self.window_px(resolution_m) // 2,
            *(odd_window(w, resolution_m) // 2 for w in self.context_m),
            1,
        )


@dataclass(frozen=True)
class FeatureSet:
    """Versioned, serialisable feature definition.

    `inputs`: the scene inputs it needs (e.g. ("image",), ("image", "nir") for 4-band
    imagery, or ("image", "dsm", "dtm"));
    `raw_names`, `low`, `high`: raw features and the values mapped to -1 and 1;
    `mixture`: fitted on the rescaled raw features. `names` lists the stored bands:
    raw features, then mixture memberships gmm_0…, then the constant `const`.
    """

    params: FeatureParams
    inputs: tuple[str, ...]
    raw_names: tuple[str, ...]
    low: np.ndarray
    high: np.ndarray
    mixture: MixtureModel
    format_version: int = field(default=FORMAT_VERSION)

    @property
    def names(self) -> tuple[str, ...]:
        gmm = tuple(f"{MEMBERSHIP_PREFIX}{i}" for i in range(self.mixture.components))
        return (*self.raw_names, *gmm, CONSTANT_BAND)

    @property
    def id(self) -> str:
        digest = hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()
        return f"fs-{digest[:12]}"

    def rescale(self, raw: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Raw features (k_raw, …) → [-1, 1] with the stored ranges, clipped; float32."""
        return rescale(raw, self.low, self.high, out)

    def to_dict(self) -> dict:
        params = asdict(self.params)
        params["range_percentiles"] = list(params["range_percentiles"])
        if params["context_m"]:
            params["context_m"] = list(params["context_m"])
        else:  # absent, as before context windows existed: the id of such a set is unchanged
            del params["context_m"]
        if params["height_steps_m"]:
            params["height_steps_m"] = list(params["height_steps_m"])
        else:  # likewise for height steps
            del params["height_steps_m"]
        return {
            "format_version": self.format_version,
            "params": params,
            "inputs": list(self.inputs),
            "raw_names": list(self.raw_names),
            "low": [float(v) for v in self.low],
            "high": [float(v) for v in self.high],
            "mixture": self.mixture.to_dict(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> FeatureSet:
        if d.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"feature set format {d.get('format_version')} is not supported "
                f"(this version reads {FORMAT_VERSION})"
            )
        params = dict(d["params"])
        params["range_percentiles"] = tuple(params["range_percentiles"])
        params["context_m"] = tuple(params.get("context_m", ()))
        params["height_steps_m"] = tuple(params.get("height_steps_m", ()))
        return cls(
            FeatureParams(**params),
            tuple(d["inputs"]),
            tuple(d["raw_names"]),
            np.asarray(d["low"], np.float64),
            np.asarray(d["high"], np.float64),
            MixtureModel.from_dict(d["mixture"]),
        )

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, path: str | Path) -> FeatureSet:
        return cls.from_dict(json.loads(Path(path).read_text()))


def rescale(
    raw: np.ndarray, low: np.ndarray, high: np.ndarray, out: np.ndarray | None = None
) -> np.ndarray:
    """Raw features (k_raw, …) → [-1, 1]: `low` ↦ -1, `high` ↦ 1, clipped; float32 (written
    into `out`, shaped like `raw`, when given)."""
    shape = (-1,) + (1,) * (raw.ndim - 1)
    lo = np.asarray(low, np.float32).reshape(shape)
    span = np.asarray(high - low, np.float32).reshape(shape)
    scaled = np.subtract(raw, lo, out=out, dtype=np.float32)
    scaled *= np.float32(2.0) / span
    scaled -= np.float32(1.0)
    return np.clip(scaled, -1.0, 1.0, out=scaled)


def ranges_from_samples(
    samples: np.ndarray, percentiles: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature (low, high) from samples (n, k); a constant feature gets a unit span."""
    low, high = np.percentile(samples, percentiles, axis=0)
    flat = ~(high - low > 1e-6 * np.maximum(1.0, np.abs(low)))
    high = np.where(flat, low + 1.0, high)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise ValueError("feature ranges are not finite: the sample holds no valid pixels")
    return low.astype(np.float64), high.astype(np.float64)
