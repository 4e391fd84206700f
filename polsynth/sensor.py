"""A polarization-camera model: four polarizer images I0/I45/I90/I135 with shot and read noise,
saturation and 8/12-bit quantization (the raw 2x2 polarizer mosaic: polgs.interop.raw.mosaic), and the Stokes vector a real
pipeline computes from them (polgs.stokes.polarizer_images_to_stokes, the four-angle formula).

Per pixel, colour channel and angle a:  ideal I_a = (s0 + s1 cos 2a + s2 sin 2a) / 2 (radiance);
electrons  e ~ Poisson(exposure * I_a) + Normal(0, read_noise), clipped to [0, full_well];
digital number DN = clip(round(gain * e), 0, 2^bits - 1), gain = (2^bits - 1) / full_well unless set.
Radiance back: I_a' = DN / (gain * exposure). s3 is not measurable with linear polarizers: 0.
Colour is simulated as three independent channels (no Bayer filter, no demosaicking); a mono variant's one
channel gives the mono 90/45/135/0 mosaic (IMX250MZR), colour the RGGB-of-blocks one (IMX250MYR).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from polgs.interop.raw import DEFAULT_PATTERN as MOSAIC_LAYOUT  # Sony IMX250MZR: rows (90, 45), (135, 0)
from polgs.interop.raw import mosaic  # noqa: F401  (the raw mosaic of the DN images; polsynth --mosaic)
from polgs.stokes import polarizer_images_to_stokes, stokes_to_polarizer_images

ANGLES = (0, 45, 90, 135)


@dataclass(frozen=True)
class SensorModel:
    """Parameters of the simulated polarization camera."""

    full_well: float = 10000.0  # electrons at saturation
    exposure: float = 10000.0  # mean electrons per unit of polarizer-filtered radiance I_a
    read_noise: float = 2.0  # electrons rms, Gaussian
    bits: int = 12  # ADC bits: 8 or 12 (any 1..16 works)
    gain: float | None = None  # DN per electron; None: full well maps to the top code

    def __post_init__(self) -> None:
        if not 1 <= self.bits <= 16:
            raise ValueError(f"sensor bits must be in 1..16, got {self.bits}")
        if self.full_well <= 0 or self.exposure <= 0 or self.read_noise < 0:
            raise ValueError("sensor full_well and exposure must be > 0 and read_noise >= 0")
        if self.gain is not None and self.gain <= 0:
            raise ValueError("sensor gain must be > 0")

    @property
    def max_code(self) -> int:
        return (1 << self.bits) - 1

    @property
    def dn_per_electron(self) -> float:
        return self.gain if self.gain is not None else self.max_code / self.full_well

    def to_json(self) -> dict:
        return {**asdict(self), "dn_per_electron": self.dn_per_electron,
                "radiance_per_dn": 1.0 / (self.dn_per_electron * self.exposure), "angles_deg": list(ANGLES),
                "mosaic_layout_deg": [[int(a) for a in r] for r in MOSAIC_LAYOUT]}

    def capture(self, intensity: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Digital numbers (float64 holding integers) for ideal polarizer-filtered radiance `intensity`."""
        lam = self.exposure * np.clip(np.asarray(intensity, np.float64), 0, None)
        e = rng.poisson(lam).astype(np.float64)
        if self.read_noise > 0:
            e = e + rng.normal(0.0, self.read_noise, size=e.shape)
        e = np.clip(e, 0, self.full_well)
        return np.clip(np.round(e * self.dn_per_electron), 0, self.max_code)

    def to_radiance(self, dn: np.ndarray) -> np.ndarray:
        return np.asarray(dn, np.float64) / (self.dn_per_electron * self.exposure)


def simulate(stokes: np.ndarray, model: SensorModel, rng: np.random.Generator
             ) -> tuple[dict[int, np.ndarray], np.ndarray]:
    """(DN images {angle: [H, W, C]}, measured Stokes [4, H, W, C] in radiance units, s3 = 0)."""
    s0, s1, s2 = stokes[0], stokes[1], stokes[2]
    ideal = stokes_to_polarizer_images(s0, s1, s2, ANGLES)
    dn = {a: model.capture(i, rng) for a, i in zip(ANGLES, ideal)}
    m0, m1, m2 = polarizer_images_to_stokes(*(model.to_radiance(dn[a]) for a in ANGLES))
    est = np.stack([m0, m1, m2, np.zeros_like(m0)]).astype(np.float32)
    return dn, est
